"""Greedy non-maximum suppression of 3D detections: rotated BEV IoU NMS and CenterPoint's circle NMS.

All three functions give exactly the set of the textbook sequential loop: visit the boxes by descending
score (ties by input order) and keep a box unless a box kept before it suppresses it. Rather than
looping over candidates, the pairwise suppression matrix is computed once, vectorised
(:func:`nsmae.ops.box_iou.box_iou_rotated_bev`, or squared centre distances), and each step of the loop
keeps the first box still alive and drops, in one vectorised operation, every later box it suppresses,
so the loop runs once per KEPT box (at most ``max_out`` times). The IoU matrix takes O(N^2) memory:
callers cap N first (CenterPoint's ``pre_max_size``, 1000).

- :func:`nms_rotated_bev`: a box is suppressed by a kept box whose rotated BEV IoU with it is greater
  than ``iou_threshold`` (mmdet3d's ``nms_bev``).
- :func:`circle_nms`: a box is suppressed by a kept box whose centre lies within ``dist_threshold`` metres
  (distance <= threshold, CenterPoint's ``circle_nms``; note CenterPoint compares the SQUARED distance
  with its ``min_radius`` setting, so its ``min_radius`` is ``dist_threshold ** 2`` here).
- :func:`batched_nms_rotated_bev`: rotated NMS within each label only: boxes of different labels are
  moved apart by a label-dependent offset (torchvision's ``batched_nms`` trick), so they never overlap
  and the circumscribed-circle test of the IoU kernel skips their pairs.

Every function returns the kept indices into the input, in descending score order.
"""

from __future__ import annotations

import torch

from nsmae.ops.box_iou import box_iou_rotated_bev
from nsmae.typing import Tensor

__all__ = ["nms_rotated_bev", "circle_nms", "batched_nms_rotated_bev"]


def _check(name: str, boxes: Tensor, scores: Tensor, min_cols: int, what: str) -> None:
    if not isinstance(boxes, Tensor) or not isinstance(scores, Tensor):
        raise TypeError(f"{name}: boxes and scores must be torch.Tensors, got {type(boxes).__name__} and "
                        f"{type(scores).__name__}")
    if boxes.dim() != 2 or boxes.shape[1] < min_cols:
        raise ValueError(f"{name}: boxes must have shape (N, {what}), got {tuple(boxes.shape)}")
    if scores.shape != (boxes.shape[0],):
        raise ValueError(f"{name}: scores must have shape ({boxes.shape[0]},) to match the boxes, got "
                         f"{tuple(scores.shape)}")
    if not boxes.is_floating_point() or not scores.is_floating_point():
        raise TypeError(f"{name}: boxes and scores must be floating point, got {boxes.dtype} and {scores.dtype}")


def _check_max_out(name: str, max_out: int | None) -> None:
    if max_out is None:
        return
    if not isinstance(max_out, int) or isinstance(max_out, bool):
        raise TypeError(f"{name}: max_out must be None or an int >= 0, got {max_out!r}")
    if max_out < 0:
        raise ValueError(f"{name}: max_out must be None or an int >= 0, got {max_out!r}")


def _greedy(suppress: Tensor, order: Tensor, max_out: int | None) -> Tensor:
    """Kept indices (into the input) of greedy NMS.

    Args:
        suppress: (N, N) bool, ``suppress[i, j]``: sorted box i, if kept, suppresses sorted box j
            (entries with j <= i are never used).
        order: (N,) input index of each sorted position (descending score).
        max_out: stop after this many kept boxes (None: no cap).
    """
    n = order.numel()
    limit = n if max_out is None else min(n, max_out)
    alive = torch.ones(n, dtype=torch.bool, device=order.device)
    kept = []
    while len(kept) < limit:
        # The first alive position is the next box the sequential loop would keep; every earlier
        # position is already dead (kept or suppressed), so row i only ever removes later boxes.
        i = int(torch.argmax(alive.to(torch.uint8)))
        if not bool(alive[i]):
            break
        kept.append(i)
        alive &= ~suppress[i]
        alive[i] = False
    pos = torch.as_tensor(kept, dtype=torch.long, device=order.device)
    return order[pos]


def _sorted(scores: Tensor) -> Tensor:
    return torch.sort(scores, descending=True, stable=True).indices


def nms_rotated_bev(boxes: Tensor, scores: Tensor, iou_threshold: float, max_out: int | None = None) -> Tensor:
    """Greedy NMS on rotated BEV rectangles.

    Args:
        boxes: (N, 5) ``(x, y, dx, dy, yaw)`` or (N, >=7) ``(x, y, z, dx, dy, dz, yaw, ...)`` boxes in metres
            (the BEV rectangle is columns 0, 1, 3, 4, 6), float32 or float64.
        scores: (N,) scores; higher is kept first (ties: lower input index first).
        iou_threshold: a box is suppressed by a kept box with BEV IoU strictly greater than this.
        max_out: keep at most this many boxes (the highest-scored survivors); None keeps all.

    Returns:
        (K,) long indices into ``boxes``, in descending score order.
    """
    _check("nms_rotated_bev", boxes, scores, 5, "5) or (N, >=7")
    _check_max_out("nms_rotated_bev", max_out)
    if boxes.shape[1] == 6:
        raise ValueError(f"nms_rotated_bev: boxes need 5 columns (x, y, dx, dy, yaw) or at least 7, got "
                         f"{tuple(boxes.shape)}")
    order = _sorted(scores)
    if order.numel() == 0:
        return order
    b = boxes[order]
    iou = box_iou_rotated_bev(b, b)
    return _greedy(iou > iou_threshold, order, max_out)


def circle_nms(centers_xy: Tensor, scores: Tensor, dist_threshold: float, max_out: int | None = None) -> Tensor:
    """CenterPoint's greedy circle NMS on BEV centre distance.

    Args:
        centers_xy: (N, >=2) box centres; columns 0 and 1 are x and y in metres (a full box row works).
        scores: (N,) scores; higher is kept first (ties: lower input index first).
        dist_threshold: a box is suppressed by a kept box whose centre is at most this far (metres).
            CenterPoint's ``min_radius`` is the square of this (its ``circle_nms`` compares squared distances).
        max_out: keep at most this many boxes; None keeps all.

    Returns:
        (K,) long indices into ``centers_xy``, in descending score order.
    """
    _check("circle_nms", centers_xy, scores, 2, ">=2")
    _check_max_out("circle_nms", max_out)
    order = _sorted(scores)
    if order.numel() == 0:
        return order
    xy = centers_xy[order, :2]
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)  # (N, N) squared distances
    return _greedy(d2 <= float(dist_threshold) ** 2, order, max_out)


def batched_nms_rotated_bev(boxes: Tensor, scores: Tensor, labels: Tensor, iou_threshold: float,
                            max_out: int | None = None) -> Tensor:
    """Rotated BEV NMS within each label: boxes of different labels never suppress each other.

    The boxes of label ``l`` are shifted along x by ``l * span`` (span: the extent of all boxes plus their
    largest diagonal), in float64 so the shift costs no precision, which turns the per-label problems into
    one; ``max_out`` then caps the merged result (highest scores over all labels).

    Args:
        boxes: (N, 5) or (N, >=7) boxes as for :func:`nms_rotated_bev`.
        scores: (N,) scores.
        labels: (N,) integer labels (any values, e.g. class indices).
        iou_threshold: IoU above which a kept box suppresses a box of its own label.
        max_out: keep at most this many boxes overall; None keeps all.

    Returns:
        (K,) long indices into ``boxes``, in descending score order.
    """
    _check("batched_nms_rotated_bev", boxes, scores, 5, "5) or (N, >=7")
    if labels.shape != scores.shape:
        raise ValueError(f"batched_nms_rotated_bev: labels must be an integer tensor of shape {tuple(scores.shape)}, "
                         f"got {labels.dtype} {tuple(labels.shape)}")
    if labels.is_floating_point():
        raise TypeError(f"batched_nms_rotated_bev: labels must be an integer tensor of shape {tuple(scores.shape)}, "
                        f"got {labels.dtype} {tuple(labels.shape)}")
    if boxes.shape[1] == 6:
        raise ValueError(f"batched_nms_rotated_bev: boxes need 5 columns or at least 7, got {tuple(boxes.shape)}")
    _check_max_out("batched_nms_rotated_bev", max_out)
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    bev = (boxes if boxes.shape[1] == 5 else boxes[:, [0, 1, 3, 4, 6]]).double()
    reach = torch.hypot(bev[:, 2].clamp(min=0), bev[:, 3].clamp(min=0)).max()
    span = bev[:, 0].max() - bev[:, 0].min() + 2 * reach + 1.0
    _, rank = torch.unique(labels, return_inverse=True)  # dense 0..L-1, so the shift stays small
    shifted = bev.clone()
    shifted[:, 0] += rank.double() * span
    return nms_rotated_bev(shifted, scores, iou_threshold, max_out)
