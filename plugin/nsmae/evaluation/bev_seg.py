"""BEV map segmentation IoU, as BEVFusion evaluates it.

The maps are BEV grids ``(B, C, Y, X)`` (one channel per map layer, rows along
y, columns along x, origin at (x_min, y_min)); for nuScenes they cover
[-50, 50] m x [-50, 50] m of the lidar frame at 0.5 m, so Y = X = 200. The
layers are :data:`MAP_CLASSES`, in the package's order.

A pixel is predicted positive at threshold t when its probability is ``>= t``
(the thresholds in float32, compared as BEVFusion's ``evaluate_map`` does), and
is a GT positive when its GT value is non-zero. True positives, false positives
and false negatives are summed over the whole dataset per class and threshold
(not averaged per sample), then ``IoU = TP / (TP + FP + FN + 1e-7)`` (BEVFusion's
formula: 0 for a class never present nor predicted). Each class reports its best
IoU over the thresholds (BEVFusion's ``iou@max``) with that threshold, and its IoU
at 0.5; ``mIoU`` is the mean of the best IoUs (what BEVFusion reports as
``map/mean/iou@max``), ``mIoU@0.5`` the mean at the fixed threshold 0.5. Counts
are int64 (BEVFusion's float32 sums lose exactness beyond 2**24 pixels).

An optional validity mask (1 = the pixel has a target) restricts the counts to
valid pixels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.base import BaseMetric
from nsmae.registry import METRICS
from nsmae.structures import MAP_LAYERS, Geometry

__all__ = ["MAP_CLASSES", "BEVFUSION_THRESHOLDS", "bev_seg_counts", "summarize_bev_seg", "BEVSegMetric"]

#: BEV map layers, in the package's channel order (docs/conventions.md, "Classes and map layers").
MAP_CLASSES = MAP_LAYERS
#: The probability thresholds BEVFusion sweeps.
BEVFUSION_THRESHOLDS = (0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65)
_EPS = 1e-7  # BEVFusion's IoU denominator epsilon


def _as_tensor(x: Any, device: torch.device | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.detach().to(device) if device is not None else t.detach()


def bev_seg_counts(pred: Any, gt: Any, thresholds: Sequence[float] = BEVFUSION_THRESHOLDS,
                   valid: Any | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True positive, false positive and false negative pixel counts per class and threshold.

    Args:
        pred: probabilities, ``(C, Y, X)`` or ``(B, C, Y, X)`` (tensor or array).
        gt: GT masks of the same shape; non-zero is positive.
        thresholds: T probability thresholds; positive is ``pred >= threshold``.
        valid: optional mask, 1 where the pixel counts: the shape of ``gt``, or
            that shape without the class axis (``(Y, X)`` / ``(B, Y, X)``).
    Returns:
        ``(tp, fp, fn)``, each an int64 array ``(C, T)``.
    """
    pred = _as_tensor(pred)
    gt = _as_tensor(gt, pred.device)
    if pred.shape != gt.shape or pred.dim() not in (3, 4):
        raise DataError(f"BEV segmentation: predictions {tuple(pred.shape)} and GT {tuple(gt.shape)} must have the "
                        f"same shape, (C, Y, X) or (B, C, Y, X)")
    if not pred.is_floating_point():
        raise DataError(f"BEV segmentation: predictions must be float probabilities, got {pred.dtype}")
    num_classes = pred.shape[-3]
    thr = torch.tensor(list(thresholds), dtype=torch.float32, device=pred.device)
    p = pred.movedim(-3, 0).reshape(num_classes, -1, 1) >= thr  # (C, N, T)
    g = gt.movedim(-3, 0).reshape(num_classes, -1, 1) != 0  # (C, N, 1)
    if valid is not None:
        v = _as_tensor(valid, pred.device) != 0
        if v.shape == gt.shape[:-3] + gt.shape[-2:]:
            v = v.unsqueeze(-3).expand(gt.shape)
        if v.shape != gt.shape:
            raise DataError(f"BEV segmentation: the validity mask {tuple(v.shape)} must have the GT's shape "
                            f"{tuple(gt.shape)}, or that shape without the class axis")
        v = v.movedim(-3, 0).reshape(num_classes, -1, 1)
        p = p & v
        g = g & v
    tp = (p & g).sum(1)
    fp = (p & ~g).sum(1)
    fn = (~p & g).sum(1)
    return tuple(c.cpu().numpy().astype(np.int64) for c in (tp, fp, fn))


def summarize_bev_seg(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray,
                      thresholds: Sequence[float] = BEVFUSION_THRESHOLDS,
                      classes: Sequence[str] = MAP_CLASSES) -> dict[str, float]:
    """IoUs from summed counts.

    Args:
        tp, fp, fn: ``(C, T)`` counts summed over the dataset.
        thresholds: the T thresholds (must include 0.5).
        classes: the C class names.
    Returns:
        ``{"mIoU", "mIoU@0.5", "<class>/IoU" (best over thresholds), "<class>/best_threshold",
        "<class>/IoU@0.5"}``, IoUs as fractions in [0, 1].
    """
    ths = np.asarray(thresholds, dtype=np.float64)
    at_half = np.flatnonzero(np.isclose(ths, 0.5))
    if len(at_half) != 1:
        raise ConfigError(f"BEV segmentation: the thresholds must include 0.5 once, got {list(thresholds)}")
    iou = np.asarray(tp, np.float64) / (np.asarray(tp) + np.asarray(fp) + np.asarray(fn) + _EPS)
    if iou.shape != (len(classes), len(ths)):
        raise DataError(f"BEV segmentation: counts of shape {iou.shape} do not fit {len(classes)} classes x "
                        f"{len(ths)} thresholds")
    best = iou.argmax(1)
    out = {"mIoU": float(iou.max(1).mean()), "mIoU@0.5": float(iou[:, at_half[0]].mean())}
    for c, name in enumerate(classes):
        out[f"{name}/IoU"] = float(iou[c, best[c]])
        out[f"{name}/best_threshold"] = float(ths[best[c]])
        out[f"{name}/IoU@0.5"] = float(iou[c, at_half[0]])
    return out


@METRICS.register_module()
class BEVSegMetric(BaseMetric):
    """BEV map segmentation IoU over an evaluation run (see the module docstring).

    Reads, per batch of B samples:

    * ``predictions[i]['masks_bev']``: ``(C, Y, X)`` probabilities of sample i;
    * ``batch['gt_masks_bev']``: ``(B, C, Y, X)`` GT masks (or a list of B ``(C, Y, X)``);
    * ``batch['gt_masks_bev_valid']`` (optional): ``(B, Y, X)`` or ``(B, C, Y, X)``, 1 where the pixel counts.

    Tensors (any device) or NumPy arrays. Only the ``(C, T)`` counts are kept.

    Args:
        map_classes: the C layer names, in channel order.
        thresholds: probability thresholds to sweep (must include 0.5).
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the runner): the maps must
            be its ``map_shape`` ``(Y, X)``; None skips the shape check.
        prefix: prefix of every returned name.
    """

    def __init__(self, map_classes: Sequence[str] = MAP_CLASSES, thresholds: Sequence[float] = BEVFUSION_THRESHOLDS,
                 geometry: Geometry | Mapping | None = None, prefix: str | None = None):
        super().__init__(prefix=prefix)
        self.map_classes = tuple(map_classes)
        self.thresholds = tuple(float(t) for t in thresholds)
        if sum(np.isclose(t, 0.5) for t in self.thresholds) != 1:
            raise ConfigError(f"BEVSegMetric: thresholds must include 0.5 once, got {list(self.thresholds)}")
        self.grid_size = None if geometry is None else Geometry.build(geometry, "BEVSegMetric").map_shape

    def process(self, batch: dict, predictions: list) -> None:
        if "gt_masks_bev" not in batch:
            raise DataError(f"BEVSegMetric: the batch has no 'gt_masks_bev' (it has {sorted(batch)})")
        gt, valid = batch["gt_masks_bev"], batch.get("gt_masks_bev_valid")
        if len(gt) != len(predictions):
            raise DataError(f"BEVSegMetric: {len(predictions)} predictions for {len(gt)} GT maps")
        total = np.zeros((3, len(self.map_classes), len(self.thresholds)), np.int64)
        for i, pred in enumerate(predictions):
            if "masks_bev" not in pred:
                raise DataError(f"BEVSegMetric: prediction {i} has no 'masks_bev' (it has {sorted(pred)})")
            masks = pred["masks_bev"]
            shape = tuple(masks.shape)
            expected = (len(self.map_classes), *self.grid_size) if self.grid_size else None
            if len(shape) != 3 or shape[0] != len(self.map_classes) or (expected and shape != expected):
                raise DataError(f"BEVSegMetric: prediction {i} 'masks_bev' has shape {shape}; expected (C, Y, X) = "
                                f"{expected or (len(self.map_classes), 'Y', 'X')} for classes {list(self.map_classes)}")
            total += np.stack(bev_seg_counts(masks, gt[i], self.thresholds, None if valid is None else valid[i]))
        self.results.append(total)

    def compute_metrics(self, results: list) -> dict[str, float]:
        tp, fp, fn = np.sum(results, axis=0) if results else np.zeros((3, len(self.map_classes), len(self.thresholds)))
        return summarize_bev_seg(tp, fp, fn, self.thresholds, self.map_classes)
