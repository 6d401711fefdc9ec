"""3D boxes ``(x, y, z, dx, dy, dz, yaw[, vx, vy])`` in the sample's lidar frame (docs/conventions.md, "Boxes").

Geometric centre, ``dx`` length along the heading, ``dy`` width, ``dz`` height, ``yaw`` counter-clockwise
about +z from +x, wrapped to [-pi, pi); velocity in m/s in the same frame. NumPy, float64 inside.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["box_corners", "wrap_angle", "valid_box_mask", "transform_points", "transform_boxes", "points_in_boxes"]


def box_corners(boxes) -> np.ndarray:
    """Corners (M, 8, 3) of (M, >= 7) boxes ``(x, y, z, dx, dy, dz, yaw)`` (NumPy, float64).

    Corners 0-3 are the bottom face counter-clockwise, 4-7 the top face above them; corners 0 and 1 are at
    the front (+dx / 2 along the heading).
    """
    arr = np.asarray(boxes, np.float64)
    boxes = arr.reshape(-1, arr.shape[-1] if arr.size else 7)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    lx, ly, lz = boxes[:, 3:4] * sx, boxes[:, 4:5] * sy, boxes[:, 5:6] * sz  # (M, 8) each
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    return np.stack([boxes[:, 0:1] + c * lx - s * ly, boxes[:, 1:2] + s * lx + c * ly, boxes[:, 2:3] + lz], axis=-1)


def wrap_angle(yaw):
    """Wrap angles (float, NumPy array or tensor) to [-pi, pi)."""
    return (yaw + math.pi) % (2 * math.pi) - math.pi


def valid_box_mask(boxes):
    """(...,) True where a box (NumPy array or tensor, (..., >= 7)) is one: ``(x, y, z, dx, dy, dz, yaw)`` finite
    and every size > 0. A decoder's ``exp(log-size)`` under- or overflows to 0 or inf early in training; such a
    prediction is dropped before NMS and the metrics (which refuse it)."""
    b = boxes[..., :7]
    finite = b.isfinite() if hasattr(b, "isfinite") else np.isfinite(b)
    return finite.all(-1) & (b[..., 3:6] > 0).all(-1)


def transform_points(xyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(P, 3) points mapped by a 4x4 matrix (computed in float64, returned in xyz's dtype)."""
    t = np.asarray(t, dtype=np.float64)
    return (xyz.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(xyz.dtype, copy=False)


def transform_boxes(boxes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, 7 or 9) boxes mapped by a 4x4 similarity of the lidar frame (rotation / flip about z, uniform scale).

    Centre ``T c``; yaw from the mapped heading vector; ``dx, dy`` times the
    BEV scale ``sqrt(|det T[:2, :2]|)``, ``dz`` times ``|T[2, 2]|``; velocity
    ``T[:2, :2] v``.
    """
    t = np.asarray(t, dtype=np.float64)
    b = boxes.astype(np.float64).copy()
    lin = t[:2, :2]
    scale = math.sqrt(abs(np.linalg.det(lin)))
    b[:, :3] = b[:, :3] @ t[:3, :3].T + t[:3, 3]
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], axis=1) @ lin.T
    b[:, 6] = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    b[:, 3:5] *= scale
    b[:, 5] *= abs(t[2, 2])
    if b.shape[1] >= 9:
        b[:, 7:9] = b[:, 7:9] @ lin.T
    return b.astype(boxes.dtype, copy=False)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(M,) number of points inside each box.

    Args:
        points: (N, >=3) points.
        boxes: (M, >=7) boxes ``(x, y, z, dx, dy, dz, yaw)`` in the points' frame.
        margin: grow every box by this many metres on each side (a surface return whose noise-free
            position lies exactly on the box face counts as inside).

    Only the points whose x lies within each box's bounding circle are tested: the points are sorted
    by x once and each box takes its slice, so the work is about the points near the boxes.
    """
    pts = np.asarray(points, np.float64)[:, :3]
    boxes = np.asarray(boxes, np.float64)
    boxes = boxes.reshape(-1, 7) if boxes.ndim == 1 else boxes
    M = len(boxes)
    counts = np.zeros(M, np.int64)
    if M == 0 or len(pts) == 0:
        return counts
    half = boxes[:, 3:6] / 2 + margin
    radius = np.linalg.norm(half[:, :2], axis=1)
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    lo = np.searchsorted(xs, boxes[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, boxes[:, 0] + radius, side="right")
    n = np.maximum(hi - lo, 0)
    if n.sum() == 0:
        return counts
    box = np.repeat(np.arange(M), n)
    first = np.cumsum(n) - n
    idx = order[lo[box] + np.arange(int(n.sum())) - np.repeat(first, n)]  # candidate (point, box) pairs
    c, s = np.cos(boxes[box, 6]), np.sin(boxes[box, 6])
    dx, dy = pts[idx, 0] - boxes[box, 0], pts[idx, 1] - boxes[box, 1]
    inside = (np.abs(c * dx + s * dy) <= half[box, 0]) & (np.abs(-s * dx + c * dy) <= half[box, 1])
    inside &= np.abs(pts[idx, 2] - boxes[box, 2]) <= half[box, 2]
    return np.bincount(box[inside], minlength=M).astype(np.int64)
