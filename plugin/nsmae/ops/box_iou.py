"""Exact overlaps of rotated boxes: bird's-eye-view (BEV) rectangles and upright 3D boxes.

Box layouts (``D`` = the last dimension of the input, chosen by column count):

- ``D == 5``: a BEV rectangle ``(x, y, dx, dy, yaw)``.
- ``D >= 7``: a 3D box in the nsmae convention ``(x, y, z, dx, dy, dz, yaw, ...)``
  (geometric centre, ``dx`` along the heading, ``yaw`` counter-clockwise about +z
  from +x; extra columns such as velocity are ignored). Its BEV rectangle is
  columns ``(0, 1, 3, 4, 6)``.

Lengths in metres (any unit works, areas and volumes come out in its square and cube),
angles in radians. Negative sizes count as zero; a zero-size box overlaps nothing
(IoU 0, never NaN).

The intersection of two rectangles is computed exactly (up to floating-point
rounding): the intersection polygon's vertices are the corners of each rectangle
that lie inside the other plus the crossing points of their edges; they are sorted
by angle about their mean and their area is the shoelace sum. Everything is
vectorised over box pairs (no Python loop over boxes), works on any device, in
float32 or float64, and is computed only for pairs whose circumscribed circles
meet, in chunks of ``_CHUNK_PAIRS`` pairs, so that ``N x M`` problems need memory
for the ``(N, M)`` result plus one chunk. No gradients are promised.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["box_overlap_bev", "box_iou_rotated_bev", "box_iou_3d"]

# Box pairs handed to the polygon kernel at once (about 3 KiB of temporaries per pair).
_CHUNK_PAIRS = 1 << 16

# Relative tolerances (times the pair's length scale) for "on the boundary" tests.
_EPS = {torch.float32: 1e-5, torch.float64: 1e-10}

_BEV_COLUMNS = (0, 1, 3, 4, 6)


def _check_pair(boxes_a: Tensor, boxes_b: Tensor, aligned: bool, min_cols: int, name: str) -> None:
    for label, boxes in (("boxes_a", boxes_a), ("boxes_b", boxes_b)):
        if not isinstance(boxes, Tensor):
            raise TypeError(f"{name}: {label} must be a torch.Tensor, got {type(boxes).__name__}")
        if boxes.dim() != 2:
            raise ValueError(f"{name}: {label} must have shape (N, D), got {tuple(boxes.shape)}")
        cols = boxes.shape[1]
        if cols < min_cols or (min_cols == 5 and cols == 6):
            allowed = "5 columns (x, y, dx, dy, yaw) or " if min_cols == 5 else ""
            raise ValueError(
                f"{name}: {label} needs {allowed}at least 7 columns (x, y, z, dx, dy, dz, yaw), "
                f"got shape {tuple(boxes.shape)}"
            )
        if boxes.dtype not in _EPS:
            raise TypeError(f"{name}: {label} must be float32 or float64, got {boxes.dtype}")
    if boxes_a.dtype != boxes_b.dtype or boxes_a.device != boxes_b.device:
        raise ValueError(
            f"{name}: boxes_a ({boxes_a.dtype}, {boxes_a.device}) and boxes_b ({boxes_b.dtype}, "
            f"{boxes_b.device}) must share dtype and device"
        )
    if aligned and boxes_a.shape[0] != boxes_b.shape[0]:
        raise ValueError(
            f"{name}: aligned=True needs as many boxes in boxes_a as in boxes_b, "
            f"got {boxes_a.shape[0]} and {boxes_b.shape[0]}"
        )


def _bev(boxes: Tensor) -> Tensor:
    """(N, 5) ``(x, y, dx, dy, yaw)`` of (N, 5) or (N, >=7) boxes, sizes clamped to >= 0."""
    bev = boxes if boxes.shape[1] == 5 else boxes[:, list(_BEV_COLUMNS)]
    return torch.cat([bev[:, :2], bev[:, 2:4].clamp(min=0), bev[:, 4:5]], dim=1)


def _corners(centre: Tensor, half: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """(P, 4, 2) corners, counter-clockwise, of rectangles with (P, 2) centres and half sizes."""
    sx = centre.new_tensor([1.0, -1.0, -1.0, 1.0])
    sy = centre.new_tensor([1.0, 1.0, -1.0, -1.0])
    lx = sx * half[:, :1]
    ly = sy * half[:, 1:]
    x = centre[:, :1] + lx * cos[:, None] - ly * sin[:, None]
    y = centre[:, 1:] + lx * sin[:, None] + ly * cos[:, None]
    return torch.stack([x, y], dim=-1)


def _inside(points: Tensor, centre: Tensor, half: Tensor, cos: Tensor, sin: Tensor, eps: Tensor) -> Tensor:
    """(P, K) whether (P, K, 2) points lie in (or within ``eps`` of) the (P,) rectangles."""
    d = points - centre[:, None, :]
    u = d[..., 0] * cos[:, None] + d[..., 1] * sin[:, None]
    v = -d[..., 0] * sin[:, None] + d[..., 1] * cos[:, None]
    return (u.abs() <= half[:, :1] + eps[:, None]) & (v.abs() <= half[:, 1:] + eps[:, None])


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _intersection_kernel(a: Tensor, b: Tensor) -> Tensor:
    """(P,) intersection areas of the aligned (P, 5) BEV rectangle pairs ``a[k]``, ``b[k]``."""
    eps_rel = _EPS[a.dtype]
    # Work relative to the centre of a, so float32 keeps its digits far from the origin.
    ctr_a = torch.zeros_like(a[:, :2])
    ctr_b = b[:, :2] - a[:, :2]
    half_a, half_b = a[:, 2:4] / 2, b[:, 2:4] / 2
    cos_a, sin_a = torch.cos(a[:, 4]), torch.sin(a[:, 4])
    cos_b, sin_b = torch.cos(b[:, 4]), torch.sin(b[:, 4])
    scale = torch.cat([half_a, half_b, ctr_b.abs()], dim=1).amax(dim=1)
    eps = eps_rel * scale

    corners_a = _corners(ctr_a, half_a, cos_a, sin_a)
    corners_b = _corners(ctr_b, half_b, cos_b, sin_b)
    a_in_b = _inside(corners_a, ctr_b, half_b, cos_b, sin_b, eps)
    b_in_a = _inside(corners_b, ctr_a, half_a, cos_a, sin_a, eps)

    # Crossings of edge i of a (p + t * d1) with edge j of b (q + s * d2): (P, 4, 4).
    p = corners_a[:, :, None, :]
    d1 = (torch.roll(corners_a, -1, dims=1) - corners_a)[:, :, None, :]
    q = corners_b[:, None, :, :]
    d2 = (torch.roll(corners_b, -1, dims=1) - corners_b)[:, None, :, :]
    denom = _cross(d1, d2)
    w = q - p
    not_parallel = denom.abs() > eps_rel * torch.linalg.vector_norm(d1, dim=-1) * torch.linalg.vector_norm(
        d2, dim=-1
    )
    safe = torch.where(not_parallel, denom, torch.ones_like(denom))
    t = _cross(w, d2) / safe
    s = _cross(w, d1) / safe
    tol = eps_rel
    crosses = not_parallel & (t >= -tol) & (t <= 1 + tol) & (s >= -tol) & (s <= 1 + tol)
    crossings = p + t[..., None] * d1

    pts = torch.cat([corners_a, corners_b, crossings.flatten(1, 2)], dim=1)  # (P, 24, 2)
    valid = torch.cat([a_in_b, b_in_a, crosses.flatten(1, 2)], dim=1)  # (P, 24)

    vf = valid.to(pts.dtype)
    count = vf.sum(dim=1, keepdim=True).clamp(min=1)
    mean = (pts * vf[..., None]).sum(dim=1, keepdim=True) / count[..., None]
    rel = pts - mean
    angle = torch.atan2(rel[..., 1], rel[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 4.0))  # invalid points sort last
    order = angle.argsort(dim=1)
    rel = torch.gather(rel, 1, order[..., None].expand_as(rel))
    valid = torch.gather(valid, 1, order)
    # Invalid slots repeat the first vertex: their shoelace terms vanish and close the polygon.
    rel = torch.where(valid[..., None], rel, rel[:, :1, :].expand_as(rel))
    area = 0.5 * _cross(rel, torch.roll(rel, -1, dims=1)).sum(dim=1)
    limit = torch.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3])
    return torch.minimum(area.clamp(min=0), limit)


def _may_meet(a: Tensor, b: Tensor) -> Tensor:
    """Whether the circumscribed circles of broadcastable (..., 5) BEV rectangles meet."""
    reach = 0.5 * (torch.hypot(a[..., 2], a[..., 3]) + torch.hypot(b[..., 2], b[..., 3]))
    dist2 = (a[..., 0] - b[..., 0]) ** 2 + (a[..., 1] - b[..., 1]) ** 2
    nonzero = (a[..., 2] * a[..., 3] > 0) & (b[..., 2] * b[..., 3] > 0)
    return nonzero & (dist2 <= (reach * (1 + 1e-6)) ** 2)


def _pairwise(a: Tensor, b: Tensor, aligned: bool, pair_fn: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
    """Apply ``pair_fn`` (aligned rows -> (P,) overlaps) to every pair that may meet.

    ``a``, ``b`` are full box rows; their BEV rectangles decide which pairs may meet.
    Returns (N,) for ``aligned`` else (N, M); pairs that cannot meet get 0.
    """
    bev_a, bev_b = _bev(a), _bev(b)
    n, m = a.shape[0], b.shape[0]
    if aligned:
        out = a.new_zeros(n)
        idx = _may_meet(bev_a, bev_b).nonzero().squeeze(1)
        for s in range(0, idx.numel(), _CHUNK_PAIRS):
            k = idx[s : s + _CHUNK_PAIRS]
            out[k] = pair_fn(a[k], b[k])
        return out
    out = a.new_zeros((n, m))
    if n == 0 or m == 0:
        return out
    rows = max(1, (16 * _CHUNK_PAIRS) // m)  # bound the (rows, M) candidate mask
    for r0 in range(0, n, rows):
        near = _may_meet(bev_a[r0 : r0 + rows, None, :], bev_b[None, :, :])
        ii, jj = near.nonzero(as_tuple=True)
        for s in range(0, ii.numel(), _CHUNK_PAIRS):
            i, j = ii[s : s + _CHUNK_PAIRS], jj[s : s + _CHUNK_PAIRS]
            out[r0 + i, j] = pair_fn(a[r0 + i], b[j])
    return out


def _safe_ratio(num: Tensor, den: Tensor) -> Tensor:
    return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(num))


def box_overlap_bev(boxes_a: Tensor, boxes_b: Tensor, mode: str = "iou", aligned: bool = False) -> Tensor:
    """Overlap of rotated BEV rectangles.

    Args:
        boxes_a: (N, 5) ``(x, y, dx, dy, yaw)`` or (N, >=7) ``(x, y, z, dx, dy, dz, yaw, ...)``
            boxes (columns 0, 1, 3, 4, 6 are used), float32 or float64.
        boxes_b: (M, 5) or (M, >=7), same dtype and device as ``boxes_a``.
        mode: ``"iou"`` (intersection over union, in [0, 1]) or ``"intersection"``
            (intersection area, in squared input units).
        aligned: if True, overlap of ``boxes_a[i]`` with ``boxes_b[i]`` (needs N == M).

    Returns:
        (N, M) overlaps, or (N,) when ``aligned``; dtype and device of the inputs.
    """
    if mode not in ("iou", "intersection"):
        raise ValueError(f"box_overlap_bev: mode must be 'iou' or 'intersection', got {mode!r}")
    _check_pair(boxes_a, boxes_b, aligned, 5, "box_overlap_bev")
    bev_a, bev_b = _bev(boxes_a), _bev(boxes_b)
    inter = _pairwise(bev_a, bev_b, aligned, _intersection_kernel)
    if mode == "intersection":
        return inter
    area_a = bev_a[:, 2] * bev_a[:, 3]
    area_b = bev_b[:, 2] * bev_b[:, 3]
    union = area_a + area_b - inter if aligned else area_a[:, None] + area_b[None, :] - inter
    return _safe_ratio(inter, union).clamp(max=1)


def box_iou_rotated_bev(boxes_a: Tensor, boxes_b: Tensor, aligned: bool = False) -> Tensor:
    """IoU of rotated BEV rectangles: ``box_overlap_bev(boxes_a, boxes_b, "iou", aligned)``.

    ``boxes_a`` (N, 5) ``(x, y, dx, dy, yaw)`` or (N, >=7) nsmae boxes, ``boxes_b`` (M, 5 or >=7);
    returns (N, M) IoU in [0, 1], or (N,) when ``aligned``.
    """
    return box_overlap_bev(boxes_a, boxes_b, mode="iou", aligned=aligned)


def _volume_intersection(a: Tensor, b: Tensor) -> Tensor:
    """(P,) intersection volumes of aligned (P, >=7) upright 3D box pairs."""
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    return _intersection_kernel(_bev(a), _bev(b)) * (top - bottom).clamp(min=0)


def box_iou_3d(boxes_a: Tensor, boxes_b: Tensor, aligned: bool = False) -> Tensor:
    """IoU of upright 3D boxes rotated about z: BEV intersection x z overlap / union volume.

    Args:
        boxes_a: (N, >=7) ``(x, y, z, dx, dy, dz, yaw, ...)`` nsmae boxes (geometric centre),
            float32 or float64.
        boxes_b: (M, >=7), same dtype and device.
        aligned: if True, IoU of ``boxes_a[i]`` with ``boxes_b[i]`` (needs N == M).

    Returns:
        (N, M) IoU in [0, 1], or (N,) when ``aligned``.
    """
    _check_pair(boxes_a, boxes_b, aligned, 7, "box_iou_3d")
    a = torch.cat([boxes_a[:, :3], boxes_a[:, 3:6].clamp(min=0), boxes_a[:, 6:7]], dim=1)
    b = torch.cat([boxes_b[:, :3], boxes_b[:, 3:6].clamp(min=0), boxes_b[:, 6:7]], dim=1)
    inter = _pairwise(a, b, aligned, _volume_intersection)
    vol_a = a[:, 3] * a[:, 4] * a[:, 5]
    vol_b = b[:, 3] * b[:, 4] * b[:, 5]
    union = vol_a + vol_b - inter if aligned else vol_a[:, None] + vol_b[None, :] - inter
    return _safe_ratio(inter, union).clamp(max=1)
