"""KITTI object benchmark -> nsmae info files (docs/dataset_format.md, section "KITTI").

The KITTI object layout (as mmdetection3d and OpenPCDet expect it)::

    ROOT/training/{image_2,velodyne,calib,label_2}/<id>.{png,bin,txt,txt}
    ROOT/testing/{image_2,velodyne,calib}/...           (optional, unlabelled)
    ROOT/ImageSets/{train,val,test}.txt                  (optional official split files)

is converted into one info file per split. Frames and boxes, translated at the door:

- Lidar: the Velodyne frame IS the nsmae lidar frame (x forward, y left, z up), so the
  point files are used as they are (``x, y, z, reflectance`` float32; intensity in [0, 1])
  and ``lidar.sensor2lidar`` is the identity. KITTI has no ego frame or poses:
  ``lidar2ego`` and ``ego2global`` are identities, ``cam2ego = cam2lidar``, timestamps 0.
- Camera ``CAM2`` (image_2). KITTI's ``P2 = K [I | t]`` projects points of the rectified
  camera-0 frame; its 4th column is the stereo baseline of camera 2 (``t = K^-1 P2[:, 3]``).
  The nsmae camera frame is the rectified frame shifted by ``t``, so with the 3x3
  ``cam_intrinsic = K = P2[:, :3]`` and ``lidar2cam = T(t) @ R0_rect @ Tr_velo_to_cam``,
  ``K4 @ lidar2cam`` equals ``P2 @ R0_rect @ Tr_velo_to_cam`` (4x4) exactly.
- Boxes: a label's ``location`` is the BOTTOM centre in the rectified camera-0 frame,
  ``dimensions`` (h, w, l), ``rotation_y`` about the camera y axis. As in mmdetection3d
  (``Box3DMode.convert`` CAM -> LIDAR) and OpenPCDet (``boxes3d_kitti_camera_to_lidar``),
  the bottom centre is mapped into the lidar frame with ``rect2lidar = inv(R0_rect @
  Tr_velo_to_cam)`` and lifted by h/2 along lidar +z to the geometric centre;
  ``(dx, dy, dz) = (l, w, h)`` and ``yaw = -rotation_y - pi/2`` (as
  :func:`nsmae.structures.kitti.kitti_camera_to_lidar_boxes`). The boxes are upright in the lidar
  frame; the calibration's residual tilt (< 1 degree) is dropped, as both toolkits do.
- Labels: ``annos.gt_*`` hold the objects whose KITTI name (kept as it is: ``Car``,
  ``Pedestrian``, ``Cyclist``, ...) is one of the converter's ``classes`` (default
  :data:`nsmae.structures.KITTI_CLASSES`), velocities unknown (NaN, written as null),
  ``num_lidar_pts`` counted in the point file the info points to. ``annos.kitti`` keeps
  every line of the label file (``DontCare``, ``Van`` ... included) in the
  :func:`~nsmae.structures.kitti.read_kitti_label` layout plus the KITTI ``difficulty``
  and ``box_index`` (its row in ``gt_boxes``, -1 if none);
  :func:`~nsmae.structures.kitti.kitti_anno_from_info` turns it back into the dict
  :class:`~nsmae.evaluation.kitti.KittiMetric` reads.
  ``kitti_calib`` keeps the calibration matrices of the frame.

``reduced=True`` also writes ``velodyne_reduced/<id>.bin``: the points that project inside
image_2 with positive depth (mmdetection3d's ``_create_reduced_point_cloud``), and the
infos point to those files.
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from nsmae.datasets.infos import write_infos
from nsmae.errors import DataError
from nsmae.fileio import atomic_open
from nsmae.structures import (
    KITTI_CLASSES,
    kitti_camera_geometry,
    kitti_camera_to_lidar_boxes,
    points_in_boxes,
    read_kitti_label,
)

__all__ = [
    "CALIB_KEYS",
    "CAMERA",
    "POINT_FEATURES",
    "convert_kitti",
    "crop_to_image",
    "kitti_difficulty",
    "read_kitti_calib",
]

#: The one camera of the infos (KITTI's left colour camera, image_2).
CAMERA = "CAM2"
#: Columns of the Velodyne ``.bin`` files.
POINT_FEATURES = ("x", "y", "z", "intensity")
#: Calibration keys and their matrix shapes (``Tr_imu_to_velo`` is optional).
CALIB_KEYS = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
              "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}
_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_REQUIRED_CALIB = ("P2", "R0_rect", "Tr_velo_to_cam")
_CONVENTIONS = ("lidar frame x forward, y left, z up; boxes (x, y, z, dx, dy, dz, yaw) geometric centre, "
                "yaw ccw about +z from +x; a2b maps frame a into frame b")
_FRAME_ID = re.compile(r"^[A-Za-z0-9_.-]+$")
# KITTI difficulty rules (devkit): min 2D box height (px), max occlusion level, max truncation.
_MIN_HEIGHT = (40.0, 25.0, 25.0)
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.3, 0.5)
_SPLIT_FOLDER = {"train": "training", "val": "training", "test": "testing"}


# ---------------------------------------------------------------------------------- calibration
def read_kitti_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a KITTI object ``calib/<id>.txt`` file.

    Args:
        path: the file; lines ``KEY: v1 v2 ...`` (``P0``..``P3`` 3x4 row-major,
            ``R0_rect`` 3x3, ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` 3x4; the tracking
            benchmark's ``R_rect`` / ``Tr_velo_cam`` / ``Tr_imu_velo`` are read as those).

    Returns:
        float64 matrices by key (shapes in :data:`CALIB_KEYS`); at least ``P2``,
        ``R0_rect`` and ``Tr_velo_to_cam``. Unknown keys are ignored.

    Raises:
        DataError naming the file (and line) for an unreadable file, a non-numeric value,
        a wrong number of values or a missing required key.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"{path}: cannot read KITTI calibration file: {e.strerror or e}") from e
    calib: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        if not sep or key not in CALIB_KEYS:
            continue
        shape = CALIB_KEYS[key]
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataError(f"{path}:{lineno}: {key} holds a value that is not a number: {rest.strip()!r}") from None
        if values.size != shape[0] * shape[1] or not np.isfinite(values).all():
            raise DataError(f"{path}:{lineno}: {key} must hold {shape[0] * shape[1]} finite numbers "
                            f"({shape[0]}x{shape[1]} row-major), got {values.size}: {rest.strip()[:80]!r}")
        calib[key] = values.reshape(shape)
    missing = [k for k in _REQUIRED_CALIB if k not in calib]
    if missing:
        raise DataError(f"{path}: KITTI calibration lacks {missing} (it has {sorted(calib)})")
    return calib


# ----------------------------------------------------------------------------------- difficulty
def kitti_difficulty(bbox: np.ndarray, occluded: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """KITTI difficulty per object: 0 easy, 1 moderate, 2 hard, -1 none (mmdetection3d's coding).

    A level is met when the 2D box height exceeds 40 / 25 / 25 px, ``occluded`` is at most
    0 / 1 / 2 and ``truncated`` at most 0.15 / 0.3 / 0.5 (the official devkit's rules); the
    object gets the easiest level it meets.

    Args:
        bbox: (N, 4) ``(x1, y1, x2, y2)`` image boxes, px.
        occluded: (N,) int occlusion level (0 visible .. 3 unknown).
        truncated: (N,) truncated fraction in [0, 1].

    Returns:
        (N,) int64 difficulty.
    """
    bbox = np.asarray(bbox, np.float64).reshape(-1, 4)
    height = bbox[:, 3] - bbox[:, 1]
    occ, trunc = np.asarray(occluded).reshape(-1), np.asarray(truncated, np.float64).reshape(-1)
    diff = np.full(len(bbox), -1, dtype=np.int64)
    for level in (2, 1, 0):  # hardest first, so the easiest level met wins
        ok = (height > _MIN_HEIGHT[level]) & (occ <= _MAX_OCCLUSION[level]) & (trunc <= _MAX_TRUNCATION[level])
        diff[ok] = level
    return diff


# --------------------------------------------------------------------------------------- points
def crop_to_image(points: np.ndarray, lidar2img: np.ndarray, width: int, height: int,
                  min_depth: float = 0.0) -> np.ndarray:
    """(N,) bool: the points that project inside the image with depth above ``min_depth``.

    Args:
        points: (N, >=3) lidar-frame points.
        lidar2img: (3, 4) or (4, 4) projection ``P2 @ R0_rect @ Tr_velo_to_cam``.
        width, height: image size, px; a pixel centre has integer coordinates, the image
            covers ``0 <= u < width``, ``0 <= v < height``.
        min_depth: camera-z depth threshold, m (strictly greater).

    Returns:
        (N,) bool mask.
    """
    p = np.asarray(lidar2img, np.float64)[:3]
    xyz = np.asarray(points)[:, :3].astype(np.float64)
    uvw = xyz @ p[:, :3].T + p[:, 3]  # (N, 3)
    depth = uvw[:, 2]
    front = depth > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / depth, uvw[:, 1] / depth
    return front & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def _read_velodyne(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"KITTI point file {path} does not exist")
    size = path.stat().st_size
    if size % 16:
        raise DataError(f"KITTI point file {path} has {size} bytes, not a multiple of 16 (float32 x, y, z, "
                        f"reflectance rows)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image: from the PNG header, else by decoding it."""
    if not path.is_file():
        raise DataError(f"KITTI image {path} does not exist")
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"KITTI image {path} cannot be decoded")
    return int(img.shape[1]), int(img.shape[0])


# ---------------------------------------------------------------------------------------- frames
def _read_split_file(path: Path) -> list[str]:
    ids = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        frame = line.strip()
        if not frame:
            continue
        if not _FRAME_ID.match(frame):
            raise DataError(f"{path}:{lineno}: {frame!r} is not a KITTI frame id (letters, digits, '_', '.', '-')")
        ids.append(frame)
    if len(set(ids)) != len(ids):
        dup = next(f for i, f in enumerate(ids) if f in ids[:i])
        raise DataError(f"{path}: frame {dup!r} is listed twice")
    return ids


def _frame_folder(root: Path, split_folder: str) -> Path:
    """``root/training`` (or ``testing``); a root that is itself a frame folder (has velodyne/) is used as is."""
    sub = root / split_folder
    if sub.is_dir():
        return sub
    if split_folder == "training" and (root / "velodyne").is_dir():
        return root
    raise DataError(f"KITTI root {root} has no {split_folder}/ folder (expected {split_folder}/velodyne, "
                    f"image_2, calib[, label_2])")


def _plan_splits(root: Path, split: str) -> tuple[dict[str, tuple[Path, list[str]]], list[str]]:
    """{split: (frame folder, frame ids)} and notes for the user."""
    notes: list[str] = []
    sets = root / "ImageSets"
    files = {s: sets / f"{s}.txt" for s in ("train", "val", "test") if (sets / f"{s}.txt").is_file()}
    plan: dict[str, tuple[Path, list[str]]] = {}
    if "train" in files or "val" in files:
        for name, path in files.items():
            if name == "test" and not (root / "testing").is_dir():
                notes.append(f"{path} lists the test split but {root / 'testing'} does not exist: skipped")
                continue
            plan[name] = (_frame_folder(root, _SPLIT_FOLDER[name]), _read_split_file(path))
        notes.append(f"splits from {sets}: " + ", ".join(f"{k} ({len(v[1])} frames)" for k, v in plan.items()))
        return plan, notes
    folder = _frame_folder(root, "training")
    velo = folder / "velodyne"
    if not velo.is_dir():
        raise DataError(f"KITTI frame folder {folder} has no velodyne/ folder")
    ids = sorted(p.stem for p in velo.glob("*.bin"))
    if not ids:
        raise DataError(f"{velo} holds no .bin point files")
    notes.append(f"no ImageSets/train.txt or val.txt under {root}: all {len(ids)} frames of {folder} go to the "
                 f"{split!r} split")
    plan[split] = (folder, ids)
    return plan, notes


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def _convert_frame(root: Path, folder: Path, frame: str, sample_idx: int, classes: Sequence[str],
                   reduced: bool) -> tuple[dict, int]:
    """One info sample, and the number of points in the point file it refers to."""
    calib_path = folder / "calib" / f"{frame}.txt"
    calib = read_kitti_calib(calib_path)
    geo = kitti_camera_geometry(calib, str(calib_path))
    img_path = folder / "image_2" / f"{frame}.png"
    width, height = _image_size(img_path)
    velo_path = folder / "velodyne" / f"{frame}.bin"
    points = _read_velodyne(velo_path)
    lidar_path = velo_path
    if reduced:
        points = points[crop_to_image(points, geo["lidar2img"], width, height)]
        lidar_path = folder / "velodyne_reduced" / f"{frame}.bin"
        lidar_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(lidar_path, "wb", encoding=None) as f:
            f.write(np.ascontiguousarray(points, dtype="<f4").tobytes())
    eye = np.eye(4)
    sample: dict[str, Any] = {
        "sample_idx": sample_idx,
        "token": frame,
        "scene_token": frame,
        "frame_idx": 0,
        "timestamp": 0.0,
        "ego2global": eye,
        "lidar": {"path": _rel(lidar_path, root), "num_features": len(POINT_FEATURES), "num_points": int(len(points)),
                  "lidar2ego": eye,
                  "sensor2lidar": eye},
        "sweeps": [],
        "cameras": {CAMERA: {
            "path": _rel(img_path, root), "width": int(width), "height": int(height),
            "cam_intrinsic": geo["cam_intrinsic"], "cam2lidar": geo["cam2lidar"], "cam2ego": geo["cam2lidar"],
            "timestamp": 0.0,
        }},
        "kitti_calib": {k: v for k, v in calib.items()},
    }
    label_path = folder / "label_2" / f"{frame}.txt"
    if label_path.parent.is_dir():  # a labelled folder (training/): every frame needs its label file
        if not label_path.is_file():
            raise DataError(f"KITTI label file {label_path} does not exist (frame {frame!r} of {folder})")
        sample["annos"] = _annos(read_kitti_label(label_path), label_path, frame, classes, geo, points)
    return sample, len(points)


def _annos(label: dict, label_path: Path, frame: str, classes: Sequence[str], geo: dict,
           points: np.ndarray) -> dict:
    names = label["name"].astype(str)
    rows = np.flatnonzero(np.isin(names, list(classes))) if len(names) else np.zeros(0, np.int64)
    bad = rows[(label["dimensions"][rows] <= 0).any(axis=1)]
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{label_path}: object {i} ({names[i]}) has dimensions (h, w, l) = "
                        f"{label['dimensions'][i].tolist()}; expected sizes > 0")
    boxes = kitti_camera_to_lidar_boxes(label["location"][rows], label["dimensions"][rows],
                                        label["rotation_y"][rows], geo["rect2lidar"])
    m = len(rows)
    box_index = np.full(len(names), -1, dtype=np.int64)
    box_index[rows] = np.arange(m)
    return {
        "gt_boxes": boxes,
        "gt_velocity": np.full((m, 2), np.nan),  # KITTI has no velocities: unknown
        "gt_names": names[rows].tolist(),
        "gt_attrs": [""] * m,
        "num_lidar_pts": points_in_boxes(points, boxes).tolist(),
        "instance_ids": [f"{frame}_{int(r)}" for r in rows],  # frame and label line: KITTI object frames are single
        "kitti": {
            "name": names.tolist(),
            "truncated": label["truncated"],
            "occluded": label["occluded"],
            "alpha": label["alpha"],
            "bbox": label["bbox"],
            "dimensions": label["dimensions"],
            "location": label["location"],
            "rotation_y": label["rotation_y"],
            "difficulty": kitti_difficulty(label["bbox"], label["occluded"], label["truncated"]),
            "box_index": box_index,
        },
    }


def _sample_indices(ids: list[str]) -> list[int]:
    """The integer frame ids when every id is one and they are unique, else 0..n-1."""
    if all(i.isdigit() for i in ids):
        nums = [int(i) for i in ids]
        if len(set(nums)) == len(nums):
            return nums
    return list(range(len(ids)))


def convert_kitti(root: str | os.PathLike, out_dir: str | os.PathLike, split: str = "train", reduced: bool = False,
                  classes: Sequence[str] = KITTI_CLASSES, progress: bool = True) -> dict:
    """Convert a KITTI object dataset into ``out_dir/infos_<split>.json`` files.

    Args:
        root: the KITTI root (``training/``, optional ``testing/`` and ``ImageSets/``), or a
            ``training`` folder itself; every path in the infos is relative to it.
        out_dir: where the info files go (created).
        split: the split name of all frames when there is no ``ImageSets/train.txt`` /
            ``val.txt``; with them, the splits are ``train``, ``val`` (and ``test`` when
            ``ImageSets/test.txt`` and ``testing/`` exist).
        reduced: write ``velodyne_reduced/<id>.bin`` (points inside image_2, depth > 0)
            next to ``velodyne/`` and point the infos to them.
        classes: the KITTI names that become ``annos.gt_*`` boxes and ``metainfo.classes``.
        progress: show a tqdm progress bar per split.

    Returns:
        ``{"splits": {split: {"file", "frames", "points", "boxes": {name: count}}}, "notes": [...]}``.

    Raises:
        DataError naming the file for a missing or malformed input file.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"KITTI root {root} is not a directory")
    classes = [str(c) for c in classes]
    if not classes or len(set(classes)) != len(classes):
        raise DataError(f"convert_kitti: classes must be unique names, got {classes}")
    plan, notes = _plan_splits(root, split)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary: dict = {"splits": {}, "notes": notes}
    for name, (folder, ids) in plan.items():
        samples, total_points = [], 0
        for frame, idx in zip(tqdm(ids, desc=f"kitti {name}", disable=not progress, unit="frame"),
                              _sample_indices(ids)):
            sample, npts = _convert_frame(root, folder, frame, idx, classes, reduced)
            samples.append(sample)
            total_points += npts
        infos = {
            "metainfo": {
                "version": "1.0", "dataset": "kitti", "classes": classes, "map_layers": [],
                "point_features": list(POINT_FEATURES), "intensity_range": [0.0, 1.0],
                "conventions": _CONVENTIONS, "cameras": [CAMERA], "split": name,
                "reduced": bool(reduced),
            },
            "data_list": samples,
        }
        path = out_dir / f"infos_{name}.json"
        write_infos(path, infos)
        counts: dict[str, int] = {c: 0 for c in classes}
        for s in samples:
            for n in s.get("annos", {}).get("gt_names", []):
                counts[n] += 1
        summary["splits"][name] = {"file": str(path), "frames": len(samples), "points": total_points,
                                   "boxes": counts}
    return summary
