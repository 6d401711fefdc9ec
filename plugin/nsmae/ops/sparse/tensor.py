"""``SparseTensor``: the features of the active sites of a batched 3D voxel grid.

A sparse tensor holds ``features`` (V, C) of V active sites, their integer
``indices`` (V, 4) in the order ``(b, z, y, x)`` (batch first, then z, y, x:
the spconv order and the nsmae grid convention), the grid's ``spatial_shape``
``(Z, Y, X)`` and the ``batch_size`` B. Densified it is ``(B, C, Z, Y, X)``,
with zeros at the inactive sites.

It also carries ``indice_dict``: the index pairs that the sparse conv layers
built on it (see :mod:`nsmae.ops.sparse.indices`), keyed by ``indice_key``.
Tensors derived from one another by :meth:`SparseTensor.replace_feature` or by a
sparse conv share the same dict, so later layers reuse the pairs of earlier
ones (submanifold layers on the same sites) and an inverse conv finds the pairs
of the strided conv it inverts.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["SparseTensor"]


def _shape3(spatial_shape: Sequence[int], who: str) -> tuple[int, int, int]:
    shape = tuple(int(s) for s in spatial_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"{who}: spatial_shape must be three positive ints (Z, Y, X), got {spatial_shape!r}")
    return shape


class SparseTensor:
    """The active sites of a batched voxel grid and their features.

    Args:
        features: (V, C) float features, one row per active site.
        indices: (V, 4) integer coordinates ``(b, z, y, x)``; int32 or int64,
            stored as int64. Every site must lie inside ``spatial_shape`` and
            ``b < batch_size``; sites must be unique (the first submanifold conv
            checks this, as it sorts the sites anyway).
        spatial_shape: the grid size ``(Z, Y, X)``.
        batch_size: B.
        indice_dict: index pairs already built on these sites (shared, not
            copied); a fresh dict when None.
    """

    def __init__(
        self,
        features: Tensor,
        indices: Tensor,
        spatial_shape: Sequence[int],
        batch_size: int,
        indice_dict: dict | None = None,
    ):
        if not isinstance(features, Tensor):
            raise TypeError(f"SparseTensor: features must be a (V, C) tensor, got {type(features).__name__}")
        if features.dim() != 2:
            raise ValueError(f"SparseTensor: features must be a (V, C) tensor, got {tuple(features.shape)}")
        if not isinstance(indices, Tensor):
            raise TypeError(
                f"SparseTensor: indices must be a (V, 4) integer tensor (b, z, y, x), got {type(indices).__name__}"
            )
        if indices.dim() != 2 or indices.shape[1] != 4:
            raise ValueError(
                f"SparseTensor: indices must be a (V, 4) integer tensor (b, z, y, x), got {tuple(indices.shape)}"
            )
        if indices.dtype.is_floating_point or indices.dtype == torch.bool:
            raise TypeError(f"SparseTensor: indices must be int32 or int64, got {indices.dtype}")
        if indices.shape[0] != features.shape[0]:
            raise ValueError(
                f"SparseTensor: features has {features.shape[0]} rows but indices has {indices.shape[0]}; "
                f"each active site needs one row of each"
            )
        if indices.device != features.device:
            raise ValueError(f"SparseTensor: features on {features.device} but indices on {indices.device}")
        self.features = features
        self.indices = indices if indices.dtype == torch.int64 else indices.long()
        self.spatial_shape = _shape3(spatial_shape, "SparseTensor")
        if int(batch_size) < 1:
            raise ValueError(f"SparseTensor: batch_size must be >= 1, got {batch_size!r}")
        self.batch_size = int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict

    @property
    def num_active(self) -> int:
        """V, the number of active sites."""
        return self.features.shape[0]

    def check_bounds(self) -> None:
        """Raise ValueError unless every site lies in the grid and the batch (one pass over the indices)."""
        if self.indices.numel() == 0:
            return
        lo = self.indices.min(0).values
        hi = self.indices.max(0).values
        limit = (self.batch_size,) + self.spatial_shape
        for axis, name in enumerate("bzyx"):
            if int(lo[axis]) < 0 or int(hi[axis]) >= limit[axis]:
                raise ValueError(
                    f"SparseTensor: {name} coordinates span [{int(lo[axis])}, {int(hi[axis])}] but must lie in "
                    f"[0, {limit[axis] - 1}] (batch_size {self.batch_size}, spatial_shape (Z, Y, X) "
                    f"{self.spatial_shape})"
                )

    def replace_feature(self, features: Tensor) -> SparseTensor:
        """The same sites (and shared index-pair cache) with new ``features`` (V, C')."""
        if features.dim() != 2 or features.shape[0] != self.num_active:
            raise ValueError(
                f"SparseTensor.replace_feature: new features must be ({self.num_active}, C), "
                f"got {tuple(features.shape)}"
            )
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict)

    def dense(self) -> Tensor:
        """The dense grid (B, C, Z, Y, X), zeros at inactive sites; differentiable in the features."""
        z, y, x = self.spatial_shape
        c = self.features.shape[1]
        idx = self.indices
        grid = self.features.new_zeros(self.batch_size, c, z * y * x)
        # Written in place in the (B, C, Z, Y, X) layout: no transposing copy of the whole grid.
        grid[idx[:, 0], :, (idx[:, 1] * y + idx[:, 2]) * x + idx[:, 3]] = self.features
        return grid.view(self.batch_size, c, z, y, x)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(V={self.num_active}, C={self.features.shape[1]}, spatial_shape={self.spatial_shape}, "
            f"batch_size={self.batch_size}, cached_pairs={len(self.indice_dict)})"
        )
