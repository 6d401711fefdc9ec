"""Hard voxelisation of point clouds in plain PyTorch (no compiled kernel).

A point ``(x, y, z, ...)`` falls in voxel ``(iz, iy, ix)`` with
``ix = floor((x - x_min) / vx)`` (likewise y, z) on the grid of
``point_cloud_range = [x_min, y_min, z_min, x_max, y_max, z_max]`` and
``voxel_size = [vx, vy, vz]``; the grid has ``X = (x_max - x_min) / vx``
cells along x (likewise Y, Z), which must be a whole number (:class:`nsmae.structures.Geometry`).
Points outside ``[min, max)`` on any axis are dropped. Coordinates are returned as ``(z, y, x)`` (the spconv order of
docs/conventions.md, "Grids"; the collate function prepends the batch index).

Order, so that the result is deterministic and matches mmdetection3d's hard
voxelisation: voxels come in the order of their FIRST point in the input, and
the points of a voxel in input order. ``max_points_per_voxel`` keeps the first
K points of each voxel; ``max_voxels`` keeps the first ``max_voxels`` voxels
in that order (mmdetection3d does the same; the dropped voxels are the ones
whose first point appears last in the sweep).

How (about 1.5x faster than spconv's ``PointToVoxel`` on one CPU thread for a 120k-point sweep):
the cell indices are computed axis-major, (3, P), so that every elementwise op runs along the points;
points outside the grid (NaN and inf included) get a sentinel key behind every cell, so no compaction
is needed before ONE stable sort of an integer linear voxel key ``(iz * Y + iy) * X + ix`` (int32 when
the grid allows, which holds for the paper's 1440 x 1440 x 40 grid, int64 otherwise).
``unique_consecutive`` gives the points per voxel; tagging each voxel's first point (its smallest
input index: the sort is stable) and reading the tags back in input order puts the voxels in
first-point order without a second sort. Each voxel's first point is then written as row 0 of the
zero-padded ``(V, K, F)`` array by one dense strided copy, and only the second to K-th points of the
voxels that have them (few in a lidar sweep) go through one ``index_copy_``, at positions built as
cumulative sums (no ``repeat_interleave``). Voxel indices are computed in float64 (not on Apple
``mps``, which has no float64) so that points on a cell boundary fall in the same cell as a float64
reference puts them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.structures.geometry import Geometry

__all__ = ["voxel_grid_shape", "voxelize", "voxel_mean"]


def voxel_grid_shape(point_cloud_range: Sequence[float], voxel_size: Sequence[float]) -> tuple[int, int, int]:
    """The grid size ``(Z, Y, X)`` of ``point_cloud_range`` at ``voxel_size`` (each extent a whole number of
    voxels: :class:`nsmae.structures.Geometry`'s one rounding rule)."""
    if len(point_cloud_range) != 6 or len(voxel_size) != 3:
        raise ConfigError(
            f"voxelize: point_cloud_range must have 6 numbers [x_min, y_min, z_min, x_max, y_max, z_max] and "
            f"voxel_size 3 [vx, vy, vz], got {list(point_cloud_range)} and {list(voxel_size)}"
        )
    return Geometry(point_cloud_range, voxel_size).voxel_shape


def voxelize(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points_per_voxel: int,
    max_voxels: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Group points into voxels (hard voxelisation).

    Args:
        points: (P, F) float tensor; columns x, y, z (metres, lidar frame) then any features.
        voxel_size: [vx, vy, vz] in metres.
        point_cloud_range: [x_min, y_min, z_min, x_max, y_max, z_max] in metres.
        max_points_per_voxel: K, the most points kept per voxel (first K in input order).
        max_voxels: the most voxels kept (first in first-point order); None keeps all.
    Returns:
        ``voxels`` (V, K, F) of ``points.dtype``, zero padded beyond each voxel's points;
        ``coords`` (V, 3) int64 voxel indices ``(z, y, x)``;
        ``num_points`` (V,) int64 points kept per voxel (1..K).
        ``voxels.sum(1) / num_points[:, None]`` is the mean-VFE feature (see :func:`voxel_mean`).
    """
    if not isinstance(points, Tensor):
        raise TypeError(f"voxelize: points must be a (P, F >= 3) tensor, got {type(points).__name__}")
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"voxelize: points must be a (P, F >= 3) tensor, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"voxelize: points must be a float tensor, got {points.dtype}")
    k = int(max_points_per_voxel)
    if k < 1 or (max_voxels is not None and int(max_voxels) < 1):
        raise ConfigError(f"voxelize: max_points_per_voxel and max_voxels must be >= 1, got {k} and {max_voxels}")
    nz, ny, nx = voxel_grid_shape(point_cloud_range, voxel_size)
    dev, feat, num = points.device, points.shape[1], points.shape[0]
    calc = torch.float32 if dev.type == "mps" else torch.float64
    long = torch.long
    empty = (points.new_zeros((0, k, feat)), torch.zeros((0, 3), dtype=long, device=dev),
             torch.zeros(0, dtype=long, device=dev))
    if num == 0:
        return empty
    cells = nz * ny * nx
    # A narrower sort key sorts faster (int32 holds every key below, the clamped outside cells included).
    key_dtype = torch.int32 if (nz + 1) * (ny + 1) * (nx + 1) < 2**31 else long
    lo = torch.tensor([float(v) for v in point_cloud_range[:3]], dtype=calc, device=dev).unsqueeze(1)
    size = torch.tensor([float(v) for v in voxel_size], dtype=calc, device=dev).unsqueeze(1)

    # Cell indices, axis-major (3, P) so that every elementwise op runs along the points. The same float ops
    # as the reference, (p - min) / size floored; then NaN and every value outside the grid are clamped to
    # -1 or the grid size, so that the integer conversion is defined and such points stay outside.
    grid = torch.tensor([[nx], [ny], [nz]], dtype=calc, device=dev)
    cell = points[:, :3].t().to(calc, memory_format=torch.contiguous_format, copy=True)
    cell.sub_(lo).div_(size).floor_().nan_to_num_(nan=-1.0).clamp_(torch.full_like(grid, -1), grid)
    icell = cell.to(key_dtype)  # (3, P) ix, iy, iz
    # Inside iff 0 <= i < n on every axis, i.e. no sign bit in i | (n - 1 - i).
    bits = torch.sub(icell.new_tensor([[nx - 1], [ny - 1], [nz - 1]]), icell).bitwise_or_(icell)
    inside = bits[0].bitwise_or_(bits[1]).bitwise_or_(bits[2]) >= 0
    key = torch.add(icell[0], torch.add(icell[1], icell[2], alpha=ny), alpha=nx)  # (iz * Y + iy) * X + ix
    key = torch.where(inside, key, cells)  # outside points sort last, behind every voxel
    skey, order = torch.sort(key, stable=True)  # stable: a voxel's points stay in input order
    n = int(torch.searchsorted(skey, skey.new_tensor([cells])))  # points inside
    if n == 0:
        return empty
    skey, order = skey[:n], order[:n]
    counts = torch.unique_consecutive(skey, return_counts=True)[1]  # (V_all,) points per voxel, key order
    starts = torch.cumsum(counts, 0).sub_(counts)  # first sorted position of each voxel
    num_all = counts.numel()

    # First-point order without a second sort: voxel j's first point order[starts[j]] is its smallest input
    # index (stable sort); tagging those indices and reading them back in input order sorts the voxels.
    tag = torch.full((num,), -1, dtype=long, device=dev)
    tag.scatter_(0, order.index_select(0, starts), torch.arange(num_all, device=dev))
    first = torch.nonzero(tag >= 0).squeeze(1)  # (V_all,) first point of each voxel, in output order
    v = num_all if max_voxels is None else min(num_all, int(max_voxels))
    first = first[:v]
    perm = tag.index_select(0, first)  # (V,) key-order voxel of each output voxel
    num_points = counts.index_select(0, perm).clamp_(max=k)  # (V,)

    # Every voxel's first point is its row 0: one dense (strided) copy. Points 2..K of the voxels that have
    # them (few in a lidar sweep) are listed in output order, voxel by voxel: sorted position starts + r
    # and flat output row j * K + r, 1 <= r < num_points[j]; both are ramps inside a voxel.
    voxels = points.new_zeros((v, k, feat))
    voxels[:, 0] = points.index_select(0, first)
    multi = torch.nonzero(num_points > 1).squeeze(1)
    if multi.numel():
        extra = num_points.index_select(0, multi) - 1
        offsets = torch.cumsum(extra, 0).sub_(extra)  # exclusive
        total = int(offsets[-1] + extra[-1])
        pos = _ramps(starts.index_select(0, perm.index_select(0, multi)) + 1, extra, offsets, total)
        dest = _ramps(multi * k + 1, extra, offsets, total)
        voxels.view(v * k, feat).index_copy_(0, dest, points.index_select(0, order.index_select(0, pos)))

    coords = torch.empty((v, 3), dtype=long, device=dev)  # z, y, x of each voxel's first point
    for col, axis in enumerate((2, 1, 0)):
        coords[:, col] = icell[axis].index_select(0, first)
    return voxels, coords, num_points


def _ramps(begin: Tensor, length: Tensor, offsets: Tensor, total: int) -> Tensor:
    """Concatenated ramps ``begin[j], begin[j] + 1, ..., begin[j] + length[j] - 1`` (lengths >= 1; ``offsets``
    the exclusive cumsum of ``length``, ``total`` its sum): a cumulative sum of ones with the jump between
    consecutive ramps written at each ramp's offset (no repeat_interleave, no per-element gathers)."""
    jump = begin.clone()
    jump[1:].sub_(begin[:-1] + length[:-1] - 1)
    return torch.ones(total, dtype=begin.dtype, device=begin.device).scatter_(0, offsets, jump).cumsum_(0)


def voxel_mean(voxels: Tensor, num_points: Tensor) -> Tensor:
    """Mean of each voxel's points (the "mean VFE"): (V, K, F), (V,) -> (V, F)."""
    return voxels.sum(dim=1) / num_points.clamp(min=1).to(voxels.dtype).unsqueeze(1)
