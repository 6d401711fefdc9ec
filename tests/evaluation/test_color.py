"""ColorMetric: per-image PSNR against a hand-worked case, and the ablation rows' checkpoint selection."""

import math

import numpy as np
import pytest
import torch

from nsmae.config import Config
from nsmae.errors import DataError
from nsmae.evaluation import ColorMetric

REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def test_psnr_is_the_mean_of_per_image_psnrs():
    target = torch.zeros(2, 3, 2, 2)
    pred = target.clone()
    pred[0] += 0.1  # image 0: MSE 0.01 -> 20 dB
    pred[1, 0, 0, 0] = 1.0  # image 1: one channel of one pixel off by 1: MSE 1/12 -> 10 log10(12) dB
    m = ColorMetric()
    m.process({}, [{"color_per": pred, "color_per_target": target}])
    out = m.compute_metrics(m.results)
    assert out["per/PSNR"] == pytest.approx((20.0 + 10 * math.log10(12)) / 2, rel=1e-6)
    assert out["per/MSE"] == pytest.approx((0.01 + 1 / 12) / 2, rel=1e-6)
    with pytest.raises(DataError, match="has no 'color_per'"):
        m.process({}, [{"depth_per": pred}])
    with pytest.raises(DataError, match="same shape"):
        m.process({}, [{"color_per": pred, "color_per_target": target[:, :, :1]}])
    assert np.isinf(ColorMetric().compute_metrics([{"per": {"mse": [0.0]}}])["per/PSNR"])


@pytest.mark.parametrize("folder", ["ablation", "ablation_paper"])
@pytest.mark.parametrize("row", ["a1_nomask_color", "a2_mask_color", "b1_mask_depth-per", "b2_mask_depth-bev",
                                 "b3_nomask_depth-per-bev", "b4_mask_depth-per-bev",
                                 "default_mask_color-depth-per-bev"])
def test_every_ablation_row_selects_by_what_it_trains(folder, row):
    cfg = Config.fromfile(str(REPO / "configs" / "nsmae" / folder / f"{row}.py"))
    trained = {k for k, v in cfg.model.losses.items() if v}
    view, metric = cfg.checkpoint.save_best.split("/")
    supervises = {("per", "PSNR"): "color", ("per", "RMSE"): "depth_per", ("bev", "RMSE"): "depth_bev"}
    assert supervises[(view, metric)] in trained, (row, cfg.checkpoint.save_best, trained)
    assert cfg.early_stopping.monitor == cfg.checkpoint.save_best
