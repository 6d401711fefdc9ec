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

How: one stable sort of the points on an integer linear voxel key
``(iz * Y + iy) * X + ix`` (int32 when ``Z * Y * X < 2**31``, which holds for
the paper's 1440 x 1440 x 40 grid, int64 otherwise); run boundaries give the
voxels and each point's rank inside its voxel, a prefix count over the point
indices puts the voxels in first-point order (no second sort), and one
``index_copy_`` writes the zero-padded ``(V, K, F)`` array. Gathers and
scatters use ``index_select`` / ``index_copy_`` (several times faster on the
CPU than advanced indexing). Voxel indices are computed in float64 (not on
Apple ``mps``, which has no float64) so that points on a cell boundary fall in
the same cell as a float64 reference puts them.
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
    dev, feat = points.device, points.shape[1]
    calc = torch.float32 if dev.type == "mps" else torch.float64
    lo = torch.tensor([float(v) for v in point_cloud_range[:3]], dtype=calc, device=dev)
    size = torch.tensor([float(v) for v in voxel_size], dtype=calc, device=dev)
    grid = torch.tensor([nx, ny, nz], device=dev)

    cell = torch.floor((points[:, :3].to(calc) - lo) / size).long()  # (P, 3) x, y, z
    inside = ((cell >= 0) & (cell < grid)).all(dim=1)
    idx = torch.nonzero(inside).squeeze(1)  # original indices of the kept points
    n = idx.numel()
    if n == 0:
        return (points.new_zeros((0, k, feat)), torch.zeros((0, 3), dtype=torch.long, device=dev),
                torch.zeros(0, dtype=torch.long, device=dev))
    cell = cell.index_select(0, idx)
    key = (cell[:, 2] * ny + cell[:, 1]) * nx + cell[:, 0]
    if nz * ny * nx < 2**31:
        key = key.int()  # a narrower sort key sorts faster
    skey, order = torch.sort(key, stable=True)  # stable: a voxel's points stay in input order
    src = idx.index_select(0, order)  # point indices grouped by voxel

    new = torch.ones(n, dtype=torch.bool, device=dev)
    new[1:] = skey[1:] != skey[:-1]
    starts = torch.nonzero(new).squeeze(1)  # (V_all,) first sorted position of each voxel
    run = torch.cumsum(new, 0) - 1  # voxel (in key order) of each sorted point
    rank = torch.arange(n, device=dev) - starts.index_select(0, run)  # position of the point in its voxel
    counts = torch.diff(starts, append=torch.tensor([n], device=dev))

    # First-point order without a second sort: voxel j's first point src[starts[j]] is its smallest
    # index (stable sort), and these indices are distinct, so a prefix count over the point indices ranks them.
    first = src.index_select(0, starts)
    flag = torch.zeros(points.shape[0], dtype=torch.long, device=dev)
    flag.index_fill_(0, first, 1)
    vpos = (torch.cumsum(flag, 0) - 1).index_select(0, first)  # (V_all,) output position of each voxel
    v = starts.numel() if max_voxels is None else min(starts.numel(), int(max_voxels))

    slot = vpos.index_select(0, run)
    sel = torch.nonzero((slot < v) & (rank < k)).squeeze(1)
    dest = slot.index_select(0, sel) * k + rank.index_select(0, sel)
    voxels = points.new_zeros((v * k, feat))
    voxels.index_copy_(0, dest, points.index_select(0, src.index_select(0, sel)))
    voxels = voxels.view(v, k, feat)  # (V, K, F)

    kept = torch.nonzero(vpos < v).squeeze(1)
    vkey = skey.index_select(0, starts.index_select(0, kept)).long()
    zyx = torch.stack([vkey // (ny * nx), (vkey // nx) % ny, vkey % nx], dim=1)  # (V, 3) z, y, x
    out = vpos.index_select(0, kept)
    coords = torch.empty((v, 3), dtype=torch.long, device=dev).index_copy_(0, out, zyx)
    num_points = torch.empty(v, dtype=torch.long, device=dev).index_copy_(
        0, out, counts.index_select(0, kept).clamp(max=k))
    return voxels, coords, num_points


def voxel_mean(voxels: Tensor, num_points: Tensor) -> Tensor:
    """Mean of each voxel's points (the "mean VFE"): (V, K, F), (V,) -> (V, F)."""
    return voxels.sum(dim=1) / num_points.clamp(min=1).to(voxels.dtype).unsqueeze(1)
