"""Lidar-frame boxes <-> nuScenes global-frame boxes (ground truth and submission format).

Our boxes (docs/conventions.md, "Boxes") are ``(x, y, z, dx, dy, dz, yaw[, vx, vy])`` in a
sample's lidar frame: geometric centre, ``dx`` along the heading, ``yaw``
counter-clockwise about +z. nuScenes boxes live in the global frame:
``translation`` (the centre), ``size = (w, l, h) = (dy, dx, dz)``,
``rotation`` a unit quaternion ``(w, x, y, z)`` and ``velocity (vx, vy)``.

With ``lidar2global = ego2global @ lidar2ego`` (rotation ``Q``, translation ``t``):

- ``translation = Q @ centre + t``;
- ``rotation = quaternion(Q @ Rz(yaw))`` (the box's full orientation: the
  sensor's small pitch and roll make it a general rotation, as the devkit's
  ``Box.rotate`` does), with ``w >= 0``;
- ``velocity = (Q @ [vx, vy, 0])[:2]`` (a direction: rotated, not translated).

The inverse (:func:`global_boxes_to_lidar`) takes ``yaw`` as the heading of
the box's x axis in the lidar frame, ``atan2(R[1, 0], R[0, 0])`` of
``R = Q^T @ rotation``, the devkit's ``quaternion_yaw``.

:class:`~nsmae.evaluation.nuscenes.NuScenesMetric` turns a detector's lidar-frame
predictions into submission boxes with :func:`lidar_boxes_to_nusc`;
:meth:`MultiModalDataset.get_nusc_gt` makes the matching ground truth with
:func:`nusc_gt_boxes`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.structures.arrays import to_numpy
from nsmae.structures.boxes import wrap_angle
from nsmae.structures.classes import CLASSES, DEFAULT_ATTRIBUTE

__all__ = [
    "rotmat_to_quaternion",
    "quaternion_to_rotmat",
    "lidar_boxes_to_global",
    "global_boxes_to_lidar",
    "default_attributes",
    "lidar_boxes_to_nusc",
    "nusc_gt_boxes",
]

_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")


def rotmat_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices: (M, 3, 3) -> (M, 4).

    Shepperd's method, vectorised: each matrix uses the largest of
    ``w, x, y, z`` as its pivot, so the result is accurate for every rotation.
    """
    r = to_numpy(r).reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    diag = np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)  # (M, 4)
    pivot = np.argmax(diag, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):  # the non-pivot candidates may divide by ~0; unused
        s = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2  # 4 w
        qw = np.stack([s / 4, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                       (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1)
        sx = np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 0.0)) * 2
        qx = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / sx, sx / 4, (r[:, 0, 1] + r[:, 1, 0]) / sx,
                       (r[:, 0, 2] + r[:, 2, 0]) / sx], axis=1)
        sy = np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 0.0)) * 2
        qy = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / sy, (r[:, 0, 1] + r[:, 1, 0]) / sy, sy / 4,
                       (r[:, 1, 2] + r[:, 2, 1]) / sy], axis=1)
        sz = np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 0.0)) * 2
        qz = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / sz, (r[:, 0, 2] + r[:, 2, 0]) / sz,
                       (r[:, 1, 2] + r[:, 2, 1]) / sz, sz / 4], axis=1)
        q = np.choose(pivot[:, None], [qw, qx, qy, qz])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def quaternion_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``(w, x, y, z)`` (normalised first): (M, 4) -> (M, 3, 3)."""
    q = to_numpy(q).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def _lidar2global(lidar2ego: Any, ego2global: Any) -> np.ndarray:
    l2e, e2g = to_numpy(lidar2ego), to_numpy(ego2global)
    if l2e.shape != (4, 4) or e2g.shape != (4, 4):
        raise DataError(f"nuScenes boxes: lidar2ego and ego2global must be 4x4, got {l2e.shape} and {e2g.shape}")
    return e2g @ l2e


def _boxes(boxes: Any) -> np.ndarray:
    b = to_numpy(boxes)
    if b.size == 0:
        b = b.reshape(0, 9)
    if b.ndim != 2 or b.shape[1] not in (7, 9):
        raise DataError(f"nuScenes boxes: boxes must be (M, 7) or (M, 9) (x, y, z, dx, dy, dz, yaw[, vx, vy]), "
                        f"got shape {b.shape}")
    if b.shape[1] == 7:
        b = np.concatenate([b, np.zeros((len(b), 2))], axis=1)
    return b


def lidar_boxes_to_global(boxes: Any, lidar2ego: Any, ego2global: Any) -> dict[str, np.ndarray]:
    """Lidar-frame boxes (M, 7 or 9) -> global ``translation`` (M, 3), ``size`` (M, 3) w l h,
    ``rotation`` (M, 4) w x y z and ``velocity`` (M, 2) (zeros for 7-column boxes)."""
    b = _boxes(boxes)
    t = _lidar2global(lidar2ego, ego2global)
    q_rot = t[:3, :3]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    rz = np.zeros((len(b), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    vel = np.concatenate([b[:, 7:9], np.zeros((len(b), 1))], axis=1)
    return {
        "translation": b[:, :3] @ q_rot.T + t[:3, 3],
        "size": b[:, [4, 3, 5]],
        "rotation": rotmat_to_quaternion(q_rot @ rz) if len(b) else np.zeros((0, 4)),
        "velocity": (vel @ q_rot.T)[:, :2],
    }


def global_boxes_to_lidar(translation: Any, size: Any, rotation: Any, velocity: Any, lidar2ego: Any,
                          ego2global: Any) -> np.ndarray:
    """Global nuScenes boxes -> lidar-frame boxes (M, 9) ``(x, y, z, dx, dy, dz, yaw, vx, vy)``.

    ``size`` is (w, l, h); a NaN velocity stays NaN.
    """
    tr, sz = to_numpy(translation).reshape(-1, 3), to_numpy(size).reshape(-1, 3)
    rot, vel = to_numpy(rotation).reshape(-1, 4), to_numpy(velocity).reshape(-1, 2)
    t = _lidar2global(lidar2ego, ego2global)
    q_rot = t[:3, :3]
    centre = (tr - t[:3, 3]) @ q_rot  # Q^T (p - t), row-wise
    r_lidar = np.einsum("ji,njk->nik", q_rot, quaternion_to_rotmat(rot)) if len(rot) else np.zeros((0, 3, 3))
    yaw = wrap_angle(np.arctan2(r_lidar[:, 1, 0], r_lidar[:, 0, 0]))
    v_lidar = np.concatenate([vel, np.zeros((len(vel), 1))], axis=1) @ q_rot
    return np.concatenate([centre, sz[:, [1, 0, 2]], yaw[:, None], v_lidar[:, :2]], axis=1)


def default_attributes(names: Sequence[str], velocity: Any) -> list[str]:
    """mmdetection3d's attribute rule for predictions without an attribute head.

    Moving (BEV speed > 0.2 m/s): vehicles ``vehicle.moving``, bicycles and
    motorcycles ``cycle.with_rider``; standing still: pedestrians
    ``pedestrian.standing``, buses ``vehicle.stopped``; everything else
    :data:`DEFAULT_ATTRIBUTE`.
    """
    v = to_numpy(velocity).reshape(-1, 2)
    moving = np.hypot(v[:, 0], v[:, 1]) > 0.2
    out = []
    for name, mv in zip(names, moving.tolist()):
        if mv and name in _VEHICLES:
            out.append("vehicle.moving")
        elif mv and name in _CYCLES:
            out.append("cycle.with_rider")
        elif not mv and name == "pedestrian":
            out.append("pedestrian.standing")
        elif not mv and name == "bus":
            out.append("vehicle.stopped")
        else:
            out.append(DEFAULT_ATTRIBUTE.get(name, ""))
    return out


def _as_dicts(g: dict[str, np.ndarray], token: str, names: Sequence[str], attrs: Sequence[str]) -> list[dict]:
    keys = ("translation", "size", "rotation", "velocity")
    cols = {k: g[k].tolist() for k in keys}
    return [
        {"sample_token": token, **{k: cols[k][i] for k in keys}, "detection_name": names[i],
         "attribute_name": attrs[i]}
        for i in range(len(names))
    ]


def lidar_boxes_to_nusc(boxes: Any, scores: Any, labels: Any, sample_token: str, lidar2ego: Any, ego2global: Any,
                        classes: Sequence[str] = CLASSES, attributes: Sequence[str] | None = None) -> list[dict]:
    """Predicted lidar-frame boxes of one sample -> nuScenes submission box dicts (global frame).

    Args:
        boxes: (M, 9) or (M, 7) ``(x, y, z, dx, dy, dz, yaw[, vx, vy])`` (tensor or array).
        scores: (M,) detection scores.
        labels: (M,) class indices into ``classes``.
        sample_token: the sample's token (``batch['sample_token'][i]``).
        lidar2ego, ego2global: the sample's 4x4 transforms (``batch['lidar2ego'][i]``, ``batch['ego2global'][i]``).
        classes: class names of the labels (nuScenes detection names).
        attributes: (M,) attribute names; None uses :func:`default_attributes`.
    Returns:
        M dicts ``{"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
        "detection_score", "attribute_name"}``.
    """
    b = _boxes(boxes)
    sc = to_numpy(scores).reshape(-1)
    lab = to_numpy(labels, np.int64).reshape(-1)
    if not len(b) == len(sc) == len(lab):
        raise DataError(f"lidar_boxes_to_nusc: {len(b)} boxes, {len(sc)} scores and {len(lab)} labels differ")
    if len(lab) and (lab.min() < 0 or lab.max() >= len(classes)):
        raise DataError(f"lidar_boxes_to_nusc: labels must be in [0, {len(classes)}), got {lab.min()}..{lab.max()}")
    names = [classes[i] for i in lab.tolist()]
    g = lidar_boxes_to_global(b, lidar2ego, ego2global)
    attrs = list(attributes) if attributes is not None else default_attributes(names, b[:, 7:9])
    out = _as_dicts(g, sample_token, names, attrs)
    for d, s in zip(out, sc.tolist()):
        d["detection_score"] = s
    return out


def nusc_gt_boxes(boxes: Any, names: Sequence[str], attrs: Sequence[str], num_pts: Any, sample_token: str,
                  lidar2ego: Any, ego2global: Any) -> list[dict]:
    """Ground-truth lidar-frame boxes (M, 9) -> the GT box dicts of :func:`nsmae.evaluation.nuscenes.evaluate_nuscenes`.

    A NaN velocity (unknown) stays NaN; the metric then ignores its velocity error.
    """
    b = _boxes(boxes)
    g = lidar_boxes_to_global(b, lidar2ego, ego2global)
    out = _as_dicts(g, sample_token, list(names), list(attrs))
    for d, n in zip(out, to_numpy(num_pts, np.int64).reshape(-1).tolist()):
        d["num_pts"] = n
    return out
