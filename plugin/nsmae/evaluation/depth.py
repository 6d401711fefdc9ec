"""Depth reconstruction metrics: AbsRel, RMSE and delta < 1.25.

Over the pixels that have a target depth ``d`` (``d > 0``, or an explicit
validity mask), with predicted depth ``p`` (metres):

* ``AbsRel = mean(|p - d| / d)``
* ``RMSE = sqrt(mean((p - d)^2))`` (metres)
* ``delta1 = mean(max(p / d, d / p) < 1.25)``; a prediction ``p <= 0`` counts as wrong.

The means are over all valid pixels of the whole dataset: the metric keeps the
sums and the pixel count in float64 and divides at the end, so an image with
many lidar returns weighs more than one with few (this is not a mean of
per-image means). A NaN prediction makes AbsRel and RMSE NaN and counts as
wrong for delta1.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.base import BaseMetric
from nsmae.registry import METRICS

__all__ = ["depth_error_sums", "depth_metrics_from_sums", "DepthMetric"]

_DELTA = 1.25


def _as_tensor(x: Any, device: torch.device | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.detach().to(device=device, dtype=torch.float64)


def depth_error_sums(pred: Any, target: Any, valid: Any | None = None, allow_zero: bool = False) -> dict[str, float]:
    """Sums of the per-pixel errors over the valid pixels of one or more depth maps.

    Args:
        pred: predicted depth in metres, any shape (e.g. ``(N_cam, H, W)``).
        target: target depth in metres, the same shape; ``<= 0`` means no target.
        valid: optional mask of the same shape, 1 where a target exists; every
            valid pixel must have a target > 0, unless ``allow_zero``.
        allow_zero: a valid target may be 0 (BEV depth measured from the top of the range is 0
            where the top voxel layer is occupied): such pixels count in RMSE but not in the
            relative metrics (AbsRel, delta1), which ``count_pos`` normalises.
    Returns:
        ``{"count": valid pixels, "abs_rel": sum |p - d| / d, "sq_err": sum (p - d)^2,
        "delta1": pixels with max(p / d, d / p) < 1.25}``, floats.
    """
    target = _as_tensor(target)
    pred = _as_tensor(pred, target.device)
    if pred.shape != target.shape:
        raise DataError(f"depth: prediction {tuple(pred.shape)} and target {tuple(target.shape)} shapes differ")
    if valid is None:
        mask = target > 0
    else:
        mask = _as_tensor(valid, target.device) != 0
        if mask.shape != target.shape:
            raise DataError(f"depth: validity mask {tuple(mask.shape)} and target {tuple(target.shape)} shapes differ")
        if allow_zero:
            if not (target[mask] >= 0).all():
                raise DataError("depth: the validity mask marks pixels whose target depth is negative")
        elif not (target[mask] > 0).all():
            raise DataError("depth: the validity mask marks pixels whose target depth is not > 0 "
                            "(for a view whose targets may be 0, e.g. BEV depth, set zero_target_views)")
    p_all, d_all = pred[mask], target[mask]
    pos = d_all > 0
    p, d = p_all[pos], d_all[pos]
    ratio = torch.maximum(p / d, d / p)
    return {
        "count": float(mask.sum().item()),
        "count_pos": float(pos.sum().item()),
        "abs_rel": float(((p - d).abs() / d).sum().item()),
        "sq_err": float(((p_all - d_all) ** 2).sum().item()),
        "delta1": float(((p > 0) & (ratio < _DELTA)).sum().item()),
    }


def depth_metrics_from_sums(sums: Mapping[str, float]) -> dict[str, float]:
    """``{"AbsRel", "RMSE", "delta1"}`` from summed :func:`depth_error_sums`; NaN without valid pixels."""
    n, n_pos = sums["count"], sums.get("count_pos", sums["count"])
    nan = float("nan")
    return {
        "AbsRel": sums["abs_rel"] / n_pos if n_pos else nan,
        "RMSE": float(np.sqrt(sums["sq_err"] / n)) if n else nan,
        "delta1": sums["delta1"] / n_pos if n_pos else nan,
    }


@METRICS.register_module()
class DepthMetric(BaseMetric):
    """Depth reconstruction metrics per view, over an evaluation run (see the module docstring).

    For each view ``v`` in ``views`` it reads, per batch of B samples:

    * ``predictions[i]['depth_<v>']``: predicted depth (m) of sample i, e.g. ``(N_cam, H, W)``;
    * ``batch['depth_<v>_target']``: B target depth maps (m), ``(B, ...)``, 0 where there is no target;
    * ``batch['depth_<v>_valid']`` (optional): ``(B, ...)``, 1 where a target exists.

    and returns ``<v>/AbsRel``, ``<v>/RMSE`` (m) and ``<v>/delta1``.

    Args:
        views: view names, e.g. ``('per', 'bev')`` (perspective and BEV depth).
        zero_target_views: views whose valid targets may be 0 (``'bev'``: depth from the top of the
            range); their zero targets count in RMSE, not in AbsRel / delta1.
        prefix: prefix of every returned name.
    """

    def __init__(self, views: Sequence[str] = ("per", "bev"), zero_target_views: Sequence[str] = ("bev",),
                 prefix: str | None = None):
        super().__init__(prefix=prefix)
        if isinstance(views, str) or not views:
            raise ConfigError(f"DepthMetric: views must be a non-empty sequence of names, got {views!r}")
        self.views = tuple(views)
        self.zero_target_views = frozenset(zero_target_views)

    def process(self, batch: dict, predictions: list) -> None:
        entry = {}
        for view in self.views:
            key_t, key_v, key_p = f"depth_{view}_target", f"depth_{view}_valid", f"depth_{view}"
            if key_t not in batch:
                raise DataError(f"DepthMetric: the batch has no {key_t!r} (it has {sorted(batch)})")
            target, valid = batch[key_t], batch.get(key_v)
            if len(target) != len(predictions):
                raise DataError(f"DepthMetric: {len(predictions)} predictions for {len(target)} {key_t!r}")
            total = {"count": 0.0, "count_pos": 0.0, "abs_rel": 0.0, "sq_err": 0.0, "delta1": 0.0}
            for i, pred in enumerate(predictions):
                if key_p not in pred:
                    raise DataError(f"DepthMetric: prediction {i} has no {key_p!r} (it has {sorted(pred)})")
                sums = depth_error_sums(pred[key_p], target[i], None if valid is None else valid[i],
                                        allow_zero=view in self.zero_target_views)
                total = {k: total[k] + sums[k] for k in total}
            entry[view] = total
        self.results.append(entry)

    def compute_metrics(self, results: list) -> dict[str, float]:
        out = {}
        for view in self.views:
            sums = {k: sum(r[view][k] for r in results) for k in ("count", "count_pos", "abs_rel", "sq_err", "delta1")}
            out.update({f"{view}/{name}": v for name, v in depth_metrics_from_sums(sums).items()})
        return out
