"""Reconstruction targets from the UNMASKED lidar points: perspective depth per camera and BEV depth.

Both are computed here, in the data pipeline, into new arrays: nothing they
hold shares memory with ``points`` (or ``voxels``), so whatever a masker later
does to the model's inputs cannot reach the targets (the authors' code lost
its depth targets that way).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from nsmae.errors import ConfigError
from nsmae.registry import TRANSFORMS
from nsmae.structures import FROM_CONTEXT, Geometry, project_to_images

__all__ = ["project_to_images", "MakeDepthTargets"]


@TRANSFORMS.register_module()
class MakeDepthTargets:
    """Sparse perspective depth per camera and BEV depth per column, from ``points``.

    Perspective (when the sample has images): every point is projected into
    every camera with :func:`project_to_images` (so it works after any image and
    lidar augmentation); a point with ``min_depth < d (<= max_depth)`` inside
    the image lands in target cell ``(floor((v + 0.5) / k), floor((u + 0.5) / k))``
    of the ``k = downsample`` grid (cell ``(i, j)`` covers pixels
    ``[j k, (j + 1) k)`` x ``[i k, (i + 1) k)``, its centre at pixel
    ``(j k + (k - 1) / 2, i k + (k - 1) / 2)``; H' = ceil(H / k)). Where several
    points land in a cell the NEAREST wins (one lexicographic sort on
    (cell, depth), no loop). ``depth_per_target`` (N, H', W') float32 metres
    (camera z), 0 where ``depth_per_valid`` (N, H', W') bool is False.

    BEV (when a ``geometry`` is given, as the dataset hands it down): the points are
    voxelised on that grid (x, y pooled ``bev_downsample`` times); for every
    (y, x) column with an occupied voxel, ``depth_bev_target`` is the distance
    in metres from the top plane ``z_max`` down to the TOP FACE of the highest
    occupied voxel, ``k_top * vz`` where ``k_top`` counts voxel layers from the
    top (0 = the topmost). This is the depth a BEV ray cast straight down from
    ``z_max`` renders with eq. 4 when sample ``i`` sits at ``i * vz``.
    ``depth_bev_target`` (Y, X) float32 and ``depth_bev_valid`` (Y, X) bool,
    rows along y and columns along x, cell (0, 0) at (x_min, y_min).

    Args:
        downsample: k, the perspective target's stride in pixels of the final image.
        min_depth, max_depth: perspective depth limits in metres (None: no upper limit).
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the dataset): the BEV
            grid. ``geometry=None`` set explicitly in the step's config: no BEV target; none handed down
            and none set: a :class:`ConfigError` (a BEV target is never dropped silently).
        bev_downsample: BEV cells per voxel along x and y.
        keyframe_only: use only keyframe points (time lag 0), not earlier sweeps.
    """

    def __init__(self, downsample: int = 1, min_depth: float = 0.1, max_depth: float | None = None,
                 geometry: Geometry | Mapping | str | None = FROM_CONTEXT, bev_downsample: int = 1,
                 keyframe_only: bool = False):
        if int(downsample) < 1 or int(bev_downsample) < 1:
            raise ConfigError(f"MakeDepthTargets: downsample and bev_downsample must be >= 1, got {downsample}, "
                              f"{bev_downsample}")
        self.k = int(downsample)
        self.min_depth = float(min_depth)
        self.max_depth = None if max_depth is None else float(max_depth)
        self.bev = geometry is not None
        if self.bev:
            geometry = Geometry.build(geometry, "MakeDepthTargets (set geometry=None in the step for perspective "
                                                "targets only)")
            geometry.bev_shape(bev_downsample)  # the BEV stride must divide the grid
            self.grid = geometry.voxel_shape  # (Z, Y, X)
            self.range = np.asarray(geometry.point_cloud_range, dtype=np.float64)
            self.voxel_size = np.asarray(geometry.voxel_size, dtype=np.float64)
        self.bev_k = int(bev_downsample)
        self.keyframe_only = keyframe_only

    def _points(self, results: dict) -> np.ndarray:
        pts = results["points"]
        lag = results.get("time_lag_dim")
        if self.keyframe_only and lag is not None:
            pts = pts[pts[:, lag] == 0]
        return pts[:, :3].astype(np.float64)  # a new array: never a view of points

    def perspective(self, xyz: np.ndarray, results: dict) -> tuple[np.ndarray, np.ndarray]:
        shapes = np.asarray(results["img_shape"]).reshape(-1, 2)
        n = len(shapes)
        h, w = (int(v) for v in shapes.max(axis=0)) if n else (0, 0)
        hk, wk = -(-h // self.k), -(-w // self.k)
        depth = np.zeros((n, hk, wk), dtype=np.float32)
        if n == 0 or len(xyz) == 0:
            return depth, depth > 0
        a = results.get("img_aug_matrix")
        uvd = project_to_images(xyz, results["lidar2img"], a, results.get("lidar_aug_matrix"))  # (N, P, 3)
        u, v, d = uvd[..., 0], uvd[..., 1], uvd[..., 2]
        hh, ww = shapes[:, :1].astype(np.float64), shapes[:, 1:].astype(np.float64)  # (N, 1)
        ok = (d > self.min_depth) & (u >= -0.5) & (u < ww - 0.5) & (v >= -0.5) & (v < hh - 0.5)
        if self.max_depth is not None:
            ok &= d <= self.max_depth
        cam, idx = np.nonzero(ok)
        row = np.floor((v[cam, idx] + 0.5) / self.k).astype(np.int64)
        col = np.floor((u[cam, idx] + 0.5) / self.k).astype(np.int64)
        cell = (cam * hk + row) * wk + col
        dist = d[cam, idx]
        order = np.lexsort((dist, cell))  # by cell, nearest first
        cell, dist = cell[order], dist[order]
        first = np.ones(len(cell), dtype=bool)
        first[1:] = cell[1:] != cell[:-1]
        flat = depth.reshape(-1)  # (N * H' * W',) view
        flat[cell[first]] = dist[first]
        return depth, depth > 0

    def bev_depth(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nz, ny, nx = self.grid
        by, bx = -(-ny // self.bev_k), -(-nx // self.bev_k)
        target = np.zeros((by, bx), dtype=np.float32)
        valid = np.zeros((by, bx), dtype=bool)
        if len(xyz) == 0:
            return target, valid
        cell = np.floor((xyz - self.range[:3]) / self.voxel_size).astype(np.int64)  # (P, 3) x, y, z
        inside = ((cell >= 0) & (cell < np.array([nx, ny, nz]))).all(axis=1)
        cell = cell[inside]
        col = (cell[:, 1] // self.bev_k) * bx + cell[:, 0] // self.bev_k
        top = np.full(by * bx, -1, dtype=np.int64)
        np.maximum.at(top, col, cell[:, 2])  # highest occupied layer per column
        has = top >= 0
        target.reshape(-1)[has] = ((nz - 1 - top[has]) * self.voxel_size[2]).astype(np.float32)
        valid.reshape(-1)[has] = True
        return target, valid

    def __call__(self, results: dict) -> dict:
        xyz = self._points(results)
        if "img_shape" in results and "lidar2img" in results:
            results["depth_per_target"], results["depth_per_valid"] = self.perspective(xyz, results)
        if self.bev:
            results["depth_bev_target"], results["depth_bev_valid"] = self.bev_depth(xyz)
        return results
