"""Info files (docs/dataset_format.md, version 1.0): loading, validation and safe paths.

:func:`load_infos` parses an info file and checks it field by field against
the schema of ``docs/dataset_format.md``; the first problem raises
:class:`~nsmae.errors.DataError` naming the file, the JSON path of the field
(``data_list[3].cameras.CAM_FRONT.cam_intrinsic``) and what was expected.
The checks are explicit code (no jsonschema):

- ``metainfo``: ``version`` one of :data:`SUPPORTED_VERSIONS`; ``dataset``,
  ``split`` strings; ``classes``, ``map_layers``, ``cameras`` lists of unique
  strings; ``point_features`` unique strings starting ``x, y, z``;
  ``intensity_range`` ``[lo, hi]`` with ``lo < hi``; ``conventions`` a string
  when present.
- every sample of ``data_list``: ``sample_idx`` (unique int), ``token``
  (unique non-empty string), ``scene_token``, ``frame_idx`` (int >= 0),
  ``timestamp`` (finite seconds), ``ego2global`` (4x4 rigid), ``lidar``
  (``path``, ``num_features`` equal to ``len(point_features)``, 4x4 rigid
  ``lidar2ego``; optional 4x4 rigid ``sensor2lidar``, the map of the raw
  point file's sensor frame into the lidar frame, identity when absent;
  optional ``num_points``, an int >= 0: the rows of the point file, which
  ``LoadPoints`` checks),
  ``sweeps`` (a list, newest first: timestamps non-increasing
  and not after the sample's; each with ``path``, ``timestamp``, 4x4 rigid
  ``sensor2lidar``, optional ``num_points`` as for ``lidar``), ``cameras``
  (one entry for each of ``metainfo.cameras`` and no other: ``path``,
  ``width`` and ``height`` (ints > 0), ``cam_intrinsic`` (3x3, last row
  ``[0, 0, 1]``, positive focal lengths), 4x4 rigid ``cam2lidar`` and
  ``cam2ego``, ``timestamp``).
- ``annos`` (optional): ``gt_boxes`` (M rows of 7 finite numbers, sizes > 0),
  ``gt_velocity`` (M rows of 2; finite, or ``null`` / NaN where unknown, as
  for nuScenes' single-frame annotations), ``gt_names`` (each in
  ``metainfo.classes``), ``gt_attrs`` (a nuScenes attribute or ``""``),
  ``num_lidar_pts`` (ints >= 0), ``instance_ids`` (strings): all of length M.
- ``annos.kitti`` (optional; the KITTI converter's full label): equal-length
  lists (N label lines, ``DontCare`` included) ``name`` (strings),
  ``truncated``, ``alpha``, ``rotation_y`` (finite numbers), ``occluded``
  (ints), ``bbox`` (N rows of 4), ``dimensions`` and ``location`` (N rows of
  3), ``difficulty`` (each in {-1, 0, 1, 2}) and ``box_index`` (each in
  ``[-1, M)``, M the rows of ``gt_boxes``; a row named at most once, and
  ``name`` there equal to that row's ``gt_names``).
- ``kitti_calib`` (optional per-sample, KITTI): matrices by key,
  :data:`KITTI_CALIB_SHAPES` (``P2``, ``R0_rect``, ``Tr_velo_to_cam``
  required; ``P0``, ``P1``, ``P3``, ``Tr_imu_to_velo`` optional; other keys
  ignored); ``P2[:, :3]`` a camera matrix as ``cam_intrinsic``; ``R0_rect`` and
  the 3x3 blocks of the ``Tr_*`` are rotations (the tolerance below).
- ``metainfo.reduced`` (optional, KITTI): a boolean.
- ``map`` (optional): ``path``, ``range`` ``[x_min, y_min, x_max, y_max]``
  with ``min < max``, ``resolution`` > 0.
- Every path: a non-empty relative string without ``..`` components.
  :func:`resolve_path` additionally follows symlinks when a file is opened.

A 4x4 "rigid" transform has the last row ``[0, 0, 0, 1]`` and a rotation block
``R`` with ``R^T R = I`` and ``det R = +1`` (tolerance 1e-3: converters round).
Keys the schema does not name are allowed (forward compatibility) and ignored.
The matrices of the whole file are checked at once (vectorised); only on a
failure does the validator look for the first bad one, to name it.
"""

from __future__ import annotations

import gc
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.fileio import atomic_write_json, json_safe
from nsmae.structures import ATTRIBUTES

__all__ = ["SUPPORTED_VERSIONS", "KITTI_CALIB_SHAPES", "KITTI_DIFFICULTIES", "load_infos", "validate_infos",
           "write_infos", "resolve_path", "check_relative_path"]

#: Info-file format versions this code reads.
SUPPORTED_VERSIONS = ("1.0",)

_RIGID_TOL = 1e-3
_NUMBER_TYPES = frozenset({int, float})  # exact types: bool is not a number here
_ATTRS = frozenset(ATTRIBUTES) | {""}
#: ``kitti_calib`` matrices (the KITTI calib file's keys) and their shapes; the first three are required.
KITTI_CALIB_SHAPES = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "P0": (3, 4), "P1": (3, 4),
                      "P3": (3, 4), "Tr_imu_to_velo": (3, 4)}
_KITTI_CALIB_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")
#: ``annos.kitti.difficulty`` values: -1 none, 0 easy, 1 moderate, 2 hard (mmdetection3d's coding).
KITTI_DIFFICULTIES = (-1, 0, 1, 2)
_KITTI_ROWS = {"bbox": (4, "x1, y1, x2, y2 px"), "dimensions": (3, "h, w, l"),
               "location": (3, "bottom centre x, y, z in the rectified camera frame")}


def _finite(x: int | float) -> bool:
    """``math.isfinite`` that calls an int beyond the float range (JSON allows ``1`` followed by 400 zeros) not
    finite instead of raising OverflowError."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _short(value: Any, limit: int = 120) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int of over 4300 digits somewhere inside
        text = f"<{type(value).__name__} holding a huge integer>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int) and value.bit_length() > 1000:  # repr refuses ints of over 4300 digits
        return f"an integer of {value.bit_length()} bits"
    if isinstance(value, int | float):
        return f"the number {value!r}"
    if isinstance(value, str):
        return f"the string {_short(value, 60)}"
    if isinstance(value, list):
        return f"a list of {len(value)}: {_short(value, 80)}"
    if isinstance(value, dict):
        return f"an object with keys {sorted(value)[:12]}"
    return type(value).__name__


class _Checker:
    """Field checks that raise DataError naming the info file and the field's JSON path."""

    def __init__(self, file: str):
        self.file = file
        self.rigid: list[tuple[str, Any]] = []  # (json path, value) of 4x4 rigid transforms
        self.intrinsics: list[tuple[str, Any]] = []
        self.calib: dict[str, list[tuple[str, Any]]] = {}  # kitti_calib key -> (json path, value)

    def fail(self, path: str, expected: str, got: str | None = None) -> None:
        tail = f", got {got}" if got is not None else ""
        raise DataError(f"info file {self.file}: field {path}: expected {expected}{tail}")

    def get(self, obj: Mapping, key: str, path: str, expected: str) -> Any:
        if key not in obj:
            where = path.rsplit(".", 1)[0] if "." in path else "the top level"
            raise DataError(
                f"info file {self.file}: field {path} is missing (expected {expected}); "
                f"{where} has keys {sorted(obj)}"
            )
        return obj[key]

    def obj(self, value: Any, path: str) -> dict:
        if not isinstance(value, dict):
            self.fail(path, "an object", _kind(value))
        return value

    def lst(self, value: Any, path: str, what: str = "a list") -> list:
        if not isinstance(value, list):
            self.fail(path, what, _kind(value))
        return value

    def string(self, value: Any, path: str, nonempty: bool = True) -> str:
        if not isinstance(value, str) or (nonempty and not value):
            self.fail(path, "a non-empty string" if nonempty else "a string", _kind(value))
        return value

    def integer(self, value: Any, path: str, minimum: int | None = None) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or (minimum is not None and value < minimum):
            self.fail(path, "an integer" + (f" >= {minimum}" if minimum is not None else ""), _kind(value))
        return value

    def number(self, value: Any, path: str, positive: bool = False) -> float:
        ok = type(value) in _NUMBER_TYPES and _finite(value)
        if not ok or (positive and value <= 0):
            self.fail(path, "a finite number" + (" > 0" if positive else ""), _kind(value))
        return float(value)

    def strings(self, value: Any, path: str, unique: bool = True, nonempty: bool = True) -> list[str]:
        self.lst(value, path, "a list of strings")
        if not set(map(type, value)) <= {str} or (nonempty and "" in value):  # C-level scans; loop only to name it
            for i, v in enumerate(value):
                self.string(v, f"{path}[{i}]", nonempty)
        if unique and len(set(value)) != len(value):
            dup = next(v for i, v in enumerate(value) if v in value[:i])
            self.fail(path, "unique names", f"{dup!r} twice")
        return value

    def path(self, value: Any, path: str) -> str:
        self.string(value, path)
        problem = _relative_path_problem(value)
        if problem:
            self.fail(path, f"a path relative to the data root ({problem})", _kind(value))
        return value

    def matrix(self, value: Any, path: str, rigid: bool) -> None:
        """Queue a 4x4 rigid transform (``rigid``) or a 3x3 intrinsic matrix for the batched check."""
        (self.rigid if rigid else self.intrinsics).append((path, value))

    def calib_matrix(self, key: str, value: Any, path: str) -> None:
        """Queue a ``kitti_calib`` matrix (shape and checks by ``key``, :data:`KITTI_CALIB_SHAPES`)."""
        self.calib.setdefault(key, []).append((path, value))

    # ----------------------------------------------------------- batched matrix checks
    def _one_matrix(self, path: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
        rows, cols = shape
        expected = f"a {rows}x{cols} matrix (a list of {rows} lists of {cols} finite numbers)"
        if not isinstance(value, list) or len(value) != rows:
            self.fail(path, expected, _kind(value))
        for r, row in enumerate(value):
            if not isinstance(row, list) or len(row) != cols:
                self.fail(path, expected, f"row {r} = {_short(row)}")
            for c, x in enumerate(row):
                if not isinstance(x, int | float) or isinstance(x, bool) or not _finite(x):
                    self.fail(path, expected, f"element [{r}][{c}] = {x!r}")
        return np.asarray(value, dtype=np.float64)

    def _stack(self, items: list[tuple[str, Any]], shape: tuple[int, int]) -> np.ndarray:
        try:
            arr = np.asarray([v for _, v in items], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # ragged, non-numeric, or an int beyond float64
            arr = None
        if arr is None or arr.shape != (len(items), *shape) or not np.isfinite(arr).all():
            for p, v in items:  # find and name the first malformed one
                self._one_matrix(p, v, shape)
            raise DataError(f"info file {self.file}: malformed {shape[0]}x{shape[1]} matrices")  # not reached
        return arr

    def check_matrices(self) -> None:
        if self.rigid:
            m = self._stack(self.rigid, (4, 4))
            last_ok = np.abs(m[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) <= 1e-6
            not_rot, ortho, det = _not_rotation(m[:, :3, :3])
            bad = ~last_ok | not_rot
            if bad.any():
                i = int(np.argmax(bad))
                path, value = self.rigid[i]
                if not last_ok[i]:
                    self.fail(path, "a 4x4 rigid transform with last row [0, 0, 0, 1]", f"last row {value[3]}")
                self.fail(path, f"a 4x4 rigid transform whose 3x3 rotation R has R^T R = I and det R = 1 "
                                f"(tolerance {_RIGID_TOL})",
                          f"max |R^T R - I| = {ortho[i]:.3g}, det R = {det[i]:.6g}")
        if self.intrinsics:
            bad = _not_camera_matrix(self._stack(self.intrinsics, (3, 3)))
            if bad.any():
                i = int(np.argmax(bad))
                path, value = self.intrinsics[i]
                self.fail(path, "a 3x3 camera matrix K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0",
                          _short(value))
        for key, items in self.calib.items():
            m = self._stack(items, KITTI_CALIB_SHAPES[key])
            if key == "P2":  # the converter and the dataset read K = P2[:, :3] and t = K^-1 P2[:, 3]
                bad = _not_camera_matrix(m[:, :, :3])
                if bad.any():
                    path, value = items[int(np.argmax(bad))]
                    self.fail(path, "a rectified KITTI projection K [I | t] (3x4) whose K = P2[:, :3] is [[fx, s, "
                                    "cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", _short(value))
            elif key == "R0_rect" or key.startswith("Tr_"):
                bad, ortho, det = _not_rotation(m[:, :3, :3])
                if bad.any():
                    i = int(np.argmax(bad))
                    what = "a 3x3 rotation" if key == "R0_rect" else "a 3x4 rigid transform [R | t]"
                    self.fail(items[i][0], f"{what} with R^T R = I and det R = 1 (tolerance {_RIGID_TOL})",
                              f"max |R^T R - I| = {ortho[i]:.3g}, det R = {det[i]:.6g}")


def _not_rotation(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (n, 3, 3) matrices: (n,) bool "not a rotation within the tolerance", max |R^T R - I| and det R."""
    ortho = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    return (ortho > _RIGID_TOL) | (np.abs(det - 1.0) > _RIGID_TOL), ortho, det


def _not_camera_matrix(k: np.ndarray) -> np.ndarray:
    """For (n, 3, 3) matrices: (n,) bool "not K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"."""
    last_ok = np.abs(k[:, 2] - np.array([0.0, 0.0, 1.0])).max(axis=1) <= 1e-6
    focal_ok = (k[:, 0, 0] > 0) & (k[:, 1, 1] > 0) & (k[:, 1, 0] == 0)
    return ~last_ok | ~focal_ok


_DRIVE = re.compile(r"^[A-Za-z]:")
_SEP = re.compile(r"[/\\]")


def _relative_path_problem(rel: str) -> str | None:
    """Why ``rel`` is not an acceptable data-root-relative path, or None (string checks: this runs per field)."""
    if rel.startswith(("/", "\\")) or _DRIVE.match(rel) or os.path.isabs(rel):
        return "absolute paths are refused"
    if ".." in _SEP.split(rel):
        return "'..' components are refused: every path must stay inside the data root"
    return None


def check_relative_path(rel: Any, info_file: str | os.PathLike = "<info>", field: str = "<path>") -> str:
    """``rel`` if it is a non-empty relative path without ``..``; else DataError naming the file and field."""
    if not isinstance(rel, str) or not rel:
        raise DataError(f"info file {info_file}: field {field}: expected a non-empty relative path, got {_kind(rel)}")
    problem = _relative_path_problem(rel)
    if problem:
        raise DataError(f"info file {info_file}: field {field}: {rel!r} is not a path relative to the data root: "
                        f"{problem}")
    return rel


def resolve_path(data_root: str | os.PathLike, rel: Any, info_file: str | os.PathLike = "<info>",
                 field: str = "<path>") -> Path:
    """The absolute path of ``rel`` inside ``data_root``, refusing anything that escapes it.

    Refused (DataError naming ``info_file`` and ``field``): absolute paths,
    ``..`` components, and paths that leave the data root once symlinks are
    resolved. The file need not exist (loaders report a missing file
    themselves, naming the sample).
    """
    check_relative_path(rel, info_file, field)
    root = Path(os.path.realpath(data_root))
    target = Path(os.path.realpath(root / rel))
    if target != root and root not in target.parents:
        raise DataError(
            f"info file {info_file}: field {field}: {rel!r} resolves to {target}, outside the data root {root} "
            f"(through a symlink); every path must stay inside the data root"
        )
    return target


# ---------------------------------------------------------------------------- schema walk
def _check_metainfo(ck: _Checker, meta: Any) -> dict:
    ck.obj(meta, "metainfo")
    version = ck.get(meta, "version", "metainfo.version", f"the format version, one of {list(SUPPORTED_VERSIONS)}")
    if version not in SUPPORTED_VERSIONS:
        ck.fail("metainfo.version", f"a supported format version {list(SUPPORTED_VERSIONS)} (re-run the converter "
                                    f"that wrote this file)", _kind(version))
    ck.string(ck.get(meta, "dataset", "metainfo.dataset", "the dataset name"), "metainfo.dataset")
    ck.string(ck.get(meta, "split", "metainfo.split", "the split name"), "metainfo.split")
    classes = ck.strings(ck.get(meta, "classes", "metainfo.classes", "the class names"), "metainfo.classes")
    if not classes:
        ck.fail("metainfo.classes", "at least one class name", "an empty list")
    ck.strings(ck.get(meta, "map_layers", "metainfo.map_layers", "the map layer names"), "metainfo.map_layers")
    ck.strings(ck.get(meta, "cameras", "metainfo.cameras", "the camera names"), "metainfo.cameras")
    feats = ck.strings(ck.get(meta, "point_features", "metainfo.point_features", "the point columns"),
                       "metainfo.point_features")
    if feats[:3] != ["x", "y", "z"]:
        ck.fail("metainfo.point_features", "a list starting with 'x', 'y', 'z'", _kind(feats))
    rng = ck.lst(ck.get(meta, "intensity_range", "metainfo.intensity_range", "[lo, hi]"), "metainfo.intensity_range")
    if len(rng) != 2:
        ck.fail("metainfo.intensity_range", "[lo, hi] (2 numbers)", _kind(rng))
    lo = ck.number(rng[0], "metainfo.intensity_range[0]")
    hi = ck.number(rng[1], "metainfo.intensity_range[1]")
    if not lo < hi:
        ck.fail("metainfo.intensity_range", "lo < hi", _kind(rng))
    if "conventions" in meta:
        ck.string(meta["conventions"], "metainfo.conventions", nonempty=False)
    if "reduced" in meta and not isinstance(meta["reduced"], bool):
        ck.fail("metainfo.reduced", "a boolean (whether the point files are field-of-view crops)",
                _kind(meta["reduced"]))
    return meta


def _count(ck: _Checker, value: Any, path: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        ck.fail(path, "an integer >= 0 (the rows of the point file)", _kind(value))


def _check_sample(ck: _Checker, s: Any, p: str, meta: dict) -> None:
    ck.obj(s, p)
    ck.integer(ck.get(s, "sample_idx", f"{p}.sample_idx", "an integer"), f"{p}.sample_idx")
    ck.string(ck.get(s, "token", f"{p}.token", "the sample token"), f"{p}.token")
    ck.string(ck.get(s, "scene_token", f"{p}.scene_token", "the scene token"), f"{p}.scene_token")
    ck.integer(ck.get(s, "frame_idx", f"{p}.frame_idx", "an integer >= 0"), f"{p}.frame_idx", minimum=0)
    stamp = ck.number(ck.get(s, "timestamp", f"{p}.timestamp", "seconds"), f"{p}.timestamp")
    ck.matrix(ck.get(s, "ego2global", f"{p}.ego2global", "a 4x4 transform"), f"{p}.ego2global", rigid=True)

    lidar = ck.obj(ck.get(s, "lidar", f"{p}.lidar", "an object"), f"{p}.lidar")
    ck.path(ck.get(lidar, "path", f"{p}.lidar.path", "a relative path"), f"{p}.lidar.path")
    nf = ck.integer(ck.get(lidar, "num_features", f"{p}.lidar.num_features", "an integer"),
                    f"{p}.lidar.num_features", minimum=3)
    if nf != len(meta["point_features"]):
        ck.fail(f"{p}.lidar.num_features", f"{len(meta['point_features'])} (the length of metainfo.point_features "
                                           f"{meta['point_features']})", _kind(nf))
    ck.matrix(ck.get(lidar, "lidar2ego", f"{p}.lidar.lidar2ego", "a 4x4 transform"), f"{p}.lidar.lidar2ego",
              rigid=True)
    if "sensor2lidar" in lidar:  # raw keyframe sensor frame -> lidar frame (identity when absent)
        ck.matrix(lidar["sensor2lidar"], f"{p}.lidar.sensor2lidar", rigid=True)
    if "num_points" in lidar:  # the rows of the point file: LoadPoints refuses a file with another count
        _count(ck, lidar["num_points"], f"{p}.lidar.num_points")

    sweeps = ck.lst(ck.get(s, "sweeps", f"{p}.sweeps", "a list (may be empty)"), f"{p}.sweeps")
    prev = stamp
    for j, sw in enumerate(sweeps):
        q = f"{p}.sweeps[{j}]"
        ck.obj(sw, q)
        ck.path(ck.get(sw, "path", f"{q}.path", "a relative path"), f"{q}.path")
        t = ck.number(ck.get(sw, "timestamp", f"{q}.timestamp", "seconds"), f"{q}.timestamp")
        if t > prev + 1e-6:
            ck.fail(f"{q}.timestamp", f"sweeps newest first, each not later than the one before ({prev}; the "
                                      f"sample is at {stamp})", _kind(t))
        prev = t
        ck.matrix(ck.get(sw, "sensor2lidar", f"{q}.sensor2lidar", "a 4x4 transform"), f"{q}.sensor2lidar",
                  rigid=True)
        if "num_points" in sw:
            _count(ck, sw["num_points"], f"{q}.num_points")

    cams = ck.obj(ck.get(s, "cameras", f"{p}.cameras", "an object camera name -> camera"), f"{p}.cameras")
    wanted = meta["cameras"]
    for name in cams:
        if name not in wanted:
            ck.fail(f"{p}.cameras.{name}", f"only cameras listed in metainfo.cameras {wanted}", f"camera {name!r}")
    for name in wanted:
        q = f"{p}.cameras.{name}"
        cam = ck.obj(ck.get(cams, name, q, "the camera's entry (every camera of metainfo.cameras)"), q)
        ck.path(ck.get(cam, "path", f"{q}.path", "a relative path"), f"{q}.path")
        ck.integer(ck.get(cam, "width", f"{q}.width", "pixels"), f"{q}.width", minimum=1)
        ck.integer(ck.get(cam, "height", f"{q}.height", "pixels"), f"{q}.height", minimum=1)
        ck.matrix(ck.get(cam, "cam_intrinsic", f"{q}.cam_intrinsic", "a 3x3 matrix"), f"{q}.cam_intrinsic",
                  rigid=False)
        ck.matrix(ck.get(cam, "cam2lidar", f"{q}.cam2lidar", "a 4x4 transform"), f"{q}.cam2lidar", rigid=True)
        ck.matrix(ck.get(cam, "cam2ego", f"{q}.cam2ego", "a 4x4 transform"), f"{q}.cam2ego", rigid=True)
        ck.number(ck.get(cam, "timestamp", f"{q}.timestamp", "seconds"), f"{q}.timestamp")

    if "kitti_calib" in s:
        q = f"{p}.kitti_calib"
        calib = ck.obj(s["kitti_calib"], q)
        for key in _KITTI_CALIB_REQUIRED:
            rows, cols = KITTI_CALIB_SHAPES[key]
            ck.get(calib, key, f"{q}.{key}", f"a {rows}x{cols} matrix (KITTI needs P2, R0_rect and Tr_velo_to_cam)")
        for key in KITTI_CALIB_SHAPES:
            if key in calib:
                ck.calib_matrix(key, calib[key], f"{q}.{key}")
    if "annos" in s:
        _check_annos(ck, s["annos"], f"{p}.annos", meta)
    if "map" in s:
        q = f"{p}.map"
        m = ck.obj(s["map"], q)
        ck.path(ck.get(m, "path", f"{q}.path", "a relative path"), f"{q}.path")
        rng = ck.lst(ck.get(m, "range", f"{q}.range", "[x_min, y_min, x_max, y_max]"), f"{q}.range")
        if len(rng) != 4:
            ck.fail(f"{q}.range", "[x_min, y_min, x_max, y_max] (4 numbers)", _kind(rng))
        vals = [ck.number(v, f"{q}.range[{i}]") for i, v in enumerate(rng)]
        if not (vals[0] < vals[2] and vals[1] < vals[3]):
            ck.fail(f"{q}.range", "x_min < x_max and y_min < y_max", _kind(rng))
        ck.number(ck.get(m, "resolution", f"{q}.resolution", "metres per cell"), f"{q}.resolution", positive=True)


def _rows(ck: _Checker, value: Any, path: str, cols: int, allow_nan: bool, what: str) -> np.ndarray:
    """An (M, cols) float64 array of a list of rows; names the first bad row on failure."""
    ck.lst(value, path, f"a list of rows of {cols} numbers ({what})")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(len(value), -1) if value else np.zeros((0, cols))
    except (TypeError, ValueError, OverflowError):  # ragged, non-numeric, or an int beyond float64
        arr = None

    def bad_num(x: Any) -> bool:
        if x is None:
            return not allow_nan
        if not isinstance(x, int | float) or isinstance(x, bool):
            return True
        return not (_finite(x) or (allow_nan and isinstance(x, float) and math.isnan(x)))

    if arr is None or arr.shape[1] != cols or not (np.isfinite(arr) | (np.isnan(arr) & allow_nan)).all():
        for i, row in enumerate(value):
            if not isinstance(row, list) or len(row) != cols or any(bad_num(x) for x in row):
                null = " (null where unknown)" if allow_nan else ""
                ck.fail(f"{path}[{i}]", f"{cols} finite numbers{null} ({what})", _kind(row))
    return arr


def _check_annos(ck: _Checker, annos: Any, p: str, meta: dict) -> None:
    ck.obj(annos, p)
    boxes = _rows(ck, ck.get(annos, "gt_boxes", f"{p}.gt_boxes", "a list of boxes"), f"{p}.gt_boxes", 7, False,
                  "x, y, z, dx, dy, dz, yaw")
    m = len(boxes)
    small = np.flatnonzero((boxes[:, 3:6] <= 0).any(axis=1))
    if small.size:
        i = int(small[0])
        ck.fail(f"{p}.gt_boxes[{i}]", "sizes dx, dy, dz > 0", _kind(annos["gt_boxes"][i]))
    _rows(ck, ck.get(annos, "gt_velocity", f"{p}.gt_velocity", "a list of velocities"), f"{p}.gt_velocity", 2,
          True, "vx, vy in m/s")
    names = ck.strings(ck.get(annos, "gt_names", f"{p}.gt_names", "class names"), f"{p}.gt_names", unique=False)
    attrs = ck.strings(ck.get(annos, "gt_attrs", f"{p}.gt_attrs", "attribute names"), f"{p}.gt_attrs",
                       unique=False, nonempty=False)
    npts = ck.lst(ck.get(annos, "num_lidar_pts", f"{p}.num_lidar_pts", "point counts"), f"{p}.num_lidar_pts")
    ids = ck.strings(ck.get(annos, "instance_ids", f"{p}.instance_ids", "instance ids"), f"{p}.instance_ids",
                     unique=False)
    for key, seq in (("gt_velocity", annos["gt_velocity"]), ("gt_names", names), ("gt_attrs", attrs),
                     ("num_lidar_pts", npts), ("instance_ids", ids)):
        if len(seq) != m:
            ck.fail(f"{p}.{key}", f"{m} entries (one per row of {p}.gt_boxes; the annos lists have equal length)",
                    f"{len(seq)}")
    classes = set(meta["classes"])
    unknown = [i for i, n in enumerate(names) if n not in classes] if not classes.issuperset(names) else []
    if unknown:
        i = unknown[0]
        ck.fail(f"{p}.gt_names[{i}]", f"one of metainfo.classes {meta['classes']}", _kind(names[i]))
    if not _ATTRS.issuperset(attrs):
        i = next(i for i, a in enumerate(attrs) if a not in _ATTRS)
        ck.fail(f"{p}.gt_attrs[{i}]", f"'' or a nuScenes attribute {list(ATTRIBUTES)}", _kind(attrs[i]))
    counts = _numbers(ck, npts, f"{p}.num_lidar_pts", integer=True)  # names a non-integer (a list, ...)
    if (counts < 0).any():
        i = int(np.argmax(counts < 0))
        ck.fail(f"{p}.num_lidar_pts[{i}]", "an integer >= 0", _kind(npts[i]))
    if "kitti" in annos:
        _check_kitti_anno(ck, annos["kitti"], f"{p}.kitti", names)


def _numbers(ck: _Checker, value: list, path: str, integer: bool) -> np.ndarray:
    """A list of finite numbers (``integer``: ints, not bools) as a float64 / int64 array; names the first bad one."""
    arr = None
    if set(map(type, value)) <= ({int} if integer else _NUMBER_TYPES):  # a C-level scan; loop only to name it
        try:
            arr = np.asarray(value, dtype=np.int64 if integer else np.float64).reshape(len(value))
        except OverflowError:
            arr = None
        if arr is not None and not integer and not np.isfinite(arr).all():
            arr = None
    if arr is None:
        for i, v in enumerate(value):
            if integer:
                ck.integer(v, f"{path}[{i}]")
                if not -(2**63) <= v < 2**63:
                    ck.fail(f"{path}[{i}]", "an integer within int64", _kind(v))
            else:
                ck.number(v, f"{path}[{i}]")
        arr = np.asarray(value, dtype=np.int64 if integer else np.float64).reshape(len(value))  # all checked
    return arr


def _check_kitti_anno(ck: _Checker, kitti: Any, p: str, gt_names: list[str]) -> None:
    """``annos.kitti``: the full KITTI label (every line of label_2, DontCare included) as parallel lists."""
    ck.obj(kitti, p)
    what = "one entry per label line"
    names = ck.strings(ck.get(kitti, "name", f"{p}.name", f"the KITTI object names ({what})"), f"{p}.name",
                       unique=False)
    n = len(names)
    keys = ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "difficulty",
            "box_index")
    for key in keys:
        value = ck.lst(ck.get(kitti, key, f"{p}.{key}", f"a list ({what})"), f"{p}.{key}", f"a list ({what})")
        if len(value) != n:
            ck.fail(f"{p}.{key}", f"{n} entries (one per entry of {p}.name; the annos.kitti lists have equal "
                                  f"length)", f"{len(value)}")
    for key in ("truncated", "alpha", "rotation_y"):
        _numbers(ck, kitti[key], f"{p}.{key}", integer=False)
    _numbers(ck, kitti["occluded"], f"{p}.occluded", integer=True)
    for key, (cols, meaning) in _KITTI_ROWS.items():
        _rows(ck, kitti[key], f"{p}.{key}", cols, False, meaning)
    diff = _numbers(ck, kitti["difficulty"], f"{p}.difficulty", integer=True)
    bad = np.flatnonzero(~np.isin(diff, KITTI_DIFFICULTIES))
    if bad.size:
        i = int(bad[0])
        ck.fail(f"{p}.difficulty[{i}]", f"one of {list(KITTI_DIFFICULTIES)} (none, easy, moderate, hard)",
                _kind(kitti["difficulty"][i]))
    m = len(gt_names)
    rows_of = f"the row of annos.gt_boxes ({m} rows) or -1"
    index = _numbers(ck, kitti["box_index"], f"{p}.box_index", integer=True)
    bad = np.flatnonzero((index < -1) | (index >= m))
    if bad.size:
        i = int(bad[0])
        ck.fail(f"{p}.box_index[{i}]", f"an integer in [-1, {m}) ({rows_of})", _kind(kitti["box_index"][i]))
    lines = np.flatnonzero(index >= 0)
    used = index[lines]
    order = np.argsort(used, kind="stable")
    twice = np.flatnonzero(used[order][1:] == used[order][:-1])
    if twice.size:
        i = int(lines[order[twice[0] + 1]])
        ck.fail(f"{p}.box_index[{i}]", f"each row of annos.gt_boxes named by at most one label line ({rows_of})",
                f"{int(index[i])}, also named by {p}.box_index[{int(lines[order[twice[0]]])}]")
    if lines.size:
        differ = np.flatnonzero(np.asarray(names, dtype=object)[lines] != np.asarray(gt_names, dtype=object)[used])
        if differ.size:
            i = int(lines[differ[0]])
            ck.fail(f"{p}.name[{i}]", f"the name of annos.gt_names[{int(index[i])}] ({gt_names[int(index[i])]!r}; "
                                      f"{p}.box_index[{i}] = {int(index[i])})", _kind(names[i]))


def validate_infos(infos: Any, file: str | os.PathLike = "<info>") -> dict:
    """Check a parsed info dict against the schema; return it, or raise DataError naming the bad field."""
    was_enabled = gc.isenabled()
    gc.disable()  # the walk allocates many small objects; collections of the big parsed tree are pure overhead
    try:
        return _validate(infos, file)
    finally:
        if was_enabled:
            gc.enable()


def _validate(infos: Any, file: str | os.PathLike) -> dict:
    ck = _Checker(str(file))
    if not isinstance(infos, dict):
        ck.fail("<top level>", "an object with keys 'metainfo' and 'data_list'", _kind(infos))
    meta = _check_metainfo(ck, ck.get(infos, "metainfo", "metainfo", "an object"))
    data = ck.lst(ck.get(infos, "data_list", "data_list", "a list of samples"), "data_list")
    for i, s in enumerate(data):
        _check_sample(ck, s, f"data_list[{i}]", meta)
    ck.check_matrices()
    for key in ("sample_idx", "token"):
        seen: dict = {}
        for i, s in enumerate(data):
            v = s[key]
            if v in seen:
                ck.fail(f"data_list[{i}].{key}", f"a {key} unique within the file", f"{v!r}, also used by "
                                                                                     f"data_list[{seen[v]}]")
            seen[v] = i
    return infos


def load_infos(path: str | os.PathLike, validate: bool = True) -> dict:
    """Parse and validate an info file (docs/dataset_format.md); DataError naming the file and field on failure."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise DataError(f"info file {path} does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"info file {path} cannot be read: {e}") from e
    try:
        infos = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"info file {path} is not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}") from e
    except (ValueError, RecursionError) as e:  # an integer of over 4300 digits; arrays nested beyond the stack
        raise DataError(f"info file {path} cannot be parsed: {e}") from e
    return validate_infos(infos, path) if validate else infos


def write_infos(path: str | os.PathLike, infos: dict) -> None:
    """Validate ``infos`` and write it atomically as JSON (converters call this, so a bad file is never written).

    NumPy arrays and tensors become lists and NaN (unknown velocities) ``null``
    first (:func:`nsmae.fileio.json_safe`), so what is validated is what is written.
    """
    plain = json_safe(infos)
    validate_infos(plain, path)
    atomic_write_json(path, plain, indent=None)
