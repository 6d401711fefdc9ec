"""The KITTI object label format and its boxes (docs/conventions.md, "Boxes"; docs/dataset_format.md, "KITTI").

A KITTI label file (``label_2/<id>.txt``) has one object a line: ``type truncated occluded alpha x1 y1 x2 y2
h w l x y z rotation_y [score]``, with ``location (x, y, z)`` the BOTTOM centre in the rectified camera-0 frame
(x right, y down, z forward), ``dimensions (h, w, l)`` and ``rotation_y`` about the camera's y axis (0: heading
along +x_cam). In memory a label is a dict of arrays over its N objects (the :func:`read_kitti_label` layout);
the converter, the dataset, the metric and the test-time writer all use that one layout.

Boxes, three ways:

- lidar frame <-> label fields (:func:`kitti_camera_to_lidar_boxes`, :func:`lidar_to_kitti_camera_boxes`), as
  mmdetection3d (``Box3DMode.convert`` CAM -> LIDAR) and OpenPCDet (``boxes3d_kitti_camera_to_lidar``) do: the
  bottom centre is mapped through the calibration and lifted by h/2 along lidar +z, ``(dx, dy, dz) = (l, w,
  h)``, ``yaw = -rotation_y - pi/2``; the box stays upright in the lidar frame;
- label fields <-> nsmae boxes in the camera frame with relabelled axes (:func:`kitti_to_nsmae_boxes`), which
  the metric's overlaps use (a rotation of the frame, no calibration);
- predicted lidar-frame boxes -> a KITTI prediction (:func:`lidar_boxes_to_kitti_anno`: the label fields plus
  the 2D box of the projected corners).

:func:`kitti_camera_geometry` gives the image_2 camera of a calibration in nsmae terms, and
:func:`kitti_anno_from_info` a sample's stored label (``annos.kitti`` of the infos) in the in-memory layout.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.fileio import atomic_write_text
from nsmae.structures.arrays import to_numpy
from nsmae.structures.boxes import box_corners, wrap_angle

__all__ = [
    "check_kitti_anno",
    "empty_kitti_anno",
    "kitti_anno_from_info",
    "kitti_camera_geometry",
    "kitti_camera_to_lidar_boxes",
    "kitti_to_nsmae_boxes",
    "lidar_boxes_to_kitti_anno",
    "lidar_to_kitti_camera_boxes",
    "nsmae_to_kitti_boxes",
    "read_kitti_label",
    "write_kitti_label",
]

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
def empty_kitti_anno(with_score: bool) -> dict[str, np.ndarray]:
    """A label without objects (the :func:`read_kitti_label` layout, ``score`` too when ``with_score``)."""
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
        return empty_kitti_anno(with_score)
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
    anno = check_kitti_anno(anno, str(path), prediction="score" in anno)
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


def check_kitti_anno(anno: Any, where: str, prediction: bool) -> dict[str, np.ndarray]:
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
        "name": np.array([str(n) for n in to_numpy(anno["name"], None).reshape(-1)], dtype=str)
    }
    n = len(out["name"])
    shapes = {"bbox": (n, 4), "dimensions": (n, 3), "location": (n, 3)}
    for k in keys[1:] + (("score",) if "score" in anno and not prediction else ()):
        arr = to_numpy(anno[k], None).astype(np.float64) if k in anno else np.full(n, optional[k])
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
    return np.stack([z, -x, h / 2 - y, length, w, h, wrap_angle(-ry - np.pi / 2)], axis=1)


def nsmae_to_kitti_boxes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`kitti_to_nsmae_boxes`: (N, >=7) boxes -> (location, dimensions, rotation_y).

    Returns (N, 3) bottom-centre camera ``location``, (N, 3) ``(h, w, l)`` and (N,)
    ``rotation_y`` wrapped to [-pi, pi).
    """
    boxes = np.asarray(boxes, np.float64)
    big_x, big_y, big_z, dx, dy, dz, yaw = (boxes[:, i] for i in range(7))
    location = np.stack([-big_y, dz / 2 - big_z, big_x], axis=1)
    return location, np.stack([dz, dy, dx], axis=1), wrap_angle(-yaw - np.pi / 2)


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
    return location, boxes[:, [5, 4, 3]], wrap_angle(-boxes[:, 6] - np.pi / 2)


def kitti_camera_to_lidar_boxes(location: np.ndarray, dimensions: np.ndarray, rotation_y: np.ndarray,
                                rect2lidar: np.ndarray) -> np.ndarray:
    """KITTI label boxes (rectified camera frame) as nsmae boxes in the lidar frame.

    Args:
        location: (N, 3) bottom centre, rectified camera-0 frame, m.
        dimensions: (N, 3) ``(h, w, l)``, m.
        rotation_y: (N,) rad about the camera y axis.
        rect2lidar: (4, 4) ``inv(R0_rect @ Tr_velo_to_cam)``.

    Returns:
        (N, 7) float64 ``(x, y, z, dx, dy, dz, yaw)``: the bottom centre mapped by
        ``rect2lidar`` and lifted by h/2 along +z (geometric centre), ``(l, w, h)``,
        ``yaw = -rotation_y - pi/2`` wrapped to [-pi, pi) (mmdetection3d's conversion).
    """
    location = np.asarray(location, np.float64).reshape(-1, 3)
    dimensions = np.asarray(dimensions, np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, np.float64).reshape(-1)
    t = np.asarray(rect2lidar, np.float64)
    boxes = kitti_to_nsmae_boxes(location, dimensions, ry)  # sizes and yaw; its centre is in the camera frame
    boxes[:, :3] = location @ t[:3, :3].T + t[:3, 3]
    boxes[:, 2] += dimensions[:, 0] / 2
    return boxes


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
    alpha = wrap_angle(rotation_y - np.arctan2(location[:, 0], location[:, 2]))
    names = np.array([classes[i] for i in labels[keep]], dtype=str) if keep.any() else np.zeros(0, dtype=str)
    n = int(keep.sum())
    return {"name": names, "truncated": np.zeros(n), "occluded": np.zeros(n, np.int64), "alpha": alpha[keep],
            "bbox": bbox[keep].reshape(n, 4), "dimensions": dimensions[keep].reshape(n, 3),
            "location": location[keep].reshape(n, 3), "rotation_y": rotation_y[keep], "score": scores[keep]}


# ------------------------------------------------------------------------------------- calibration
def _homogeneous(m: np.ndarray) -> np.ndarray:
    """A (3, 3) or (3, 4) matrix padded to 4x4 with the identity."""
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def kitti_camera_geometry(calib: dict[str, np.ndarray], where: str = "<calib>") -> dict[str, np.ndarray]:
    """The image_2 camera in nsmae terms, and the rectified-frame transform of the labels.

    Args:
        calib: :func:`~nsmae.datasets.converters.kitti.read_kitti_calib` output, or a sample's
            ``kitti_calib`` (nested lists).
        where: the file, for error messages.

    Returns:
        float64 matrices: ``cam_intrinsic`` (3, 3) ``K = P2[:, :3]``; ``lidar2cam`` (4, 4)
        ``T(K^-1 P2[:, 3]) @ R0_rect @ Tr_velo_to_cam`` (lidar -> camera 2, OpenCV axes) and
        ``cam2lidar`` its inverse; ``lidar2img`` (4, 4) ``K4 @ lidar2cam`` (equal to
        ``P2 @ R0_rect @ Tr_velo_to_cam`` padded to 4x4); ``rect2lidar`` (4, 4)
        ``inv(R0_rect @ Tr_velo_to_cam)``: rectified camera-0 frame (label boxes) -> lidar, and
        ``lidar2rect`` its inverse; ``P2`` (4, 4) the padded projection of that frame.

    Raises:
        DataError when ``P2`` is not of the form ``K [I | t]`` with ``K[2] = [0, 0, 1]``,
        ``K[1, 0] = 0`` and positive focal lengths.
    """
    p2 = np.asarray(calib["P2"], np.float64).reshape(3, 4)
    k = p2[:, :3]
    if not (np.array_equal(k[2], [0.0, 0.0, 1.0]) and k[1, 0] == 0 and k[0, 0] > 0 and k[1, 1] > 0):
        raise DataError(f"{where}: P2 must be K [I | t] with K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] and "
                        f"fx, fy > 0 (a rectified KITTI camera), got P2[:, :3] = {k.tolist()}")
    rect2cam = np.eye(4)
    rect2cam[:3, 3] = np.linalg.solve(k, p2[:, 3])  # camera 2's offset from the rectified camera 0
    velo2rect = (_homogeneous(np.asarray(calib["R0_rect"], np.float64).reshape(3, 3))
                 @ _homogeneous(np.asarray(calib["Tr_velo_to_cam"], np.float64).reshape(3, 4)))
    lidar2cam = rect2cam @ velo2rect
    return {
        "cam_intrinsic": k.copy(),
        "lidar2cam": lidar2cam,
        "cam2lidar": np.linalg.inv(lidar2cam),
        "lidar2img": _homogeneous(k) @ lidar2cam,
        "rect2lidar": np.linalg.inv(velo2rect),
        "lidar2rect": velo2rect,  # the frame of the label locations
        "P2": _homogeneous(p2),  # 4x4: rectified camera 0 -> image_2 pixels
    }


# ---------------------------------------------------------------------------------------- infos
def kitti_anno_from_info(sample: dict) -> dict[str, np.ndarray]:
    """The sample's full KITTI label (``annos.kitti``) as the dict
    :class:`~nsmae.evaluation.kitti.KittiMetric` reads as ground truth.

    Args:
        sample: one entry of an info file's ``data_list`` written by
            :func:`~nsmae.datasets.converters.kitti.convert_kitti`.

    Returns:
        The :func:`read_kitti_label` layout (``name``, ``truncated``,
        ``occluded``, ``alpha``, ``bbox``, ``dimensions`` (h, w, l), ``location``,
        ``rotation_y``) as float64 / int64 / str arrays, ``DontCare`` rows included.

    Raises:
        DataError when the sample has no ``annos.kitti``.
    """
    kitti = sample.get("annos", {}).get("kitti")
    if not isinstance(kitti, dict):
        raise DataError(f"sample {sample.get('token', '?')!r} has no annos.kitti (not written by the KITTI "
                        f"converter, or unlabelled)")
    n = len(kitti["name"])
    return {
        "name": np.array([str(v) for v in kitti["name"]], dtype=str).reshape(n),
        "truncated": np.asarray(kitti["truncated"], np.float64).reshape(n),
        "occluded": np.asarray(kitti["occluded"], np.int64).reshape(n),
        "alpha": np.asarray(kitti["alpha"], np.float64).reshape(n),
        "bbox": np.asarray(kitti["bbox"], np.float64).reshape(n, 4),
        "dimensions": np.asarray(kitti["dimensions"], np.float64).reshape(n, 3),
        "location": np.asarray(kitti["location"], np.float64).reshape(n, 3),
        "rotation_y": np.asarray(kitti["rotation_y"], np.float64).reshape(n),
    }
