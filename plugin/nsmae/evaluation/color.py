"""Colour reconstruction metric: PSNR of the rendered images against the unmasked input images.

Per camera image of the render grid, ``PSNR = 10 log10(1 / MSE)`` with ``MSE`` the mean over its pixels and
RGB channels of ``(rendered - target)^2`` (both in [0, 1]); the metric is the mean over all images of the run
(nerfstudio's convention: a mean of per-image PSNRs), plus the dataset-wide ``MSE``. The target is what the
colour loss trains against: the pre-trainer's predictions carry it (``color_per_target``, the unmasked image
averaged to the render grid), so a run that trains colour only can pick its best checkpoint by what it trains.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.base import BaseMetric
from nsmae.registry import METRICS

__all__ = ["ColorMetric", "psnr"]


def psnr(mse: np.ndarray | float) -> np.ndarray | float:
    """``10 log10(1 / mse)`` for colours in [0, 1]; inf where ``mse == 0``."""
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(1.0 / np.asarray(mse, dtype=np.float64))


@METRICS.register_module()
class ColorMetric(BaseMetric):
    """``<view>/PSNR`` (dB, mean over camera images) and ``<view>/MSE`` of rendered colour.

    Reads ``predictions[i]['color_<view>']`` and ``predictions[i]['color_<view>_target']``, (N_cam, 3, H, W).

    Args:
        views: the rendered views (``('per',)``).
        prefix: prefix of every returned name.
    """

    def __init__(self, views: Sequence[str] = ("per",), prefix: str | None = None):
        super().__init__(prefix=prefix)
        if isinstance(views, str) or not views:
            raise ConfigError(f"ColorMetric: views must be a non-empty sequence of names, got {views!r}")
        self.views = tuple(views)

    def process(self, batch: dict, predictions: list) -> None:
        entry = {}
        for view in self.views:
            key_p, key_t = f"color_{view}", f"color_{view}_target"
            sq = []
            for i, pred in enumerate(predictions):
                if key_p not in pred or key_t not in pred:
                    raise DataError(f"ColorMetric: prediction {i} has no {key_p!r} / {key_t!r} (it has "
                                    f"{sorted(pred)}); the model must render colour ({view!r} render head)")
                p = torch.as_tensor(pred[key_p]).detach().double().cpu()
                t = torch.as_tensor(pred[key_t]).detach().double().cpu()
                if p.shape != t.shape or p.dim() < 3:
                    raise DataError(f"ColorMetric: {key_p} {tuple(p.shape)} and {key_t} {tuple(t.shape)} must be "
                                    f"(N_cam, 3, H, W) of the same shape")
                err = (p - t).square().flatten(1).mean(1)  # (N_cam,) per-image MSE
                sq.extend(err.tolist())
            entry[view] = {"mse": sq}
        self.results.append(entry)

    def compute_metrics(self, results: list) -> dict[str, float]:
        out = {}
        for view in self.views:
            mse = np.concatenate([np.asarray(r[view]["mse"], dtype=np.float64) for r in results]) if results else \
                np.zeros(0)
            out[f"{view}/PSNR"] = float(np.mean(psnr(mse))) if len(mse) else float("nan")
            out[f"{view}/MSE"] = float(mse.mean()) if len(mse) else float("nan")
        return out
