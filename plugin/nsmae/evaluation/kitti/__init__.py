"""The KITTI object benchmark evaluation: AP_R40 for 2D boxes ('bbox'), BEV and 3D boxes.

This follows the official devkit (``evaluate_object.cpp``) as ported to Python by
second.pytorch / OpenPCDet (``kitti_object_eval_python/eval.py``) and mmdet3d
(``evaluation/functional/kitti_utils/eval.py``), rule for rule:

- Difficulties easy / moderate / hard: a ground truth (GT) box counts when its 2D box
  height is above 40 / 25 / 25 px, its ``occluded`` level at most 0 / 1 / 2 and its
  ``truncated`` fraction at most 0.15 / 0.3 / 0.5; a GT of the class that fails these
  is ignored (it neither needs a detection nor makes one a false positive), and so is a
  GT of the neighbouring class (``Van`` for ``Car``, ``Person_sitting`` for
  ``Pedestrian``). A detection whose 2D height is below the difficulty's minimum is
  ignored. ``DontCare`` regions swallow unmatched detections for the 'bbox' metric
  (intersection over the detection's area above the minimum overlap).
- A detection matches a GT when their overlap is strictly above the class's minimum
  overlap: 0.7 for Car (and Van, Truck), 0.5 for Pedestrian and Cyclist (and
  Person_sitting), the same for 'bbox', 'bev' and '3d'. Score thresholds are picked
  from the sorted scores of the true positives of a greedy highest-score matching
  (``get_thresholds``, 41 sample points); at each threshold the detections are
  re-matched, GT by GT, to the highest-overlap unassigned detection, and true
  positives, false positives and misses are counted.
- AP_R40 = 100 / 40 * sum over threshold positions 1..40 of the precision envelope
  (position 0 excluded). As in the official code, a class and difficulty without any
  counted GT gives 0, and AP_R40 reaches 100 only with at least 41 counted GT (with n
  perfect detections of n GT the score positions are ~n: 1 GT gives 0, 40 GT 97.5).

The only deliberate difference: the rotated overlaps are computed exactly in float64
(:mod:`nsmae.ops.box_iou`) instead of the devkit's float32 GPU kernel, and a threshold
where no detection is counted gets precision 0 where the devkit would produce NaN.

Boxes. KITTI labels are in the rectified camera frame (x right, y down, z forward), with
``location`` the bottom centre, ``dimensions`` (h, w, l) and ``rotation_y`` about the
camera's y axis (0: heading along +x). For 'bev' and '3d' each box is turned into the
nsmae convention ``(x, y, z, dx, dy, dz, yaw)`` in the same frame with relabelled axes
(:func:`kitti_to_nsmae_boxes`): ``X = z_cam`` (forward), ``Y = -x_cam`` (left),
``Z = -y_cam`` (up), centre lifted by h/2 to the geometric centre, ``(dx, dy, dz) = (l, w,
h)``, ``yaw = -rotation_y - pi/2``. This is a rotation of the frame, so every overlap is
the one the devkit computes in the camera's x-z plane and along its y axis. (It is not
the Velodyne frame: no calibration is applied.)

Usage::

    python -m nsmae.evaluation.kitti --gt-dir label_2 --pred-dir pred_2 [--split val.txt] [--out m.json]

writes ``{"Car": {"bbox": [easy, moderate, hard], "bev": [...], "3d": [...]}, ...}`` (AP_R40
in percent).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nsmae.errors import DataError, NsmaeError
from nsmae.evaluation.base import BaseMetric
from nsmae.fileio import atomic_write_json, atomic_write_text
from nsmae.ops.box_iou import box_iou_3d, box_overlap_bev
from nsmae.registry import METRICS
from nsmae.structures import box_corners

__all__ = [
    "DIFFICULTIES",
    "KITTI_METRICS",
    "MIN_OVERLAPS",
    "KittiMetric",
    "evaluate_kitti",
    "format_table",
    "kitti_to_nsmae_boxes",
    "lidar_boxes_to_kitti_anno",
    "lidar_to_kitti_camera_boxes",
    "main",
    "nsmae_to_kitti_boxes",
    "read_kitti_label",
    "write_kitti_label",
]

DIFFICULTIES = ("easy", "moderate", "hard")
KITTI_METRICS = ("bbox", "bev", "3d")
# Minimum overlap for a match, per class, for every metric (the devkit's "AP@0.70, 0.70, 0.70"
# for Car and "AP@0.50, 0.50, 0.50" for Pedestrian and Cyclist).
MIN_OVERLAPS = {
    "Car": 0.7,
    "Pedestrian": 0.5,
    "Cyclist": 0.5,
    "Van": 0.7,
    "Person_sitting": 0.5,
    "Truck": 0.7,
}

_MIN_HEIGHT = (40, 25, 25)  # px, per difficulty
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.3, 0.5)
_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}  # class -> neighbour, whose GT are ignored
_N_SAMPLE_PTS = 41
_NO_DETECTION = -10000000.0

_FIELDS = (
    "type",
    "truncated",
    "occluded",
    "alpha",
    "bbox_left",
    "bbox_top",
    "bbox_right",
    "bbox_bottom",
    "height",
    "width",
    "length",
    "x",
    "y",
    "z",
    "rotation_y",
    "score",
)
_ANNO_KEYS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y")
_PREDICTION_DEFAULTS = {"truncated": 0.0, "occluded": 0.0, "alpha": -10.0}


# --------------------------------------------------------------------------------------- files
def _empty_anno(with_score: bool) -> dict[str, np.ndarray]:
    anno = {
        "name": np.zeros(0, dtype=str),
        "truncated": np.zeros(0),
        "occluded": np.zeros(0, dtype=np.int64),
        "alpha": np.zeros(0),
        "bbox": np.zeros((0, 4)),
        "dimensions": np.zeros((0, 3)),
        "location": np.zeros((0, 3)),
        "rotation_y": np.zeros(0),
    }
    if with_score:
        anno["score"] = np.zeros(0)
    return anno


def read_kitti_label(path: str | os.PathLike, with_score: bool = False) -> dict[str, np.ndarray]:
    """Read a KITTI ``label_2``-style text file.

    Each line: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]``
    (15 columns for ground truth, 16 with the score for predictions); blank lines are skipped.

    Args:
        path: the ``.txt`` file.
        with_score: require the 16th column (predictions). Otherwise 15 or 16 columns are
            accepted (the same on every line) and ``score`` is returned when present.

    Returns:
        A dict of numpy arrays over the N objects: ``name`` (N,) str; ``truncated`` (N,)
        float in [0, 1]; ``occluded`` (N,) int64 (0 visible .. 3 unknown, -1 DontCare);
        ``alpha`` (N,) observation angle, rad; ``bbox`` (N, 4) ``(x1, y1, x2, y2)`` image
        box, px; ``dimensions`` (N, 3) ``(h, w, l)``, m (the file's order); ``location``
        (N, 3) bottom centre ``(x, y, z)`` in the rectified camera frame, m; ``rotation_y``
        (N,) rad about the camera y axis; ``score`` (N,) when read. Floats are float64.

    Raises:
        DataError: unreadable file, wrong column count, a non-numeric, NaN or infinite
            value, naming the file, the line number and the field.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"{path}: cannot read KITTI label file: {e.strerror or e}") from e
    rows: list[list[str]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        allowed = (16,) if with_score else (15, 16)
        if len(fields) not in allowed or (rows and len(fields) != len(rows[0])):
            want = "16 (with score)" if with_score else "15 (or 16 with a score)"
            if rows and len(fields) in allowed:
                want = f"{len(rows[0])}, like line {linenos[0]}"
            raise DataError(f"{path}:{lineno}: expected {want} columns, got {len(fields)}")
        rows.append(fields)
        linenos.append(lineno)
    if not rows:
        return _empty_anno(with_score)
    ncols = len(rows[0])
    values = np.zeros((len(rows), ncols - 1))
    for r, (fields, lineno) in enumerate(zip(rows, linenos)):
        for c in range(1, ncols):
            try:
                v = float(fields[c])
            except ValueError:
                raise DataError(
                    f"{path}:{lineno}: field '{_FIELDS[c]}' (column {c + 1}) is not a number: {fields[c]!r}"
                ) from None
            if not math.isfinite(v):
                raise DataError(f"{path}:{lineno}: field '{_FIELDS[c]}' (column {c + 1}) is {fields[c]!r}")
            if c == 2 and v != int(v):
                raise DataError(
                    f"{path}:{lineno}: field 'occluded' (column 3) must be an integer: {fields[c]!r}"
                )
            values[r, c - 1] = v
    anno = {
        "name": np.array([f[0] for f in rows]),
        "truncated": values[:, 0],
        "occluded": values[:, 1].astype(np.int64),
        "alpha": values[:, 2],
        "bbox": values[:, 3:7],
        "dimensions": values[:, 7:10],
        "location": values[:, 10:13],
        "rotation_y": values[:, 13],
    }
    if ncols == 16:
        anno["score"] = values[:, 14]
    return anno


def write_kitti_label(path: str | os.PathLike, anno: Mapping[str, Any]) -> None:
    """Write ``anno`` (the :func:`read_kitti_label` layout) as a ``label_2``-style file.

    A ``score`` entry adds the 16th column (then ``truncated``, ``occluded`` and ``alpha``
    may be left out: 0, 0, -10). The file is written atomically.
    """
    anno = _check_anno(anno, str(path), prediction="score" in anno)
    lines = []
    for i in range(len(anno["name"])):
        nums = [
            anno["truncated"][i],
            anno["occluded"][i],
            anno["alpha"][i],
            *anno["bbox"][i],
            *anno["dimensions"][i],
            *anno["location"][i],
            anno["rotation_y"][i],
        ]
        if "score" in anno:
            nums.append(anno["score"][i])
        text = " ".join([f"{nums[0]:.2f}", str(int(nums[1]))] + [f"{v:.4f}" for v in nums[2:]])
        lines.append(f"{anno['name'][i]} {text}\n")
    atomic_write_text(path, "".join(lines))


def _as_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _check_anno(anno: Any, where: str, prediction: bool) -> dict[str, np.ndarray]:
    """Validate one annotation dict and return it as float64 / str numpy arrays.

    A ``prediction`` needs ``score``; its ``truncated``, ``occluded`` and ``alpha``, which
    the evaluation never reads, default to 0, 0 and -10 (the devkit's "unknown").
    """
    if not isinstance(anno, Mapping):
        raise DataError(f"{where}: a KITTI annotation must be a dict of arrays, got {type(anno).__name__}")
    optional = _PREDICTION_DEFAULTS if prediction else {}
    keys = _ANNO_KEYS + (("score",) if prediction else ())
    missing = [k for k in keys if k not in anno and k not in optional]
    if missing:
        raise DataError(f"{where}: KITTI annotation lacks {missing}; it has {sorted(anno)}")
    out: dict[str, np.ndarray] = {
        "name": np.array([str(n) for n in _as_numpy(anno["name"]).reshape(-1)], dtype=str)
    }
    n = len(out["name"])
    shapes = {"bbox": (n, 4), "dimensions": (n, 3), "location": (n, 3)}
    for k in keys[1:] + (("score",) if "score" in anno and not prediction else ()):
        arr = _as_numpy(anno[k]).astype(np.float64) if k in anno else np.full(n, optional[k])
        want = shapes.get(k, (n,))
        if arr.size == 0 and n == 0:
            arr = arr.reshape(want)
        if arr.shape != want:
            raise DataError(f"{where}: '{k}' has shape {arr.shape}, expected {want} for {n} objects")
        if not np.isfinite(arr).all():
            raise DataError(f"{where}: '{k}' holds NaN or infinite values")
        out[k] = arr
    out["occluded"] = out["occluded"].astype(np.int64)
    return out


# --------------------------------------------------------------------------------------- boxes
def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def kitti_to_nsmae_boxes(location: np.ndarray, dimensions: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """KITTI camera-frame boxes as nsmae boxes in the same frame with relabelled axes.

    Args:
        location: (N, 3) bottom centre ``(x, y, z)``, rectified camera frame (x right,
            y down, z forward), m.
        dimensions: (N, 3) ``(h, w, l)``, m.
        rotation_y: (N,) rad about the camera y axis (0: heading along +x_cam).

    Returns:
        (N, 7) ``(X, Y, Z, dx, dy, dz, yaw)`` with ``X = z``, ``Y = -x``, ``Z = h/2 - y``
        (geometric centre), ``(dx, dy, dz) = (l, w, h)``, ``yaw = -rotation_y - pi/2``
        wrapped to [-pi, pi). A rotation of the camera frame, not the Velodyne frame.
    """
    location, dimensions = np.asarray(location, np.float64), np.asarray(dimensions, np.float64)
    ry = np.asarray(rotation_y, np.float64)
    x, y, z = location[:, 0], location[:, 1], location[:, 2]
    h, w, length = dimensions[:, 0], dimensions[:, 1], dimensions[:, 2]
    return np.stack([z, -x, h / 2 - y, length, w, h, _wrap(-ry - np.pi / 2)], axis=1)


def nsmae_to_kitti_boxes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`kitti_to_nsmae_boxes`: (N, >=7) boxes -> (location, dimensions, rotation_y).

    Returns (N, 3) bottom-centre camera ``location``, (N, 3) ``(h, w, l)`` and (N,)
    ``rotation_y`` wrapped to [-pi, pi).
    """
    boxes = np.asarray(boxes, np.float64)
    big_x, big_y, big_z, dx, dy, dz, yaw = (boxes[:, i] for i in range(7))
    location = np.stack([-big_y, dz / 2 - big_z, big_x], axis=1)
    return location, np.stack([dz, dy, dx], axis=1), _wrap(-yaw - np.pi / 2)


def lidar_to_kitti_camera_boxes(boxes: np.ndarray, rect2lidar: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lidar-frame boxes -> KITTI label fields, the inverse of the KITTI converter's boxes.

    The convention of mmdetection3d and OpenPCDet: the bottom centre is mapped through the calibration,
    the box stays upright along lidar z and ``rotation_y = -yaw - pi/2``, so a converted label comes back
    exactly.

    Args:
        boxes: (N, >=7) lidar-frame boxes ``(x, y, z, dx, dy, dz, yaw, ...)``.
        rect2lidar: (4, 4) rectified camera-0 frame -> lidar.

    Returns:
        (N, 3) bottom-centre ``location`` in the rectified camera frame, (N, 3)
        ``dimensions`` (h, w, l) and (N,) ``rotation_y`` wrapped to [-pi, pi).
    """
    boxes = np.asarray(boxes, np.float64).reshape(len(boxes), -1)
    bottom = boxes[:, :3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    lidar2rect = np.linalg.inv(np.asarray(rect2lidar, np.float64))
    location = bottom @ lidar2rect[:3, :3].T + lidar2rect[:3, 3]
    return location, boxes[:, [5, 4, 3]], _wrap(-boxes[:, 6] - np.pi / 2)


def lidar_boxes_to_kitti_anno(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    classes: Sequence[str],
    lidar2cam: np.ndarray,
    cam_intrinsic: np.ndarray,
    image_shape: Sequence[int] | None = None,
) -> dict[str, np.ndarray]:
    """Predicted lidar-frame boxes -> a KITTI prediction annotation (the :func:`read_kitti_label` layout).

    Args:
        boxes: (K, >=7) lidar-frame boxes; scores (K,); labels (K,) into ``classes`` (KITTI names).
        lidar2cam: 4x4 lidar -> rectified camera-0 frame (``R0_rect @ Tr_velo_to_cam``), the frame of
            KITTI's label ``location``.
        cam_intrinsic: 4x4 (or 3x4) projection of that frame into the image (KITTI's ``P2``, with its
            stereo-baseline column).
        image_shape: (H, W) of the image; the 2D boxes are clipped to it and boxes whose projection
            misses the image are dropped (as mmdetection3d's ``convert_valid_bboxes``). None: no clipping.
    Returns:
        ``name``, ``bbox`` (K', 4) from the projected corners (corners behind the camera ignored),
        bottom-centre ``location``, ``dimensions`` (h, w, l), ``rotation_y``, ``alpha`` =
        ``rotation_y - atan2(x, z)``, ``score``, ``truncated`` / ``occluded`` 0. Boxes whose centre is
        not in front of the camera are dropped.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, np.asarray(boxes).shape[-1] if np.asarray(boxes).size else 7)
    scores = np.asarray(scores, np.float64).reshape(-1)
    labels = np.asarray(labels, np.int64).reshape(-1)
    t = np.asarray(lidar2cam, np.float64)
    p = np.eye(4)
    k = np.asarray(cam_intrinsic, np.float64)
    p[: k.shape[0], : k.shape[1]] = k
    if len(boxes) and (labels.min() < 0 or labels.max() >= len(classes)):
        raise DataError(f"lidar_boxes_to_kitti_anno: labels {sorted(set(labels.tolist()))} out of range for "
                        f"classes {list(classes)}")
    centre = boxes[:, :3] @ t[:3, :3].T + t[:3, 3]
    location, dimensions, rotation_y = lidar_to_kitti_camera_boxes(boxes, np.linalg.inv(t))
    corners = box_corners(boxes) @ (p @ t)[:3, :3].T + (p @ t)[:3, 3]  # (K, 8, 3) homogeneous pixels
    front = corners[..., 2] > 1e-3
    u = np.where(front, corners[..., 0] / np.where(front, corners[..., 2], 1.0), np.nan)
    v = np.where(front, corners[..., 1] / np.where(front, corners[..., 2], 1.0), np.nan)
    with np.errstate(invalid="ignore"):
        bbox = np.stack([np.nanmin(u, 1), np.nanmin(v, 1), np.nanmax(u, 1), np.nanmax(v, 1)], axis=1) \
            if len(boxes) else np.zeros((0, 4))
    keep = (centre[:, 2] > 0) & front.any(axis=1)
    if image_shape is not None and len(boxes):
        h, w = float(image_shape[0]), float(image_shape[1])
        keep &= (bbox[:, 0] < w) & (bbox[:, 1] < h) & (bbox[:, 2] > 0) & (bbox[:, 3] > 0)
        bbox = np.stack([np.clip(bbox[:, 0], 0, w), np.clip(bbox[:, 1], 0, h), np.clip(bbox[:, 2], 0, w),
                         np.clip(bbox[:, 3], 0, h)], axis=1)
    alpha = _wrap(rotation_y - np.arctan2(location[:, 0], location[:, 2]))
    names = np.array([classes[i] for i in labels[keep]], dtype=str) if keep.any() else np.zeros(0, dtype=str)
    n = int(keep.sum())
    return {"name": names, "truncated": np.zeros(n), "occluded": np.zeros(n, np.int64), "alpha": alpha[keep],
            "bbox": bbox[keep].reshape(n, 4), "dimensions": dimensions[keep].reshape(n, 3),
            "location": location[keep].reshape(n, 3), "rotation_y": rotation_y[keep], "score": scores[keep]}


# ------------------------------------------------------------------------------------ overlaps
def _image_overlap(boxes: np.ndarray, query: np.ndarray, over_boxes_area: bool = False) -> np.ndarray:
    """(N, K) IoU of (N, 4) and (K, 4) ``(x1, y1, x2, y2)`` boxes, or intersection / area of ``boxes``."""
    iw = np.minimum(boxes[:, None, 2], query[None, :, 2]) - np.maximum(boxes[:, None, 0], query[None, :, 0])
    ih = np.minimum(boxes[:, None, 3], query[None, :, 3]) - np.maximum(boxes[:, None, 1], query[None, :, 1])
    hit = (iw > 0) & (ih > 0)
    inter = np.where(hit, iw * ih, 0.0)
    area_b = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    if over_boxes_area:
        denom = np.broadcast_to(area_b[:, None], inter.shape)
    else:
        area_q = (query[:, 2] - query[:, 0]) * (query[:, 3] - query[:, 1])
        denom = area_b[:, None] + area_q[None, :] - inter
    return np.where(hit, inter / np.where(hit, denom, 1.0), 0.0)


def _frame_overlaps(
    gt_annos: Sequence[dict], dt_annos: Sequence[dict], metric: str, relevant: set[str]
) -> list[np.ndarray]:
    """Per frame, the (num_dt, num_gt) overlaps for ``metric``.

    Only pairs with a GT whose (lower-case) name is in ``relevant`` are computed, the
    others (never looked at by the matching) are 0; every detection takes part, since a
    low detection of any class is an ignored detection that can absorb a GT. The rotated
    overlaps of all frames go to the box kernel at once, as aligned pairs.
    """
    n_dt = np.array([len(a["name"]) for a in dt_annos], dtype=np.int64)
    n_gt = np.array([len(a["name"]) for a in gt_annos], dtype=np.int64)
    if metric == "bbox":
        return [_image_overlap(dt["bbox"], gt["bbox"]) for dt, gt in zip(dt_annos, gt_annos)]

    def boxes(annos):
        if not annos:
            return np.zeros((0, 7))
        return kitti_to_nsmae_boxes(
            np.concatenate([a["location"] for a in annos]),
            np.concatenate([a["dimensions"] for a in annos]),
            np.concatenate([a["rotation_y"] for a in annos]),
        )

    dt_boxes, gt_boxes = boxes(dt_annos), boxes(gt_annos)
    gt_names = np.concatenate([a["name"] for a in gt_annos]).astype(str) if gt_annos else np.zeros(0, str)
    gt_rel = np.isin(np.char.lower(gt_names), sorted(relevant))
    # Every (dt, gt) pair of every frame, frame by frame, dt-major.
    pairs = n_dt * n_gt
    frame = np.repeat(np.arange(len(pairs)), pairs)
    local = np.arange(pairs.sum()) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    dt_idx = np.repeat(np.cumsum(n_dt) - n_dt, pairs) + local // np.maximum(n_gt[frame], 1)
    gt_idx = np.repeat(np.cumsum(n_gt) - n_gt, pairs) + local % np.maximum(n_gt[frame], 1)
    values = np.zeros(len(local))
    keep = np.nonzero(gt_rel[gt_idx])[0]
    if keep.size:
        a = torch.from_numpy(dt_boxes[dt_idx[keep]])
        b = torch.from_numpy(gt_boxes[gt_idx[keep]])
        if metric == "bev":
            values[keep] = box_overlap_bev(a, b, mode="iou", aligned=True).numpy()
        else:
            values[keep] = box_iou_3d(a, b, aligned=True).numpy()
    splits = np.split(values, np.cumsum(pairs)[:-1])
    return [v.reshape(d, g) for v, d, g in zip(splits, n_dt, n_gt)]


# ------------------------------------------------------------------------------------ matching
def _clean_data(gt: dict, dt: dict, cls: str, difficulty: int):
    """The devkit's ``clean_data`` for one frame.

    Returns ``ignored_gt`` (G,) int: 0 counted, 1 ignored (neighbouring class, or the class
    outside the difficulty), -1 other class; ``ignored_dt`` (D,) int: 0 counted, 1 ignored
    (2D height below the minimum, any class), -1 other class; ``dontcare`` (C, 4) boxes.
    """
    cls = cls.lower()
    gt_names = np.char.lower(gt["name"].astype(str))
    height = gt["bbox"][:, 3] - gt["bbox"][:, 1]
    same = gt_names == cls
    neighbour = (gt_names == _NEIGHBOUR[cls]) if cls in _NEIGHBOUR else np.zeros_like(same)
    outside = (
        (gt["occluded"] > _MAX_OCCLUSION[difficulty])
        | (gt["truncated"] > _MAX_TRUNCATION[difficulty])
        | (height <= _MIN_HEIGHT[difficulty])
    )
    ignored_gt = np.where(same & ~outside, 0, np.where(neighbour | (same & outside), 1, -1))
    dontcare = gt["bbox"][gt["name"] == "DontCare"]
    dt_height = np.abs(dt["bbox"][:, 3] - dt["bbox"][:, 1])
    dt_same = np.char.lower(dt["name"].astype(str)) == cls
    ignored_dt = np.where(dt_height < _MIN_HEIGHT[difficulty], 1, np.where(dt_same, 0, -1))
    return ignored_gt, ignored_dt, dontcare


def _true_positive_scores(
    overlaps: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_dt: np.ndarray,
    scores: np.ndarray,
    min_overlap: float,
) -> list[float]:
    """``compute_statistics_jit(compute_fp=False)``: scores of the true positives of the greedy matching.

    GT by GT (in order), the unassigned detection of highest score (first on ties) among
    those with overlap above ``min_overlap`` is assigned; it is a true positive when
    neither it nor the GT is ignored. Inputs hold only entries with ignored != -1.
    """
    assigned = np.zeros(len(scores), dtype=bool)
    eligible = (overlaps > min_overlap) & (scores > _NO_DETECTION)[:, None]
    out = []
    for i in range(overlaps.shape[1]):
        cand = eligible[:, i] & ~assigned
        if not cand.any():
            continue
        j = int(np.argmax(np.where(cand, scores, -np.inf)))
        assigned[j] = True
        if ignored_gt[i] == 0 and ignored_dt[j] == 0:
            out.append(float(scores[j]))
    return out


def _counts(
    overlaps: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_dt: np.ndarray,
    scores: np.ndarray,
    in_dontcare: np.ndarray,
    min_overlap: float,
    thresholds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``compute_statistics_jit(compute_fp=True)`` at every threshold at once: (T,) tp, fp, fn.

    At threshold t the detections with score >= t take part. GT by GT (in order), the
    unassigned counted detection of highest overlap (first on ties) above ``min_overlap``
    is assigned, else the first such ignored detection. A counted GT is a true positive
    when it got a counted detection, a miss when it got none. Unassigned counted
    detections are false positives unless ``in_dontcare``. Inputs hold only entries with
    ignored != -1; ``in_dontcare`` (D,) bool.
    """
    above = scores[None, :] >= thresholds[:, None]  # (T, D)
    assigned = np.zeros_like(above)
    counted, low = ignored_dt == 0, ignored_dt == 1
    tp = np.zeros(len(thresholds), dtype=np.int64)
    fn = np.zeros_like(tp)
    if len(scores) == 0:  # nothing to assign: every counted GT is missed
        return tp, tp.copy(), fn + int((ignored_gt == 0).sum())
    for i in range(overlaps.shape[1]):
        ov = overlaps[:, i]
        cand = above & ~assigned & (ov > min_overlap)[None, :]
        cand_counted = cand & counted[None, :]
        cand_low = cand & low[None, :]
        has_counted, has_low = cand_counted.any(axis=1), cand_low.any(axis=1)
        j = np.where(
            has_counted,
            np.argmax(np.where(cand_counted, ov[None, :], -np.inf), axis=1),
            np.argmax(cand_low, axis=1),
        )
        found = has_counted | has_low
        rows = np.nonzero(found)[0]
        assigned[rows, j[rows]] = True
        if ignored_gt[i] == 0:
            tp += has_counted
            fn += ~found
    fp = (above & ~assigned & (counted & ~in_dontcare)[None, :]).sum(axis=1)
    return tp, fp, fn


def _get_thresholds(scores: list[float], num_gt: int) -> np.ndarray:
    """The devkit's ``get_thresholds``: up to ~41 scores spread evenly over recall."""
    scores_desc = sorted(scores, reverse=True)
    current_recall = 0.0
    out = []
    last = len(scores_desc) - 1
    for i, score in enumerate(scores_desc):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < last else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < last:
            continue
        out.append(score)
        current_recall += 1 / (_N_SAMPLE_PTS - 1.0)
    return np.array(out, dtype=np.float64)


def _ap_r40(tp: np.ndarray, fp: np.ndarray) -> float:
    """AP_R40 in percent from the (T,) counts at the thresholds."""
    precision = np.zeros(max(_N_SAMPLE_PTS, len(tp)))
    denom = tp + fp
    precision[: len(tp)] = np.where(denom > 0, tp / np.maximum(denom, 1), 0.0)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(envelope[1:_N_SAMPLE_PTS].sum() / (_N_SAMPLE_PTS - 1) * 100)


def _class_ap(
    dt_annos: Sequence[dict],
    overlaps: list[np.ndarray],
    cleaned: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    cls: str,
    metric: str,
) -> float:
    """AP_R40 of one class, difficulty (``cleaned``: :func:`_clean_data` per frame) and metric."""
    min_overlap = MIN_OVERLAPS[cls]
    frames = []
    num_valid_gt = 0
    for dt, ov, (ignored_gt, ignored_dt, dontcare) in zip(dt_annos, overlaps, cleaned):
        g, d = ignored_gt != -1, ignored_dt != -1
        if not g.any() and not d.any():
            continue
        num_valid_gt += int((ignored_gt == 0).sum())
        in_dc = np.zeros(int(d.sum()), dtype=bool)
        if metric == "bbox" and len(dontcare):
            in_dc = (_image_overlap(dt["bbox"][d], dontcare, over_boxes_area=True) > min_overlap).any(axis=1)
        frames.append((ov[np.ix_(d, g)], ignored_gt[g], ignored_dt[d], dt["score"][d], in_dc))
    scores: list[float] = []
    for ov, ig, idt, sc, _ in frames:
        scores += _true_positive_scores(ov, ig, idt, sc, min_overlap)
    if not scores:
        return 0.0
    thresholds = _get_thresholds(scores, num_valid_gt)
    tp = np.zeros(len(thresholds), dtype=np.int64)
    fp = np.zeros_like(tp)
    for ov, ig, idt, sc, in_dc in frames:
        t, f, _ = _counts(ov, ig, idt, sc, in_dc, min_overlap, thresholds)
        tp += t
        fp += f
    return _ap_r40(tp, fp)


def evaluate_kitti(
    gt_annos: Sequence[Mapping[str, Any]],
    dt_annos: Sequence[Mapping[str, Any]],
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
) -> dict[str, dict[str, list[float]]]:
    """KITTI AP_R40 (percent) per class, metric and difficulty, as the official devkit computes it.

    Args:
        gt_annos: one dict per frame in the :func:`read_kitti_label` layout (``DontCare``
            entries included).
        dt_annos: one dict per frame, the same layout plus ``score`` (N,) (``truncated``,
            ``occluded`` and ``alpha`` are optional); a frame without detections has
            empty arrays.
        classes: any of ``MIN_OVERLAPS`` (Car, Pedestrian, Cyclist, Van, Person_sitting,
            Truck).

    Returns:
        ``{class: {"bbox": [easy, moderate, hard], "bev": [...], "3d": [...]}}``.
    """
    if len(gt_annos) != len(dt_annos):
        raise DataError(
            f"evaluate_kitti: {len(gt_annos)} ground-truth frames but {len(dt_annos)} prediction frames"
        )
    unknown = [c for c in classes if c not in MIN_OVERLAPS]
    if unknown:
        raise DataError(f"evaluate_kitti: unknown classes {unknown}; supported: {sorted(MIN_OVERLAPS)}")
    gts = [_check_anno(a, f"gt_annos[{i}]", prediction=False) for i, a in enumerate(gt_annos)]
    dts = [_check_anno(a, f"dt_annos[{i}]", prediction=True) for i, a in enumerate(dt_annos)]
    relevant = {c.lower() for c in classes} | {
        _NEIGHBOUR[c.lower()] for c in classes if c.lower() in _NEIGHBOUR
    }
    overlaps = {metric: _frame_overlaps(gts, dts, metric, relevant) for metric in KITTI_METRICS}
    result = {c: {metric: [0.0] * len(DIFFICULTIES) for metric in KITTI_METRICS} for c in classes}
    for c in classes:
        for d in range(len(DIFFICULTIES)):
            cleaned = [_clean_data(gt, dt, c, d) for gt, dt in zip(gts, dts)]
            for metric in KITTI_METRICS:
                result[c][metric][d] = _class_ap(dts, overlaps[metric], cleaned, c, metric)
    return result


def format_table(result: Mapping[str, Mapping[str, Sequence[float]]]) -> str:
    """A plain-text table of :func:`evaluate_kitti`'s result."""
    lines = [f"{'class':<15}{'IoU':>5}  {'metric':<6}{'easy':>9}{'moderate':>10}{'hard':>9}"]
    for cls, per_metric in result.items():
        for k, (metric, aps) in enumerate(per_metric.items()):
            head = f"{cls:<15}{MIN_OVERLAPS[cls]:>5.2f}" if k == 0 else " " * 20
            lines.append(f"{head}  {metric:<6}" + "".join(f"{v:>{w}.2f}" for v, w in zip(aps, (9, 10, 9))))
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- metric
@METRICS.register_module()
class KittiMetric(BaseMetric):
    """KITTI AP_R40 (percent) of predicted against ground-truth KITTI annotations.

    ``process(batch, predictions)`` reads, per sample i, the ground truth
    ``batch[gt_key][i]`` and the prediction ``predictions[i][pred_key]``: dicts in the
    :func:`read_kitti_label` layout: numpy arrays, lists or tensors of ``name``,
    ``bbox`` (N, 4) image boxes in px, camera-frame bottom-centre ``location`` (N, 3),
    ``dimensions`` (N, 3) (h, w, l), ``rotation_y`` (N,); the ground truth also with
    ``truncated``, ``occluded``, ``alpha`` (and its ``DontCare`` entries), the
    prediction with ``score`` (N,). ``compute_metrics`` returns flat keys
    ``{class}_{metric}_{difficulty}`` (AP_R40 in percent), e.g. ``Car_3d_moderate``.

    Args:
        classes: the classes to score (see ``MIN_OVERLAPS``).
        gt_key: the batch key of the list of per-sample ground-truth annotations.
        pred_key: the per-sample prediction key of the predicted annotation.
        prefix: optional prefix of every metric name.
    """

    def __init__(
        self,
        classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
        gt_key: str = "gt_kitti_anno",
        pred_key: str = "kitti_anno",
        prefix: str | None = None,
    ):
        super().__init__(prefix=prefix)
        unknown = [c for c in classes if c not in MIN_OVERLAPS]
        if unknown:
            raise DataError(f"KittiMetric: unknown classes {unknown}; supported: {sorted(MIN_OVERLAPS)}")
        self.classes = tuple(classes)
        self.gt_key = gt_key
        self.pred_key = pred_key

    def process(self, batch: dict, predictions: list) -> None:
        if self.gt_key not in batch:
            raise DataError(f"KittiMetric: the batch has no {self.gt_key!r}; it has {sorted(batch)}")
        gts = batch[self.gt_key]
        if len(gts) != len(predictions):
            raise DataError(
                f"KittiMetric: batch[{self.gt_key!r}] has {len(gts)} samples but there are "
                f"{len(predictions)} predictions"
            )
        for i, (gt, pred) in enumerate(zip(gts, predictions)):
            if not isinstance(pred, Mapping) or self.pred_key not in pred:
                have = sorted(pred) if isinstance(pred, Mapping) else type(pred).__name__
                raise DataError(f"KittiMetric: predictions[{i}] has no {self.pred_key!r}; it has {have}")
            self.results.append(
                {
                    "gt": _check_anno(gt, f"batch[{self.gt_key!r}][{i}]", prediction=False),
                    "dt": _check_anno(
                        pred[self.pred_key], f"predictions[{i}][{self.pred_key!r}]", prediction=True
                    ),
                }
            )

    def compute_metrics(self, results: list) -> dict[str, float]:
        ap = evaluate_kitti([r["gt"] for r in results], [r["dt"] for r in results], self.classes)
        return {
            f"{cls}_{metric}_{diff}": value
            for cls, per_metric in ap.items()
            for metric, values in per_metric.items()
            for diff, value in zip(DIFFICULTIES, values)
        }


# ------------------------------------------------------------------------------------------ CLI
def _frame_ids(gt_dir: Path, split: Path | None) -> list[str]:
    if split is None:
        ids = sorted(p.stem for p in gt_dir.glob("*.txt"))
        if not ids:
            raise DataError(f"{gt_dir}: no .txt label files")
        return ids
    try:
        lines = split.read_text().splitlines()
    except OSError as e:
        raise DataError(f"{split}: cannot read split file: {e.strerror or e}") from e
    ids = []
    for lineno, line in enumerate(lines, start=1):
        frame = line.strip()
        if not frame:
            continue
        if not (gt_dir / f"{frame}.txt").is_file():
            raise DataError(
                f"{split}:{lineno}: frame {frame!r} has no label file {gt_dir / (frame + '.txt')}"
            )
        ids.append(frame)
    if not ids:
        raise DataError(f"{split}: no frame ids")
    return ids


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nsmae.evaluation.kitti``: score a prediction folder against a label folder."""
    parser = argparse.ArgumentParser(
        prog="python -m nsmae.evaluation.kitti",
        description="KITTI object benchmark AP_R40 (percent) for bbox, bev and 3d, as the official devkit.",
    )
    parser.add_argument(
        "--gt-dir", required=True, type=Path, help="folder of label_2 .txt files (15 columns)"
    )
    parser.add_argument(
        "--pred-dir", required=True, type=Path, help="folder of prediction .txt files (16 columns)"
    )
    parser.add_argument("--split", type=Path, help="file of frame ids, one a line (default: every gt file)")
    parser.add_argument("--out", type=Path, help="write the metrics JSON here (atomically)")
    args = parser.parse_args(argv)
    try:
        for label, d in (("--gt-dir", args.gt_dir), ("--pred-dir", args.pred_dir)):
            if not d.is_dir():
                raise DataError(f"{label} {d} is not a folder")
        ids = _frame_ids(args.gt_dir, args.split)
        gt_annos = [read_kitti_label(args.gt_dir / f"{i}.txt") for i in ids]
        dt_annos = []
        missing = 0
        for i in ids:
            pred = args.pred_dir / f"{i}.txt"
            if pred.is_file():
                dt_annos.append(read_kitti_label(pred, with_score=True))
            else:  # no prediction file: no detections in this frame
                dt_annos.append(_empty_anno(with_score=True))
                missing += 1
        result = evaluate_kitti(gt_annos, dt_annos)
        print(f"KITTI AP_R40 (%) on {len(ids)} frames ({missing} without a prediction file)")
        print(format_table(result))
        if args.out is not None:
            atomic_write_json(args.out, result, indent=2)
            print(f"wrote {args.out}")
    except NsmaeError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0
