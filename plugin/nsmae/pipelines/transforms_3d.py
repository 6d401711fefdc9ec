"""3D steps: range / name filters, global rotation-scale-translation and flips, voxelisation.

Every global augmentation is one 4x4 matrix ``T`` of the lidar frame (a
rotation about z, a uniform scale, a translation, or a flip of x or y). It is
applied at once and consistently to

- ``points`` (x, y, z columns),
- ``gt_bboxes_3d`` (centre ``T c``; heading ``atan2`` of ``T h`` for the heading
  vector ``h = (cos yaw, sin yaw)``; sizes times the scale; velocity ``T v``),
- ``gt_masks_bev`` (the raster resampled, nearest cell, on its own grid:
  ``R'(p) = R(T^-1 p)``),

and composed into ``lidar_aug_matrix = T @ lidar_aug_matrix``. The camera
matrices (``cam2lidar``, ``lidar2cam``, ``lidar2img``) are NOT changed:
geometry code maps an augmented point ``p`` to the image as
``img_aug_matrix @ lidar2img @ inv(lidar_aug_matrix) @ p``.

Randomness comes from NumPy's global generator, which the runner seeds per
worker, rank and epoch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from nsmae.errors import ConfigError, DataError
from nsmae.ops.voxelize import voxelize
from nsmae.registry import TRANSFORMS
from nsmae.structures import Geometry, grid_cells, transform_boxes, transform_points

__all__ = [
    "BOX_KEYS",
    "filter_boxes",
    "transform_points",
    "transform_boxes",
    "bev_grid_shape",
    "warp_bev_raster",
    "apply_lidar_transform",
    "PointsRangeFilter",
    "ObjectRangeFilter",
    "ObjectNameFilter",
    "GlobalRotScaleTrans",
    "RandomFlip3D",
    "Voxelize",
]

#: Per-box keys of a sample; every box filter keeps their rows in step.
BOX_KEYS = ("gt_bboxes_3d", "gt_labels_3d", "gt_names", "gt_attrs", "gt_num_lidar_pts", "gt_instance_ids")
# Keys computed from the final geometry: an augmentation after them would make them stale.
_DERIVED = ("depth_per_target", "depth_bev_target", "voxels")


def filter_boxes(results: dict, keep: np.ndarray) -> None:
    """Keep the rows ``keep`` (bool or index array) of every per-box key present."""
    for k in BOX_KEYS:
        if k in results:
            results[k] = results[k][keep]


def bev_grid_shape(bev_range: Sequence[float], resolution: float) -> tuple[int, int]:
    """``(Y, X)`` cells of ``[x_min, y_min, x_max, y_max]`` at ``resolution`` metres (whole cells:
    :func:`nsmae.structures.grid_cells`)."""
    x0, y0, x1, y1 = (float(v) for v in bev_range)
    return grid_cells(y0, y1, resolution, "BEV grid y"), grid_cells(x0, x1, resolution, "BEV grid x")


def warp_bev_raster(raster: np.ndarray, t: np.ndarray, src_range: Sequence[float], src_res: float,
                    dst_range: Sequence[float] | None = None, dst_res: float | None = None) -> np.ndarray:
    """Resample a BEV raster (C, Y, X) into the frame ``p' = T p`` (nearest cell, 0 outside).

    Grids are ``[x_min, y_min, x_max, y_max]`` at a resolution (rows along y,
    columns along x, origin at (x_min, y_min)); the destination defaults to the
    source grid. Output cell centre ``p'`` takes the source cell holding
    ``T^-1 p'`` (only the BEV part of ``T``, rows / columns x and y, is used).
    """
    dst_range = src_range if dst_range is None else dst_range
    dst_res = src_res if dst_res is None else dst_res
    sy, sx = bev_grid_shape(src_range, src_res)
    dy, dx = bev_grid_shape(dst_range, dst_res)
    t = np.asarray(t, dtype=np.float64)
    a = np.eye(3)
    a[:2, :2], a[:2, 2] = t[:2, :2], t[:2, 3]
    inv = np.linalg.inv(a)
    xs = dst_range[0] + (np.arange(dx) + 0.5) * dst_res
    ys = dst_range[1] + (np.arange(dy) + 0.5) * dst_res
    gx, gy = np.meshgrid(xs, ys)  # (Y, X) each
    px = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
    py = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
    ix = np.floor((px - src_range[0]) / src_res).astype(np.int64)
    iy = np.floor((py - src_range[1]) / src_res).astype(np.int64)
    inside = (ix >= 0) & (ix < sx) & (iy >= 0) & (iy < sy)
    out = raster[:, np.clip(iy, 0, sy - 1), np.clip(ix, 0, sx - 1)]  # (C, Y, X)
    return np.where(inside[None], out, np.zeros((), raster.dtype))


def _check_not_derived(results: dict, step: str) -> None:
    done = [k for k in _DERIVED if k in results]
    if done:
        raise ConfigError(f"{step} runs after a step that computed {done} from the geometry; put it before "
                          f"MakeDepthTargets and Voxelize in the pipeline")


def apply_lidar_transform(results: dict, t: np.ndarray) -> dict:
    """Apply a 4x4 lidar-frame augmentation to points, boxes and map masks; compose it into ``lidar_aug_matrix``."""
    t = np.asarray(t, dtype=np.float64)
    if "points" in results and len(results["points"]):
        pts = results["points"].copy()  # never modify an array another key may share
        pts[:, :3] = transform_points(pts[:, :3], t)
        results["points"] = pts
    if "gt_bboxes_3d" in results and len(results["gt_bboxes_3d"]):
        results["gt_bboxes_3d"] = transform_boxes(results["gt_bboxes_3d"], t)
    if "gt_masks_bev" in results:
        results["gt_masks_bev"] = warp_bev_raster(results["gt_masks_bev"], t, results["map_bev_range"],
                                                  results["map_resolution"])
    prev = np.asarray(results.get("lidar_aug_matrix", np.eye(4)), dtype=np.float64)
    results["lidar_aug_matrix"] = (t @ prev).astype(np.float32)
    return results


def _range6(geometry: Geometry | Mapping | None, who: str) -> np.ndarray:
    return np.asarray(Geometry.build(geometry, who).point_cloud_range, dtype=np.float64)


@TRANSFORMS.register_module()
class PointsRangeFilter:
    """Keep the points with ``min <= (x, y, z) < max`` of the geometry's ``point_cloud_range``.

    ``geometry`` is the config's :class:`~nsmae.structures.Geometry`, handed down by the dataset."""

    def __init__(self, geometry: Geometry | Mapping | None = None):
        self.range = _range6(geometry, "PointsRangeFilter")

    def __call__(self, results: dict) -> dict:
        pts = results["points"]
        xyz = pts[:, :3]
        keep = ((xyz >= self.range[:3]) & (xyz < self.range[3:])).all(axis=1)
        results["points"] = pts[keep]
        return results


@TRANSFORMS.register_module()
class ObjectRangeFilter:
    """Keep the boxes whose BEV centre lies in ``[x_min, x_max) x [y_min, y_max)`` of the geometry's range.

    ``geometry`` is the config's :class:`~nsmae.structures.Geometry`, handed down by the dataset."""

    def __init__(self, geometry: Geometry | Mapping | None = None):
        self.range = _range6(geometry, "ObjectRangeFilter")

    def __call__(self, results: dict) -> dict:
        if "gt_bboxes_3d" not in results:
            return results
        c = results["gt_bboxes_3d"][:, :2]
        keep = ((c >= self.range[:2]) & (c < self.range[3:5])).all(axis=1)
        filter_boxes(results, keep)
        return results


@TRANSFORMS.register_module()
class ObjectNameFilter:
    """Keep the boxes whose class name is in ``classes`` (labels keep their dataset indices)."""

    def __init__(self, classes: Sequence[str]):
        self.classes = list(classes)

    def __call__(self, results: dict) -> dict:
        if "gt_bboxes_3d" not in results:
            return results
        names = results["gt_names"]
        keep = np.isin(names, self.classes) if len(names) else np.zeros(0, bool)
        filter_boxes(results, keep)
        return results


@TRANSFORMS.register_module()
class GlobalRotScaleTrans:
    """Random rotation about z, uniform scaling and translation of the whole scene (mmdetection3d's semantics).

    ``T = Trans(t) @ Scale(s) @ Rz(a)`` with ``a ~ U(rot_range)`` (radians,
    counter-clockwise), ``s ~ U(scale_ratio_range)``, ``t ~ N(0, translation_std)``
    per axis. See the module docstring for what it changes and records.
    """

    def __init__(self, rot_range: Sequence[float] = (-0.78539816, 0.78539816),
                 scale_ratio_range: Sequence[float] = (0.95, 1.05), translation_std: Sequence[float] = (0.0, 0.0, 0.0)):
        if len(rot_range) != 2 or len(scale_ratio_range) != 2 or len(translation_std) != 3:
            raise ConfigError("GlobalRotScaleTrans: rot_range and scale_ratio_range take [lo, hi], translation_std "
                              f"[sx, sy, sz]; got {rot_range}, {scale_ratio_range}, {translation_std}")
        if not 0 < scale_ratio_range[0] <= scale_ratio_range[1]:
            raise ConfigError(f"GlobalRotScaleTrans: scale_ratio_range must be 0 < lo <= hi, got {scale_ratio_range}")
        self.rot_range = [float(v) for v in rot_range]
        self.scale_ratio_range = [float(v) for v in scale_ratio_range]
        self.translation_std = [float(v) for v in translation_std]

    @staticmethod
    def matrix(angle: float, scale: float, translation: Sequence[float]) -> np.ndarray:
        """The 4x4 ``Trans @ Scale @ Rz(angle)``."""
        c, s = math.cos(angle), math.sin(angle)
        t = np.eye(4)
        t[:3, :3] = scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        t[:3, 3] = translation
        return t

    def __call__(self, results: dict) -> dict:
        _check_not_derived(results, "GlobalRotScaleTrans")
        angle = np.random.uniform(*self.rot_range)
        scale = np.random.uniform(*self.scale_ratio_range)
        trans = np.random.normal(0.0, 1.0, 3) * np.asarray(self.translation_std)
        return apply_lidar_transform(results, self.matrix(angle, scale, trans))


@TRANSFORMS.register_module()
class RandomFlip3D:
    """Random BEV flips: horizontal (``y -> -y``) and vertical (``x -> -x``), each with its probability.

    Boxes: a horizontal flip maps yaw to ``-yaw``, a vertical one to
    ``pi - yaw``; velocities flip with the axis. Records the flip in
    ``lidar_aug_matrix`` (see the module docstring).
    """

    def __init__(self, flip_ratio_bev_horizontal: float = 0.5, flip_ratio_bev_vertical: float = 0.5):
        for v in (flip_ratio_bev_horizontal, flip_ratio_bev_vertical):
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"RandomFlip3D: flip ratios must be in [0, 1], got {v}")
        self.p_h = float(flip_ratio_bev_horizontal)
        self.p_v = float(flip_ratio_bev_vertical)

    def __call__(self, results: dict) -> dict:
        _check_not_derived(results, "RandomFlip3D")
        flip_h = np.random.rand() < self.p_h
        flip_v = np.random.rand() < self.p_v
        t = np.diag([-1.0 if flip_v else 1.0, -1.0 if flip_h else 1.0, 1.0, 1.0])
        results["flip_bev"] = (bool(flip_h), bool(flip_v))
        if flip_h or flip_v:
            apply_lidar_transform(results, t)
        else:
            results.setdefault("lidar_aug_matrix", np.eye(4, dtype=np.float32))
        return results


@TRANSFORMS.register_module()
class Voxelize:
    """Hard-voxelise ``points`` with :func:`nsmae.ops.voxelize.voxelize`.

    Args:
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the dataset): the grid.
        max_num_points: K, points kept per voxel.
        max_voxels: voxels kept (first-point order); None keeps all.
    Adds (torch tensors): ``voxels`` (V, K, F) zero padded, ``voxel_coords``
    (V, 3) int64 ``(z, y, x)`` (the collate function prepends the batch index),
    ``num_points`` (V,) int64.
    """

    def __init__(self, geometry: Geometry | Mapping | None = None, max_num_points: int = 10,
                 max_voxels: int | None = None):
        geometry = Geometry.build(geometry, "Voxelize")
        self.range = list(geometry.point_cloud_range)
        self.voxel_size = list(geometry.voxel_size)
        self.max_num_points = int(max_num_points)
        self.max_voxels = max_voxels

    def __call__(self, results: dict) -> dict:
        pts = results["points"]
        if pts.ndim != 2:
            raise DataError(f"Voxelize: points must be (P, F), got shape {pts.shape}")
        voxels, coords, num = voxelize(torch.from_numpy(np.ascontiguousarray(pts)), self.voxel_size, self.range,
                                       self.max_num_points, self.max_voxels)
        results["voxels"], results["voxel_coords"], results["num_points"] = voxels, coords, num
        return results
