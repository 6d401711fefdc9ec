"""Loading steps: multi-view images, lidar points (with sweeps; ``.bin``, ``.npy``, ``.pcd``, ``.ply``) and BEV map
masks. Bad sensor data follows the policy of docs/dataset_format.md "Bad sensor data" (:func:`check_points`)."""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from nsmae.errors import ConfigError, DataError
from nsmae.pipelines.transforms_3d import bev_grid_shape, warp_bev_raster
from nsmae.registry import TRANSFORMS
from nsmae.structures import FROM_CONTEXT, MAP_LAYERS, Geometry

__all__ = [
    "LoadMultiViewImages", "LoadPoints", "LoadMapMasks", "POINT_CLOUD_EXTENSIONS", "POINT_VALUE_BOUNDS",
    "OTHER_VALUE_BOUND", "check_points", "point_file_features", "read_point_file", "sample_name",
]

logger = logging.getLogger(__name__)


def sample_name(results: dict) -> str:
    """``sample 'token' (index 3)`` for error messages."""
    return f"sample {results.get('sample_token', '?')!r} (sample_idx {results.get('sample_idx', '?')})"


@TRANSFORMS.register_module()
class LoadMultiViewImages:
    """Read the sample's camera images (OpenCV), BGR -> RGB.

    Reads ``results['img_paths']`` (N absolute paths, in ``results['cam_names']``
    order) and checks each image's size against the info's ``width`` /
    ``height`` (``results['img_sizes']``, (N, 2) as (H, W)): calibration is
    only valid for the image size it was made for.

    Adds:
        ``img``: (N, H, W, 3) RGB, float32 in [0, 1] (``to_float32=True``) or
        uint8 (``to_float32=False``: cheaper when :class:`ImageAug3D` shrinks
        large images next; it outputs float32 in [0, 1] either way). Channels
        last through the pipeline; the collate function makes (B, N, 3, H, W).
        Cameras of different sizes give a list of (H_i, W_i, 3) arrays instead,
        which :class:`ImageAug3D` brings to one size.
        ``img_shape`` and ``ori_img_shape``: (N, 2) int64 (H, W).
    Raises:
        DataError naming the sample, the camera and the path of a missing or
        unreadable image, or one whose size differs from the info.
    """

    def __init__(self, to_float32: bool = True):
        self.to_float32 = to_float32

    def __call__(self, results: dict) -> dict:
        images = []
        for name, path, (h, w) in zip(results["cam_names"], results["img_paths"], results["img_sizes"].tolist()):
            if not os.path.isfile(path):
                raise DataError(f"{sample_name(results)}: camera {name}: image file {path} does not exist")
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise DataError(f"{sample_name(results)}: camera {name}: image file {path} cannot be decoded")
            if img.shape[:2] != (h, w):
                raise DataError(f"{sample_name(results)}: camera {name}: image {path} is {img.shape[1]}x{img.shape[0]}"
                                f" (W x H) but the info says {w}x{h}")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            images.append(img.astype(np.float32) / 255.0 if self.to_float32 else img)
        same = len({im.shape for im in images}) <= 1
        results["img"] = np.stack(images) if same and images else images  # (N, H, W, 3)
        shapes = np.array([im.shape[:2] for im in images], dtype=np.int64).reshape(-1, 2)
        results["img_shape"] = shapes
        results["ori_img_shape"] = shapes.copy()
        return results


#: Point file extensions read through open3d's tensor IO (``.npy`` is a NumPy array; every other extension is raw
#: float32 ``.bin``).
POINT_CLOUD_EXTENSIONS = (".pcd", ".ply")

#: Sanity bounds (inclusive) of point values by column name, for the columns whose range the dataset does not
#: declare. They are far outside what a lidar measures (it sees < 1 km): their job is to catch a corrupt or
#: misread file (wrong ``num_features``, dtype, byte order or offset turns floats into values like 3e38), not to
#: crop. ``intensity`` uses the dataset's declared ``metainfo.intensity_range`` when there is one.
POINT_VALUE_BOUNDS: dict[str, tuple[float, float]] = {
    "x": (-1e4, 1e4), "y": (-1e4, 1e4), "z": (-1e4, 1e4), "intensity": (0.0, 65535.0),
}
#: |value| bound of every other column (``ring``, ``time``, ... ; nanoseconds within a sweep stay below it).
OTHER_VALUE_BOUND = 1e9

_PCD_HEADER_BYTES = 65536  # PCD / PLY headers are a few hundred bytes; a longer one is malformed
_PLY_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
                   "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _read_head(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read(_PCD_HEADER_BYTES)


def _pcd_layout_problem(path: str, size: int) -> str | None:
    """Why the PCD file's body disagrees with its header, or None.

    open3d 0.20 returns a truncated ASCII PCD padded with uninitialised memory, and a header whose ``POINTS``
    is too small silently drops the rest; comparing the header with the body size (binary) or the number of
    values (ASCII) catches both before open3d reads anything.
    """
    head = _read_head(path)
    fields: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in fields:
        end = head.find(b"\n", pos)
        if end < 0:  # without FIELDS open3d reads nothing and says so; with them it reads garbage
            return "its header ends before the DATA line (truncated, or a corrupt header)" if "FIELDS" in fields \
                else None
        line = head[pos:end].decode("latin-1").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, _, value = line.partition(" ")
            fields[key] = value.split()
    try:
        names = fields["FIELDS"]
        sizes = [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields["COUNT"]] if "COUNT" in fields else [1] * len(names)
        width, height = int(fields["WIDTH"][0]), int(fields["HEIGHT"][0])
        points = int(fields["POINTS"][0]) if "POINTS" in fields else width * height
        data = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        return f"its header is malformed ({type(e).__name__}: {e}; it has {sorted(fields)})"
    if not names or not len(names) == len(sizes) == len(counts) == len(fields.get("TYPE", names)):
        return f"its header is malformed (FIELDS, SIZE, TYPE, COUNT of different lengths: {fields})"
    if points != width * height or points < 0 or min(sizes + counts) < 1:
        return f"its header is malformed (POINTS {points}, WIDTH {width} x HEIGHT {height}, SIZE {sizes}, " \
               f"COUNT {counts})"
    row = sum(s * c for s, c in zip(sizes, counts))
    expected = points * row
    body = size - pos
    if data == "binary":
        if body < expected or body - expected >= row:
            return f"its header declares {points} points of {row} bytes ({expected} bytes) but {body} bytes " \
                   f"follow the header: truncated, or a corrupt header"
    elif data == "ascii":
        with open(path, "rb") as f:
            f.seek(pos)
            values = len(f.read().split())
        if values != points * sum(counts):
            return f"its header declares {points} points of {sum(counts)} values ({points * sum(counts)} values) " \
                   f"but the ASCII body holds {values}: truncated, or a corrupt header"
    elif data == "binary_compressed":
        with open(path, "rb") as f:
            f.seek(pos)
            sizes_raw = f.read(8)
        if len(sizes_raw) < 8:
            return "its compressed body is missing (truncated)"
        packed, unpacked = struct.unpack("<II", sizes_raw)
        if unpacked != expected or 8 + packed > body:
            return f"its header declares {points} points of {row} bytes ({expected} bytes) but the compressed " \
                   f"body says {unpacked} bytes in {packed} ({body - 8} present): truncated, or a corrupt header"
    else:
        return f"its header names an unknown DATA format {data!r} (ascii, binary, binary_compressed)"
    return None


def _ply_layout_problem(path: str, size: int) -> str | None:
    """Why the PLY file's body disagrees with its header, or None (open3d 0.20 returns a truncated PLY padded
    with uninitialised memory). Files with list properties (faces) are checked up to the first such element."""
    head = _read_head(path)
    end = head.find(b"end_header")
    nl = head.find(b"\n", end) if end >= 0 else -1
    lines = [ln.split() for ln in head[:end].decode("latin-1").splitlines()] if nl >= 0 else []
    if not lines or lines[0] != ["ply"]:  # not a PLY header (or cut inside it): open3d reads nothing, and says so
        return None
    fmt, elements = None, []  # elements: [name, count, [property byte sizes, or None for a list]]
    for words in lines[1:]:
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property":
                elements[-1][2].append(None if words[1] == "list" else _PLY_TYPE_BYTES[words[1]])
            else:
                return f"its header has an unknown line {' '.join(words)!r}"
        except (IndexError, ValueError, KeyError) as e:
            return f"its header line {' '.join(words)!r} is malformed ({type(e).__name__}: {e})"
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        return f"its header names an unknown format {fmt!r}"
    if any(count < 0 for _, count, _ in elements):
        return f"its header declares a negative element count ({elements})"
    scalar = []
    for element in elements:  # the elements before the first one with a list property have a fixed size
        if None in element[2]:
            break
        scalar.append(element)
    exact = len(scalar) == len(elements)
    body_start = nl + 1
    if fmt == "ascii":
        if not exact:
            return None
        expected = sum(count * len(props) for _, count, props in scalar)
        with open(path, "rb") as f:
            f.seek(body_start)
            values = len(f.read().split())
        if values != expected:
            return f"its header declares {expected} values ({[(n, c) for n, c, _ in elements]}) but the ASCII body " \
                   f"holds {values}: truncated, or a corrupt header"
        return None
    expected = sum(count * sum(props) for _, count, props in scalar)
    row = max((sum(props) for _, _, props in scalar), default=1) or 1
    body = size - body_start
    if body < expected or (exact and body - expected >= row):
        more = "" if exact else " or more"
        return f"its header declares {[(n, c) for n, c, _ in elements]} ({expected} bytes{more}) but {body} bytes " \
               f"follow the header: truncated, or a corrupt header"
    return None


def _point_cloud_columns(path: str) -> dict[str, np.ndarray]:
    """The per-point columns of a ``.pcd`` / ``.ply`` file, read with ``open3d.t.io.read_point_cloud``.

    ``x``, ``y``, ``z`` come from open3d's ``positions``; every other attribute of one value
    per point (``intensity``, ``ring``, ``time``, ...) is a column under its own name. Wider
    attributes (``colors``, ``normals``) are listed as ``name[0]``, ``name[1]``, ...
    The header is first checked against the body (:func:`_pcd_layout_problem`, :func:`_ply_layout_problem`):
    open3d does not report a truncated file.
    """
    size = os.path.getsize(path)
    problem = (_pcd_layout_problem if path.lower().endswith(".pcd") else _ply_layout_problem)(path, size)
    if problem:
        raise DataError(f"point file {path} cannot be read: {problem}")
    try:
        import open3d as o3d
    except ImportError as e:  # a declared dependency; say so rather than fail obscurely
        raise DataError(f"reading {path} needs open3d (pip install open3d): {e}") from e
    try:  # a corrupt header can give attribute names that are not UTF-8
        cloud = o3d.t.io.read_point_cloud(str(path))
        attrs = {k: cloud.point[k].numpy() for k in cloud.point}
    except (UnicodeDecodeError, RuntimeError) as e:
        raise DataError(f"point file {path} cannot be read: open3d: {type(e).__name__}: {e}") from e
    if "positions" not in attrs:
        raise DataError(f"point file {path} cannot be read: open3d found no points in it (malformed, or a cloud "
                        f"of 0 points, which open3d does not read)")
    pos = attrs.pop("positions").reshape(-1, 3)
    cols = {"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2]}
    for name, arr in attrs.items():
        if arr.size % max(len(pos), 1) or (arr.size and not len(pos)):
            raise DataError(f"point file {path} cannot be read: attribute {name!r} has {arr.size} values for "
                            f"{len(pos)} points")
        arr = arr.reshape(len(pos), -1)
        if arr.shape[1] == 1:
            cols[name] = arr[:, 0]
        else:
            cols.update({f"{name}[{i}]": arr[:, i] for i in range(arr.shape[1])})
    return cols


def _read_npy(path: str, num_features: int | None, size: int) -> np.ndarray:
    """An (N, F) numeric ``.npy`` array, its header checked against the file size before anything is read
    (``np.load`` would allocate what a corrupt shape says, and reads a truncated file as an error of its own)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
            offset = f.tell()
    except Exception as e:  # untrusted bytes: NumPy's header parser raises ValueError, TokenError, EOFError, ...
        raise DataError(f"point file {path} is not a readable .npy file: {type(e).__name__}: {e}") from e
    if dtype.kind not in "fiu" or dtype.fields is not None or len(shape) != 2:
        raise DataError(f"point file {path} holds a {dtype} array of shape {shape}; expected a 2-D numeric array "
                        f"(N points, F features)")
    if num_features is not None and shape[1] != num_features:
        raise DataError(f"point file {path} holds an array of shape {shape}, expected {num_features} features per "
                        f"point (num_features in the info)")
    expected = offset + shape[0] * shape[1] * dtype.itemsize
    if size != expected:
        raise DataError(f"point file {path} has {size} bytes but its header declares a {dtype} array of shape "
                        f"{shape} ({expected} bytes with the header): truncated, or a corrupt header")
    with open(path, "rb") as f:
        f.seek(offset)
        flat = np.fromfile(f, dtype=dtype, count=shape[0] * shape[1])
    return flat.reshape(shape, order="F" if fortran else "C").astype(np.float32, copy=False)


def point_file_features(path: str | os.PathLike) -> list[str]:
    """The columns a ``.pcd`` / ``.ply`` file offers, in the default order of :func:`read_point_file`.

    The order: ``x, y, z``, then ``intensity`` when present, then the other attributes
    sorted by name.
    """
    return _default_order(_point_cloud_columns(str(path)))


def _default_order(names) -> list[str]:
    rest = sorted(n for n in names if n not in ("x", "y", "z", "intensity"))
    return ["x", "y", "z"] + (["intensity"] if "intensity" in names else []) + rest


def read_point_file(path: str | os.PathLike, num_features: int | None = None,
                    features: Sequence[str] | None = None, num_points: int | None = None) -> np.ndarray:
    """Read a point file into an (N, F) float32 array, the reader chosen by the file extension.

    This is the structural reader: it refuses a file whose layout is broken, and returns the rows as
    stored (NaN rows and out-of-range values included; :func:`check_points` applies the value policy,
    docs/dataset_format.md "Bad sensor data").

    - ``.pcd`` / ``.ply`` (:data:`POINT_CLOUD_EXTENSIONS`, any case): open3d's tensor IO,
      which keeps every per-point attribute. The columns are ``features`` in that order
      (names as in :func:`point_file_features`: ``x``, ``y``, ``z``, ``intensity``, ``ring``,
      ...), cut to the first ``num_features`` when given; without ``features``, the
      file's default order :func:`point_file_features`. Values are cast to float32
      (double positions lose precision beyond ~7 digits). The header is checked against
      the body first (open3d pads a truncated file with uninitialised memory). (open3d
      0.20's PLY reader skips properties typed ``char``, ``short``, ``ushort`` or ``uint``
      with a warning; ``uchar``, ``int``, ``float``, ``double`` and the sized names such
      as ``uint16`` are read. A skipped attribute is then reported as missing.)
    - ``.npy``: a 2-D numeric NumPy array (N, F), ``allow_pickle`` never; F must equal
      ``num_features`` when given.
    - anything else (``.bin``, the default): raw float32 little-endian rows of
      ``num_features`` values (required).

    Args:
        num_points: the row count the info records for the file (``lidar.num_points``), checked when given:
            the only way to see a ``.bin`` cut at a row boundary.
    Raises:
        DataError naming the file: missing; a ``.bin`` size that is not a multiple of
        ``num_features * 4``; a PCD / PLY / NPY whose header disagrees with its body, that
        cannot be read, or that lacks a requested attribute (the message lists the attributes
        it has); a row count other than ``num_points``.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"point file {path} does not exist")
    size = os.path.getsize(path)
    low = path.lower()
    if low.endswith(POINT_CLOUD_EXTENSIONS):
        cols = _point_cloud_columns(path)
        names = list(features) if features is not None else _default_order(cols)
        if num_features is not None:
            if len(names) < num_features:
                raise DataError(f"point file {path}: num_features {num_features} but only {len(names)} feature "
                                f"names {names}")
            names = names[:num_features]
        missing = [n for n in names if n not in cols]
        if missing:
            raise DataError(f"point file {path} has no attribute {missing} (requested {names}); it has "
                            f"{list(cols)}")
        n = len(cols["x"])
        _check_count(path, n, num_points)
        return np.stack([cols[c].astype(np.float32, copy=False) for c in names], axis=1).reshape(n, len(names))
    if low.endswith(".npy"):
        pts = _read_npy(path, num_features, size)
        _check_count(path, len(pts), num_points)
        return pts
    if num_features is None:
        raise DataError(f"point file {path}: a raw .bin file needs num_features")
    if size % (num_features * 4) != 0:
        raise DataError(
            f"point file {path} has {size} bytes, not a multiple of num_features * 4 = {num_features * 4} "
            f"(float32 rows of {num_features} features): wrong num_features in the info, or a truncated file"
        )
    _check_count(path, size // (num_features * 4), num_points)  # before reading: the size says it
    return np.fromfile(path, dtype="<f4").reshape(-1, num_features)


def _check_count(path: str, rows: int, num_points: int | None) -> None:
    if num_points is not None and rows != num_points:
        raise DataError(f"point file {path} holds {rows} points but the info records {num_points} (num_points): "
                        f"the file is truncated, or not the one the info was written for")


def _bounds(names: Sequence[str], intensity_range: Sequence[float] | None,
            overrides: Mapping[str, Sequence[float]] | None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per column: the lowest and highest allowed value and where that bound comes from (for the message)."""
    lo, hi, why = [], [], []
    for name in names:
        if overrides and name in overrides:
            a, b = (float(v) for v in overrides[name])
            src = "LoadPoints value_bounds"
        elif name == "intensity" and intensity_range is not None:
            a, b = (float(v) for v in intensity_range)
            src = "the declared metainfo.intensity_range"
        elif name in POINT_VALUE_BOUNDS:
            a, b = POINT_VALUE_BOUNDS[name]
            src = "the sanity bound POINT_VALUE_BOUNDS" + ("; no intensity_range declared" if name == "intensity"
                                                           else "")
        else:
            a, b = -OTHER_VALUE_BOUND, OTHER_VALUE_BOUND
            src = "the sanity bound OTHER_VALUE_BOUND"
        tol = 1e-6 * max(abs(a), abs(b), 1.0)  # float32 rounding of a value stored at the bound
        lo.append(a - tol)
        hi.append(b + tol)
        why.append(f"[{a:g}, {b:g}] ({src})")
    return np.asarray(lo, np.float64), np.asarray(hi, np.float64), why


def check_points(pts: np.ndarray, path: str, names: Sequence[str] | None = None, dims: Sequence[int] | None = None,
                 intensity_range: Sequence[float] | None = None,
                 bounds: Mapping[str, Sequence[float]] | None = None) -> tuple[np.ndarray, int]:
    """Apply the bad-sensor-data policy (docs/dataset_format.md "Bad sensor data") to a cloud as read.

    Returns the ``dims`` columns (all when None) of the rows whose used values are all finite, as a new
    array, and the number of rows dropped for a NaN / inf (a lidar's no-return: normal, counted, not an
    error). ``names`` are the file's column names (``x, y, z`` first; default ``x, y, z, f3, ...``).

    Raises:
        DataError naming ``path``: an empty cloud; no finite point at all; a finite value outside its
        column's bound (``bounds`` by name, else ``intensity_range`` for ``intensity``, else
        :data:`POINT_VALUE_BOUNDS`, else +-:data:`OTHER_VALUE_BOUND`), naming the column, the point,
        the value and the bound.

    Vectorised and cheap: one column-major copy of the used columns (which the pipeline needs anyway), its
    per-column min / max (contiguous reductions), and a row mask only when a min / max is not finite.
    """
    nf = pts.shape[1]
    dims = list(range(nf)) if dims is None else list(dims)
    names = list(names) if names is not None else ["x", "y", "z"] + [f"f{i}" for i in range(3, nf)]
    used = [names[d] for d in dims]
    n = len(pts)
    if n == 0:
        raise DataError(f"point file {path} holds no points: an empty cloud is refused (the converter or the sensor "
                        f"wrote nothing; leave the sample out of the info)")
    # A column-major copy: NumPy's per-column reductions (and row selection) over a row-major (N, F) array with a
    # small F are 10-50x slower than over contiguous columns (measured: 23 ms against 0.4 ms for 300k x 5).
    k = len(dims)
    sub = np.array(pts[:, :k], order="F") if dims == list(range(k)) else np.asfortranarray(pts[:, dims])
    mn, mx = sub.min(axis=0), sub.max(axis=0)  # NaN propagates, inf shows: both finite <=> no bad value
    keep = None
    if not (np.isfinite(mn).all() and np.isfinite(mx).all()):
        keep = np.isfinite(sub[:, 0])
        for c in range(1, k):
            keep &= np.isfinite(sub[:, c])
        if not keep.any():
            raise DataError(f"point file {path}: none of its {n} points is finite (each has a NaN or inf among the "
                            f"columns {used}): a cloud without one valid return is refused")
        kept = np.empty((int(keep.sum()), k), dtype=sub.dtype, order="F")
        for c in range(k):  # column by column: a row mask over a column-major array gathers slowly
            kept[:, c] = sub[:, c][keep]
        sub = kept
        mn, mx = sub.min(axis=0), sub.max(axis=0)
    lo, hi, why = _bounds(used, intensity_range, bounds)
    bad = (mn < lo) | (mx > hi)
    if bad.any():
        c = int(np.argmax(bad))
        out = (sub[:, c] < lo[c]) | (sub[:, c] > hi[c])
        first = int(np.argmax(out))
        row = int(np.flatnonzero(keep)[first]) if keep is not None else first  # the file's row
        raise DataError(f"point file {path}: point {row} has {used[c]} = {float(sub[first, c]):g}, outside "
                        f"{why[c]}; {int(out.sum())} of {n} points are outside: the file is corrupt or misread "
                        f"(wrong num_features, dtype or byte order), or the declared range is wrong")
    return sub, n - len(sub)


_WARNED_DROPS: set[tuple[str, str]] = set()  # (file role, extension) already warned about, in this process


def _warn_drops(what: str, path: str, dropped: int, total: int, results: dict) -> None:
    """One warning per kind of file (role and extension) and process: no-return rows are normal, not news."""
    kind = (what, os.path.splitext(path)[1].lower() or "(no extension)")
    if kind in _WARNED_DROPS:
        return
    _WARNED_DROPS.add(kind)
    logger.warning("LoadPoints: dropped %d of %d points with a NaN / inf value from %s point file %s (%s); such "
                   "rows (a lidar's no-return) are dropped and counted in results['num_nonfinite_points'], and "
                   "this is the only warning for %s %s files", dropped, total, what, path, sample_name(results),
                   *kind)


def _load_cloud(path: str, what: str, results: dict, num_features: int, dims: list[int], names: list[str],
                features: Sequence[str] | None, num_points: Any, count_field: str,
                bounds: Mapping[str, Sequence[float]] | None = None) -> tuple[np.ndarray, int]:
    """Read and check one point file (:func:`read_point_file`, :func:`check_points`): its used columns of the
    finite rows and the rows dropped; every DataError is prefixed by the sample and the file's role."""
    if not os.path.isfile(path):
        raise DataError(f"{sample_name(results)}: {what} point file {path} does not exist")
    if num_points is not None and (not isinstance(num_points, int | np.integer) or isinstance(num_points, bool)):
        raise DataError(f"{sample_name(results)}: {what} point file {path}: {count_field} must be an integer "
                        f"point count, got {num_points!r}")
    try:
        pts = read_point_file(path, num_features, features, None if num_points is None else int(num_points))
        irange = results.get("intensity_range")
        clean, dropped = check_points(pts, path, names, dims, irange, bounds)
    except DataError as e:
        msg = str(e).replace("(num_points)", f"({count_field})")
        raise DataError(f"{sample_name(results)}: {what} {msg}") from e
    if dropped:
        _warn_drops(what, path, dropped, len(pts), results)
    return clean, dropped


@TRANSFORMS.register_module()
class LoadPoints:
    """Read the keyframe point cloud and up to ``max_sweeps`` previous sweeps into one (P, F) array.

    Files are read by :func:`read_point_file`, chosen by extension: ``.bin`` (the
    default) is float32 little-endian N x ``num_features``; ``.npy`` a 2-D array; ``.pcd`` / ``.ply`` go
    through open3d's tensor IO and give the attributes named by the first
    ``num_features`` of ``point_features`` (``x, y, z, intensity, ...``), in that
    order, so both kinds yield the same columns. Each file is in its sensor's frame:
    the keyframe is mapped into the lidar frame with ``lidar_sensor2lidar`` (the
    info's optional ``lidar.sensor2lidar``; identity when absent), a sweep into
    the keyframe lidar frame with its ``sensor2lidar``.

    Bad sensor data follows one policy (docs/dataset_format.md "Bad sensor data", :func:`check_points`):
    a broken file, an empty cloud, a cloud without a finite point, a row count other than the info's
    and a finite value outside its column's bound are errors; rows with a NaN / inf in a used column
    (a lidar's no-return) are dropped and counted, with one log warning per kind of file.

    Args:
        use_dims: the file columns to keep: an int k (the first k) or a list of
            column indices; None keeps all. Must include x, y, z (0, 1, 2) first.
            Only these columns are checked (an unused column may hold anything).
        max_sweeps: how many of the sweeps the sample offers (newest first) to
            load; None loads all of them, 0 the keyframe only.
        time_lag: append a time-lag column: 0 for the keyframe, ``keyframe
            timestamp - sweep timestamp`` (seconds, >= 0) for a sweep.
        normalize_intensity: map the ``intensity`` column from
            ``metainfo.intensity_range`` to [0, 1] (so nuScenes' 0-255 and the
            synthetic data's 0-1 agree).
        remove_close: drop points within this BEV radius (m) of their own sensor
            (roof hits of the ego car); 0 keeps all.
        value_bounds: ``{column name: [lo, hi]}`` replacing the bound of those columns
            (default: ``intensity_range`` for intensity, :data:`POINT_VALUE_BOUNDS`,
            +-:data:`OTHER_VALUE_BOUND`), e.g. ``{"ring": [0, 31]}``.
    Reads (besides the paths and transforms): ``intensity_range``; optionally ``lidar_num_points``
        (the info's ``lidar.num_points``) and each sweep's ``num_points`` (``sweeps[j].num_points``),
        the row counts the info records, checked when present.
    Adds:
        ``points``: (P, F) float32, F = len(use_dims) + time_lag, keyframe first;
        ``point_features``: the F column names (``time_lag`` last);
        ``time_lag_dim``: index of the time-lag column or None;
        ``num_nonfinite_points``: rows dropped for NaN / inf (keyframe and sweeps);
        ``num_points_per_cloud``: (1 + sweeps,) points kept per file.
    Raises:
        DataError naming the sample and file: a missing file, a ``.bin`` size that
        is not a multiple of ``num_features * 4`` bytes, a ``.pcd`` / ``.ply`` / ``.npy`` whose header
        disagrees with its body or that lacks a requested attribute (listing those it has), a row count
        other than the info's, an empty cloud, no finite point, a value outside its bound (naming the
        column, point, value and bound).
    """

    def __init__(self, use_dims: int | Sequence[int] | None = None, max_sweeps: int | None = None,
                 time_lag: bool = True, normalize_intensity: bool = False, remove_close: float = 0.0,
                 value_bounds: Mapping[str, Sequence[float]] | None = None):
        if isinstance(use_dims, int):
            use_dims = list(range(use_dims))
        if use_dims is not None:
            use_dims = [int(d) for d in use_dims]
            if use_dims[:3] != [0, 1, 2]:
                raise ConfigError(f"LoadPoints: use_dims must start with the x, y, z columns 0, 1, 2, got {use_dims}")
        if max_sweeps is not None and max_sweeps < 0:
            raise ConfigError(f"LoadPoints: max_sweeps must be >= 0 or None, got {max_sweeps}")
        bounds = {}
        for name, pair in (value_bounds or {}).items():
            try:
                lo, hi = (float(v) for v in pair)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"LoadPoints: value_bounds[{name!r}] must be [lo, hi], got {pair!r}") from e
            if not lo <= hi:
                raise ConfigError(f"LoadPoints: value_bounds[{name!r}] must have lo <= hi, got {pair!r}")
            bounds[str(name)] = (lo, hi)
        self.use_dims = use_dims
        self.max_sweeps = max_sweeps
        self.time_lag = time_lag
        self.normalize_intensity = normalize_intensity
        self.remove_close = float(remove_close)
        self.value_bounds = bounds

    def _cloud(self, path: str, what: str, results: dict, nf: int, dims: list[int], names: list[str],
               features: Sequence[str] | None, num_points: Any, count_field: str) -> tuple[np.ndarray, int]:
        """The used columns of the file's finite rows (a new array, close points removed) and the rows dropped."""
        pts, dropped = _load_cloud(path, what, results, nf, dims, names, features, num_points, count_field,
                                   self.value_bounds)
        if self.remove_close > 0:
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) >= self.remove_close]
        return pts, dropped

    @staticmethod
    def _transform(pts: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``pts`` (P, F) with its xyz mapped by the 4x4 ``t`` (float64 maths, float32 result)."""
        pts[:, :3] = (pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        return pts

    def __call__(self, results: dict) -> dict:
        nf = int(results["num_features"])
        dims = self.use_dims if self.use_dims is not None else list(range(nf))
        if max(dims) >= nf:
            raise DataError(f"{sample_name(results)}: LoadPoints use_dims {dims} needs column {max(dims)}, but the "
                            f"point files have {nf} features ({results.get('point_features')})")
        file_features = results.get("point_features")
        names = list(file_features or ["x", "y", "z"] + [f"f{i}" for i in range(3, nf)])
        feat_names = [names[d] for d in dims]

        key, dropped = self._cloud(results["lidar_path"], "lidar", results, nf, dims, names, file_features,
                                   results.get("lidar_num_points"), "lidar.num_points")
        sensor2lidar = results.get("lidar_sensor2lidar")
        if sensor2lidar is not None:
            t = np.asarray(sensor2lidar, dtype=np.float64)
            if t.shape != (4, 4):
                raise DataError(f"{sample_name(results)}: lidar_sensor2lidar must be a 4x4 matrix, got shape "
                                f"{t.shape}")
            if not np.array_equal(t, np.eye(4)):
                key = self._transform(key, t)
        clouds, lags = [key], [0.0]
        sweeps = results.get("sweeps", [])
        if self.max_sweeps is not None:
            sweeps = sweeps[: self.max_sweeps]
        for j, sw in enumerate(sweeps):
            pts, d = self._cloud(sw["path"], "sweep", results, nf, dims, names, file_features, sw.get("num_points"),
                                 f"sweeps[{j}].num_points")
            dropped += d
            clouds.append(self._transform(pts, np.asarray(sw["sensor2lidar"], dtype=np.float64)))
            lags.append(float(results["timestamp"]) - float(sw["timestamp"]))
        counts = np.array([len(c) for c in clouds], dtype=np.int64)
        points = np.concatenate(clouds, axis=0).astype(np.float32, copy=False)
        if self.normalize_intensity and "intensity" in feat_names:
            lo, hi = (float(v) for v in results.get("intensity_range", (0.0, 1.0)))
            col = feat_names.index("intensity")
            points[:, col] = (points[:, col] - lo) / (hi - lo)
        if self.time_lag:
            lag = np.repeat(np.asarray(lags, dtype=np.float32), counts)[:, None]
            points = np.concatenate([points, lag], axis=1)
            feat_names = feat_names + ["time_lag"]
        results["points"] = np.ascontiguousarray(points)
        results["point_features"] = feat_names
        results["time_lag_dim"] = len(feat_names) - 1 if self.time_lag else None
        results["intensity_normalized"] = bool(self.normalize_intensity and "intensity" in feat_names)
        results["num_nonfinite_points"] = dropped
        results["num_points_per_cloud"] = counts
        return results


@TRANSFORMS.register_module()
class LoadMapMasks:
    """Read the sample's BEV map raster (``maps/<token>.npz``, key ``masks``) into ``gt_masks_bev``.

    The file holds a uint8 (L, Y, X) 0/1 array in the keyframe lidar frame
    (row index along y, column along x, cell (0, 0) at (x_min, y_min) of the
    info's ``map.range``), layers in ``metainfo.map_layers`` order; it is read
    with ``allow_pickle=False``. The raster is resampled (nearest cell) onto
    the output grid in the CURRENT lidar frame, i.e. through the inverse of
    ``lidar_aug_matrix``, so this step may come before or after the global
    augmentations (which warp an existing ``gt_masks_bev`` themselves).

    Args:
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the dataset): the output
            grid is its ``map_range`` at ``map_resolution``; ``geometry=None`` set explicitly in the step's
            config keeps the file's range and resolution; none handed down and none set: a ConfigError.
        layers: the layers to output, by name, in this order.
    Adds (only when the sample has a map; a sample without one gets no
    ``gt_masks_bev`` at all, never an empty mask):
        ``gt_masks_bev``: (C, Y, X) uint8 0/1, rows along y, columns along x,
        origin at (x_min, y_min); ``map_bev_range`` (4,) and
        ``map_resolution``: its grid.
    """

    def __init__(self, geometry: Geometry | Mapping | str | None = FROM_CONTEXT, layers: Sequence[str] = MAP_LAYERS):
        self.bev_range = self.resolution = None
        if geometry is not None:
            geometry = Geometry.build(geometry, "LoadMapMasks (set geometry=None in the step to keep the file's grid)")
            _ = geometry.map_shape  # validates: a whole number of cells
            self.bev_range = list(geometry.map_range)
            self.resolution = geometry.map_resolution
        self.layers = list(layers)

    def __call__(self, results: dict) -> dict:
        if results.get("map_path") is None:
            return results
        path = results["map_path"]
        if not os.path.isfile(path):
            raise DataError(f"{sample_name(results)}: map file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as npz:
                if "masks" not in npz.files:
                    raise DataError(f"{sample_name(results)}: map file {path} has no 'masks' array "
                                    f"(it has {npz.files})")
                masks = npz["masks"]
        except (OSError, ValueError) as e:
            raise DataError(f"{sample_name(results)}: map file {path} cannot be read: {e}") from e
        src_range = [float(v) for v in results["map_range"]]
        src_res = float(results["map_resolution"])
        file_layers = list(results.get("map_layers") or MAP_LAYERS)
        expect = (len(file_layers), *bev_grid_shape(src_range, src_res))
        if masks.shape != expect:
            raise DataError(f"{sample_name(results)}: map file {path} holds masks of shape {masks.shape}, expected "
                            f"{expect} (layers {file_layers}, range {src_range} at {src_res} m)")
        missing = [n for n in self.layers if n not in file_layers]
        if missing:
            raise DataError(f"{sample_name(results)}: map file {path} lacks the layers {missing} "
                            f"(it has {file_layers})")
        masks = (masks[[file_layers.index(n) for n in self.layers]] != 0).astype(np.uint8)
        dst_range = self.bev_range or src_range
        dst_res = self.resolution or src_res
        aug = np.asarray(results.get("lidar_aug_matrix", np.eye(4)), dtype=np.float64)
        if dst_range == src_range and dst_res == src_res and np.allclose(aug, np.eye(4)):
            out = masks
        else:
            out = warp_bev_raster(masks, aug, src_range, src_res, dst_range, dst_res)
        results["gt_masks_bev"] = np.ascontiguousarray(out)
        results["map_bev_range"] = np.asarray(dst_range, dtype=np.float64)
        results["map_resolution"] = dst_res
        return results
