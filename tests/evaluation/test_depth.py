"""Tests of nsmae.evaluation.depth with hand-computed float64 numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.errors import DataError
from nsmae.evaluation.depth import DepthMetric, depth_error_sums, depth_metrics_from_sums
from nsmae.registry import METRICS


def test_hand_computed():
    target = np.array([[2.0, 4.0], [0.0, 10.0]])  # 0: no target
    pred = np.array([[2.2, 3.0], [7.0, 10.0]])
    s = depth_error_sums(pred, target)
    assert s["count"] == 3
    # |0.2| / 2 + |1| / 4 + 0 = 0.35; squares 0.04 + 1 + 0 = 1.04; ratios 1.1, 1.333.., 1 -> 2 below 1.25.
    assert s["abs_rel"] == pytest.approx(0.35, abs=1e-15)
    assert s["sq_err"] == pytest.approx(1.04, abs=1e-15)
    assert s["delta1"] == 2
    m = depth_metrics_from_sums(s)
    assert m["AbsRel"] == pytest.approx(0.35 / 3, abs=1e-15)
    assert m["RMSE"] == pytest.approx(math.sqrt(1.04 / 3), abs=1e-15)
    assert m["delta1"] == pytest.approx(2 / 3, abs=1e-15)


def test_non_positive_prediction_fails_delta_and_explicit_mask():
    target = torch.tensor([1.0, 1.0, 5.0])
    pred = torch.tensor([-1.0, 0.0, 5.0])
    s = depth_error_sums(pred, target, valid=torch.tensor([1, 1, 0]))
    assert s["count"] == 2 and s["delta1"] == 0
    assert s["abs_rel"] == pytest.approx(3.0)
    with pytest.raises(DataError, match="not > 0"):
        depth_error_sums(pred, torch.tensor([1.0, 0.0, 5.0]), valid=torch.tensor([1, 1, 0]))
    with pytest.raises(DataError, match="shapes differ"):
        depth_error_sums(pred[:2], target)


def test_metric_means_over_all_pixels_not_images():
    metric = METRICS.build({"type": "DepthMetric", "views": ("per", "bev")})
    assert isinstance(metric, DepthMetric)
    # Image 1: one pixel, error 1 on target 1 (rel 1). Image 2: three exact pixels (rel 0).
    # Pixel mean: 1 / 4 (a mean of image means would give 0.5).
    t1 = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    t2 = torch.tensor([[[2.0, 2.0], [2.0, 0.0]]])
    batch = {"depth_per_target": torch.cat([t1, t2]), "depth_bev_target": torch.cat([t1, t2])}
    preds = [{"depth_per": torch.tensor([[2.0, 9.0], [9.0, 9.0]]), "depth_bev": torch.tensor([[1.0, 0.0], [0.0, 0.0]])},
             {"depth_per": torch.tensor([[2.0, 2.0], [2.0, 5.0]]), "depth_bev": torch.tensor([[2.0, 2.0], [2.0, 0.0]])}]
    metric.process({k: v[:1] for k, v in batch.items()}, preds[:1])
    metric.process({k: v[1:] for k, v in batch.items()}, preds[1:])
    out = metric.evaluate()
    assert out["per/AbsRel"] == pytest.approx(0.25, abs=1e-15)
    assert out["per/RMSE"] == pytest.approx(math.sqrt(1 / 4), abs=1e-15)
    assert out["per/delta1"] == pytest.approx(0.75, abs=1e-15)
    assert out["bev/AbsRel"] == 0.0 and out["bev/RMSE"] == 0.0 and out["bev/delta1"] == 1.0


def test_metric_missing_keys_and_empty():
    metric = DepthMetric(views=("per",))
    with pytest.raises(DataError, match="depth_per_target"):
        metric.process({}, [{"depth_per": torch.ones(2)}])
    with pytest.raises(DataError, match="'depth_per'"):
        metric.process({"depth_per_target": torch.ones(1, 2)}, [{}])
    metric.process({"depth_per_target": torch.zeros(1, 2)}, [{"depth_per": torch.ones(2)}])
    assert math.isnan(metric.evaluate()["per/AbsRel"])


def test_bev_zero_targets_count_in_rmse_not_in_relative_metrics():
    # Column 0: top voxel layer occupied (target 0, valid); column 1: target 2 m; column 2: no target.
    pred = torch.tensor([[0.5, 2.4, 9.0]])
    target = torch.tensor([[0.0, 2.0, 0.0]])
    valid = torch.tensor([[True, True, False]])
    m = DepthMetric(views=("bev",))
    m.process({"depth_bev_target": target, "depth_bev_valid": valid}, [{"depth_bev": pred[0]}])
    out = m.evaluate()
    assert out["bev/RMSE"] == pytest.approx(math.sqrt((0.5**2 + 0.4**2) / 2))  # both valid columns
    assert out["bev/AbsRel"] == pytest.approx(0.4 / 2.0)  # only the 2 m column
    assert out["bev/delta1"] == pytest.approx(1.0)  # 2.4 / 2 = 1.2 < 1.25
    with pytest.raises(DataError, match="set zero_target_views"):
        depth_error_sums(pred, target, valid)
