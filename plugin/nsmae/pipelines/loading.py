"""Loading steps: multi-view images, lidar points (with sweeps; ``.bin``, ``.pcd``, ``.ply``) and BEV map masks."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from nsmae.errors import ConfigError, DataError
from nsmae.pipelines.transforms_3d import bev_grid_shape, warp_bev_raster
from nsmae.registry import TRANSFORMS
from nsmae.structures import FROM_CONTEXT, MAP_LAYERS, Geometry

__all__ = [
    "LoadMultiViewImages", "LoadPoints", "LoadMapMasks", "POINT_CLOUD_EXTENSIONS", "point_file_features",
    "read_point_file", "sample_name",
]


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


#: Point file extensions read through open3d's tensor IO (every other extension is raw float32 ``.bin``).
POINT_CLOUD_EXTENSIONS = (".pcd", ".ply")


def _point_cloud_columns(path: str) -> dict[str, np.ndarray]:
    """The per-point columns of a ``.pcd`` / ``.ply`` file, read with ``open3d.t.io.read_point_cloud``.

    ``x``, ``y``, ``z`` come from open3d's ``positions``; every other attribute of one value
    per point (``intensity``, ``ring``, ``time``, ...) is a column under its own name. Wider
    attributes (``colors``, ``normals``) are listed as ``name[0]``, ``name[1]``, ...
    """
    try:
        import open3d as o3d
    except ImportError as e:  # a declared dependency; say so rather than fail obscurely
        raise DataError(f"reading {path} needs open3d (pip install open3d): {e}") from e
    cloud = o3d.t.io.read_point_cloud(str(path))
    attrs = {k: cloud.point[k].numpy() for k in cloud.point}
    if "positions" not in attrs:
        raise DataError(f"point file {path} cannot be read: open3d found no points in it (malformed, or a cloud "
                        f"of 0 points, which open3d does not read)")
    pos = attrs.pop("positions").reshape(-1, 3)
    cols = {"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2]}
    for name, arr in attrs.items():
        arr = arr.reshape(len(pos), -1)
        if arr.shape[1] == 1:
            cols[name] = arr[:, 0]
        else:
            cols.update({f"{name}[{i}]": arr[:, i] for i in range(arr.shape[1])})
    return cols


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
                    features: Sequence[str] | None = None) -> np.ndarray:
    """Read a point file into an (N, F) float32 array, the reader chosen by the file extension.

    - ``.pcd`` / ``.ply`` (:data:`POINT_CLOUD_EXTENSIONS`, any case): open3d's tensor IO,
      which keeps every per-point attribute. The columns are ``features`` in that order
      (names as in :func:`point_file_features`: ``x``, ``y``, ``z``, ``intensity``, ``ring``,
      ...), cut to the first ``num_features`` when given; without ``features``, the
      file's default order :func:`point_file_features`. Values are cast to float32
      (double positions lose precision beyond ~7 digits). NaN points are kept. (open3d
      0.20's PLY reader skips properties typed ``char``, ``short``, ``ushort`` or ``uint``
      with a warning; ``uchar``, ``int``, ``float``, ``double`` and the sized names such
      as ``uint16`` are read. A skipped attribute is then reported as missing.)
    - anything else (``.bin``, the default): raw float32 little-endian rows of
      ``num_features`` values (required).

    Raises:
        DataError naming the file: missing; a ``.bin`` size that is not a multiple of
        ``num_features * 4``; a PCD / PLY that open3d cannot read, or that lacks a requested
        attribute (the message lists the attributes it has).
    """
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"point file {path} does not exist")
    if path.lower().endswith(POINT_CLOUD_EXTENSIONS):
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
        return np.stack([cols[c].astype(np.float32, copy=False) for c in names], axis=1).reshape(n, len(names))
    if num_features is None:
        raise DataError(f"point file {path}: a raw .bin file needs num_features")
    size = os.path.getsize(path)
    if size % (num_features * 4) != 0:
        raise DataError(
            f"point file {path} has {size} bytes, not a multiple of num_features * 4 = {num_features * 4} "
            f"(float32 rows of {num_features} features): wrong num_features in the info, or a truncated file"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, num_features)


def _read_points(path: str, num_features: int, results: dict, what: str,
                 features: Sequence[str] | None = None) -> np.ndarray:
    if not os.path.isfile(path):
        raise DataError(f"{sample_name(results)}: {what} point file {path} does not exist")
    try:
        return read_point_file(path, num_features, features)
    except DataError as e:
        raise DataError(f"{sample_name(results)}: {what} {e}") from e


@TRANSFORMS.register_module()
class LoadPoints:
    """Read the keyframe point cloud and up to ``max_sweeps`` previous sweeps into one (P, F) array.

    Files are read by :func:`read_point_file`, chosen by extension: ``.bin`` (the
    default) is float32 little-endian N x ``num_features``; ``.pcd`` / ``.ply`` go
    through open3d's tensor IO and give the attributes named by the first
    ``num_features`` of ``point_features`` (``x, y, z, intensity, ...``), in that
    order, so both kinds yield the same columns. Each file is in its sensor's frame:
    the keyframe is mapped into the lidar frame with ``lidar_sensor2lidar`` (the
    info's optional ``lidar.sensor2lidar``; identity when absent), a sweep into
    the keyframe lidar frame with its ``sensor2lidar``. Points with any non-finite
    value are dropped and counted, never passed on.

    Args:
        use_dims: the file columns to keep: an int k (the first k) or a list of
            column indices; None keeps all. Must include x, y, z (0, 1, 2) first.
        max_sweeps: how many of the sweeps the sample offers (newest first) to
            load; None loads all of them, 0 the keyframe only.
        time_lag: append a time-lag column: 0 for the keyframe, ``keyframe
            timestamp - sweep timestamp`` (seconds, >= 0) for a sweep.
        normalize_intensity: map the ``intensity`` column from
            ``metainfo.intensity_range`` to [0, 1] (so nuScenes' 0-255 and the
            synthetic data's 0-1 agree).
        remove_close: drop points within this BEV radius (m) of their own sensor
            (roof hits of the ego car); 0 keeps all.
    Adds:
        ``points``: (P, F) float32, F = len(use_dims) + time_lag, keyframe first;
        ``point_features``: the F column names (``time_lag`` last);
        ``time_lag_dim``: index of the time-lag column or None;
        ``num_nonfinite_points``: rows dropped for NaN / inf;
        ``num_points_per_cloud``: (1 + sweeps,) points kept per file.
    Raises:
        DataError naming the sample and file: a missing file, a ``.bin`` size that
        is not a multiple of ``num_features * 4`` bytes, a ``.pcd`` / ``.ply`` that
        lacks a requested attribute (listing those it has).
    """

    def __init__(self, use_dims: int | Sequence[int] | None = None, max_sweeps: int | None = None,
                 time_lag: bool = True, normalize_intensity: bool = False, remove_close: float = 0.0):
        if isinstance(use_dims, int):
            use_dims = list(range(use_dims))
        if use_dims is not None:
            use_dims = [int(d) for d in use_dims]
            if use_dims[:3] != [0, 1, 2]:
                raise ConfigError(f"LoadPoints: use_dims must start with the x, y, z columns 0, 1, 2, got {use_dims}")
        if max_sweeps is not None and max_sweeps < 0:
            raise ConfigError(f"LoadPoints: max_sweeps must be >= 0 or None, got {max_sweeps}")
        self.use_dims = use_dims
        self.max_sweeps = max_sweeps
        self.time_lag = time_lag
        self.normalize_intensity = normalize_intensity
        self.remove_close = float(remove_close)

    def _prepare(self, pts: np.ndarray, dims: list[int]) -> tuple[np.ndarray, int]:
        """The used columns of the finite rows (a new array) and the number of rows dropped."""
        finite = np.isfinite(pts[:, dims]).all(axis=1)
        dropped = int(len(pts) - finite.sum())
        pts = pts[finite][:, dims] if dropped else pts[:, dims]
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
        names = list(file_features or [f"f{i}" for i in range(nf)])
        feat_names = [names[d] for d in dims]

        pts = _read_points(results["lidar_path"], nf, results, "lidar", file_features)
        key, dropped = self._prepare(pts, dims)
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
        for sw in sweeps:
            raw = _read_points(sw["path"], nf, results, "sweep", file_features)
            pts, d = self._prepare(raw, dims)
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
