"""Reconstruction targets from the UNMASKED lidar points: perspective depth per camera and BEV depth.

Both are computed here, in the data pipeline, into new arrays: nothing they
hold shares memory with ``points`` (or ``voxels``), so whatever a masker later
does to the model's inputs cannot reach the targets (the authors' code lost
its depth targets that way).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from nsmae.errors import ConfigError, DataError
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
        intensity: also ``intensity_per_target`` (N, H', W') and ``intensity_bev_target`` (Y, X) float32: the
            intensity of the point that gives each depth target (the nearest point of a perspective cell, the
            highest point of a BEV column; the first in the sorted order on ties), in [0, 1]: the ``intensity``
            column of ``point_features``, mapped from the dataset's ``intensity_range`` unless ``LoadPoints``
            already normalised it; 0 where the matching depth target is invalid (the same ``*_valid`` masks
            apply). A value outside [0, 1] after that is a :class:`DataError` naming the range.
    """

    def __init__(self, downsample: int = 1, min_depth: float = 0.1, max_depth: float | None = None,
                 geometry: Geometry | Mapping | str | None = FROM_CONTEXT, bev_downsample: int = 1,
                 keyframe_only: bool = False, intensity: bool = False):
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
        self.intensity = bool(intensity)

    def _points(self, results: dict) -> tuple[np.ndarray, np.ndarray | None]:
        pts = results["points"]
        lag = results.get("time_lag_dim")
        if self.keyframe_only and lag is not None:
            pts = pts[pts[:, lag] == 0]
        value = None
        if self.intensity:
            names = list(results.get("point_features") or [])
            if "intensity" not in names:
                raise DataError(f"MakeDepthTargets(intensity=True): the points have no 'intensity' column (their "
                                f"columns: {names}); load it with LoadPoints' use_dims")
            value = pts[:, names.index("intensity")].astype(np.float64)
            lo, hi = (0.0, 1.0) if results.get("intensity_normalized") else \
                (float(v) for v in results.get("intensity_range", (0.0, 1.0)))
            value = ((value - lo) / (hi - lo)).astype(np.float32)
            if len(value) and (float(value.min()) < -1e-6 or float(value.max()) > 1.0 + 1e-6):
                raise DataError(f"MakeDepthTargets: point intensities span [{float(value.min()):g}, "
                                f"{float(value.max()):g}] after mapping the dataset's intensity_range [{lo:g}, "
                                f"{hi:g}] to [0, 1]: the range in the infos' metainfo is wrong for these points")
        return pts[:, :3].astype(np.float64), value  # new arrays: never views of points

    def perspective(self, xyz: np.ndarray, results: dict, value: np.ndarray | None = None):
        """``(depth, valid)`` (N, H', W'), plus the winning points' ``value`` per cell when one is given."""
        shapes = np.asarray(results["img_shape"]).reshape(-1, 2)
        n = len(shapes)
        h, w = (int(v) for v in shapes.max(axis=0)) if n else (0, 0)
        hk, wk = -(-h // self.k), -(-w // self.k)
        depth = np.zeros((n, hk, wk), dtype=np.float32)
        picked = None if value is None else np.zeros_like(depth)
        if n == 0 or len(xyz) == 0:
            return (depth, depth > 0) if value is None else (depth, depth > 0, picked)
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
        if value is None:
            return depth, depth > 0
        picked.reshape(-1)[cell[first]] = value[idx[order][first]]
        return depth, depth > 0, picked

    def bev_depth(self, xyz: np.ndarray, value: np.ndarray | None = None):
        """``(depth, valid)`` (Y, X), plus the value of each column's highest point when ``value`` is given."""
        nz, ny, nx = self.grid
        by, bx = -(-ny // self.bev_k), -(-nx // self.bev_k)
        target = np.zeros((by, bx), dtype=np.float32)
        valid = np.zeros((by, bx), dtype=bool)
        picked = None if value is None else np.zeros_like(target)
        if len(xyz) == 0:
            return (target, valid) if value is None else (target, valid, picked)
        cell = np.floor((xyz - self.range[:3]) / self.voxel_size).astype(np.int64)  # (P, 3) x, y, z
        inside = ((cell >= 0) & (cell < np.array([nx, ny, nz]))).all(axis=1)
        z = xyz[inside, 2]
        cell = cell[inside]
        col = (cell[:, 1] // self.bev_k) * bx + cell[:, 0] // self.bev_k
        top = np.full(by * bx, -1, dtype=np.int64)
        np.maximum.at(top, col, cell[:, 2])  # highest occupied layer per column
        has = top >= 0
        target.reshape(-1)[has] = ((nz - 1 - top[has]) * self.voxel_size[2]).astype(np.float32)
        valid.reshape(-1)[has] = True
        if value is None:
            return target, valid
        order = np.lexsort((-z, col))  # by column, highest point first
        first = np.ones(len(order), dtype=bool)
        first[1:] = col[order][1:] != col[order][:-1]
        picked.reshape(-1)[col[order][first]] = value[inside][order][first]
        return target, valid, picked

    def __call__(self, results: dict) -> dict:
        xyz, value = self._points(results)
        views = []
        if "img_shape" in results and "lidar2img" in results:
            views.append(("per", self.perspective(xyz, results, value)))
        if self.bev:
            views.append(("bev", self.bev_depth(xyz, value)))
        for view, out in views:
            results[f"depth_{view}_target"], results[f"depth_{view}_valid"] = out[0], out[1]
            if value is not None:
                results[f"intensity_{view}_target"], results[f"intensity_{view}_valid"] = out[2], out[1].copy()
        return results
