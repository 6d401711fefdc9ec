"""BEV pooling: sum the features of all points that fall into each cell of a grid (the "splat" of LSS).

Two steps, split so that the first can be cached while the camera rig and the augmentations stay
the same:

1. :func:`bev_cell_index` turns lidar-frame point coordinates into one flat int64 cell index per
   point, into the grid ``(B, Z, Y, X)`` raveled in that order (batch, then z, then y, then x:
   rows along y, columns along x, cell ``(0, 0, 0)`` at ``(x_min, y_min, z_min)``); points outside
   the grid get ``-1``.
2. :func:`bev_pool` sums the feature rows of all points with the same index: one ``index_add_``
   into a ``(num_cells + 1, C)`` buffer whose last row collects the dropped points, so no copy of
   the (large) feature tensor is ever gathered.

Why ``index_add_``: it reads every feature once and writes each cell once, on any device. The
"cumsum trick" of the LSS paper (sort by cell, cumulative sum, difference at cell boundaries) needs
a sort plus a full-length cumulative sum and loses accuracy in float32: the running sum grows to the
total of all points, and a small cell's value is the difference of two large numbers. ``scatter_add_``
needs an index expanded to the feature's full shape (8 bytes per feature value). See
``benchmarks/bench_bev_pool.py`` for the measured comparison.

Gradients are exact: the gradient of a point's features is the gradient of its cell (zero for
dropped points); no gradient flows into the indices (they are integers).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.structures.geometry import grid_cells as _grid_cells

__all__ = ["grid_cells", "bev_cell_index", "bev_pool"]


def grid_cells(bound: Sequence[float], name: str = "bound") -> int:
    """The number of cells of one grid axis ``[min, max, step]`` (the package's one rounding rule,
    :func:`nsmae.structures.grid_cells`: a positive whole number up to 1e-6 relative rounding)."""
    if len(bound) != 3:
        raise ConfigError(f"{name} must be [min, max, step], got {list(bound)!r}")
    return _grid_cells(*bound, what=f"{name} = {list(bound)!r}")


def bev_cell_index(
    points: Tensor,
    xbound: Sequence[float],
    ybound: Sequence[float],
    zbound: Sequence[float],
) -> Tensor:
    """The flat grid cell of every point; -1 for points outside the grid.

    Args:
        points: ``(B, ..., 3)`` float, lidar-frame ``(x, y, z)`` in metres; the first dimension is
            the batch index of the point.
        xbound, ybound, zbound: ``[min, max, step]`` of each grid axis. Cell ``i`` of an axis covers
            ``[min + i step, min + (i + 1) step)``.

    Returns:
        ``(B, ...)`` int64: ``((b * Z + iz) * Y + iy) * X + ix`` into the grid ``(B, Z, Y, X)``
        (rows along y, columns along x, origin at ``(x_min, y_min, z_min)``), or -1.
    """
    if not isinstance(points, Tensor):
        raise TypeError(f"bev_cell_index: points must be a (B, ..., 3) tensor, got {type(points).__name__}")
    if points.dim() < 2 or points.shape[-1] != 3:
        raise ValueError(f"bev_cell_index: points must be a (B, ..., 3) tensor, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"bev_cell_index: points must be floating point, got {points.dtype}")
    sizes = [grid_cells(b, n) for b, n in ((xbound, "xbound"), (ybound, "ybound"), (zbound, "zbound"))]
    nx, ny, nz = sizes
    batch = points.shape[0]
    lows = points.new_tensor([float(xbound[0]), float(ybound[0]), float(zbound[0])])
    steps = points.new_tensor([float(xbound[2]), float(ybound[2]), float(zbound[2])])
    # floor, not truncation toward zero: a point half a cell below min is outside, not in cell 0
    ijk = torch.floor((points - lows) / steps).long()  # (B, ..., 3) as (ix, iy, iz)
    ix, iy, iz = ijk.unbind(-1)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
    b = torch.arange(batch, device=points.device).view(batch, *([1] * (points.dim() - 2)))
    flat = ((b * nz + iz) * ny + iy) * nx + ix
    if batch * nz * ny * nx >= 2**62:  # pragma: no cover - a grid that large cannot be allocated anyway
        raise ValueError(f"bev_cell_index: grid {batch}x{nz}x{ny}x{nx} overflows int64")
    return torch.where(inside, flat, torch.full_like(flat, -1))


def bev_pool(feats: Tensor, index: Tensor, num_cells: int) -> Tensor:
    """Sum the feature rows of all points that share a cell index.

    Args:
        feats: ``(..., C)`` float, one feature row per point (``(B, N, D, H, W, C)`` for an LSS
            frustum; a contiguous tensor is reshaped without a copy).
        index: ``(...)`` int64, the same leading shape: the flat cell of each point, as
            :func:`bev_cell_index` returns it; entries outside ``[0, num_cells)`` are dropped.
        num_cells: the number of cells (``B * Z * Y * X`` for a BEV grid).

    Returns:
        ``(num_cells, C)``: per cell, the sum of its points' features (zero for empty cells), a view
        of a ``(num_cells + 1, C)`` buffer; reshape it to ``(B, Z, Y, X, C)``.
    """
    if not isinstance(feats, Tensor):
        raise TypeError(f"bev_pool: feats must be a (..., C) tensor, got {type(feats).__name__}")
    if feats.dim() < 1:
        raise ValueError(f"bev_pool: feats must be a (..., C) tensor, got {tuple(feats.shape)}")
    if not isinstance(index, Tensor) or index.dtype not in (torch.int64, torch.int32):
        got = index.dtype if isinstance(index, Tensor) else type(index).__name__
        raise TypeError(f"bev_pool: index must be an int64 (or int32) tensor, got {got}")
    if tuple(index.shape) != tuple(feats.shape[:-1]):
        raise ValueError(
            f"bev_pool: index shape {tuple(index.shape)} must equal the leading shape of feats "
            f"{tuple(feats.shape[:-1])} (feats has shape {tuple(feats.shape)})"
        )
    if not isinstance(num_cells, int):
        raise TypeError(f"bev_pool: num_cells must be a positive int, got {num_cells!r}")
    if num_cells < 1:
        raise ValueError(f"bev_pool: num_cells must be a positive int, got {num_cells!r}")
    channels = feats.shape[-1]
    src = feats.reshape(-1, channels)  # (P, C)
    idx = index.reshape(-1).long()  # (P,)
    # Dropped points go to one extra row that is cut off afterwards: cheaper than gathering the kept rows.
    idx = torch.where((idx >= 0) & (idx < num_cells), idx, torch.full_like(idx, num_cells))
    out = src.new_zeros(num_cells + 1, channels)
    out.index_add_(0, idx, src)
    return out[:num_cells]

