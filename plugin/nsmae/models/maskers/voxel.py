"""Lidar masking: random and range-aware (Voxel-MAE) voxel dropping, and depth-point dropping.

Voxel inputs follow the spconv / mmdetection3d layout the voxelisation produces:
``voxels`` (V, K, F) points per non-empty voxel (zero-padded), ``num_points``
(V,) valid points per voxel, ``coords`` (V, 4) integer ``(b, z, y, x)`` voxel
indices (batch first, docs/conventions.md, "Grids"). The kept voxels are returned in their input
order (new tensors), with the (V,) mask of the INPUT voxels (True = dropped).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.models.maskers.base import BaseMasker, check_ratio, exact_count_mask, num_to_mask
from nsmae.registry import MODELS
from nsmae.structures import Geometry

__all__ = ["VoxelMasker", "RangeAwareVoxelMasker", "DepthPointMasker", "VoxelMaskResult", "DepthMaskResult"]


class VoxelMaskResult(NamedTuple):
    """Output of the voxel maskers.

    Attributes:
        voxels: (V', K, F) the kept voxels.
        coords: (V', 4) their ``(b, z, y, x)`` indices.
        num_points: (V',) their point counts.
        mask: (V,) bool over the INPUT voxels, True = masked out (dropped).
    """

    voxels: Tensor
    coords: Tensor
    num_points: Tensor
    mask: Tensor


class DepthMaskResult(NamedTuple):
    """Output of :class:`DepthPointMasker`.

    Attributes:
        depth: (B, N, C, H, W) copy of the sparse depth input with the masked points zeroed.
        mask: (B, N, H, W) bool, True = a depth point that was masked out (False where
            there was no point, or it was kept).
    """

    depth: Tensor
    mask: Tensor


def _check_voxels(name: str, voxels: Tensor, num_points: Tensor, coords: Tensor) -> None:
    if voxels.dim() != 3:
        raise ValueError(f"{name}: voxels must be (V, K, F), got shape {tuple(voxels.shape)}")
    num = voxels.shape[0]
    if coords.dim() != 2 or coords.shape != (num, 4):
        raise ValueError(f"{name}: coords must be (V, 4) = ({num}, 4) integer (b, z, y, x), got {tuple(coords.shape)}")
    if num_points.shape != (num,):
        raise ValueError(f"{name}: num_points must be (V,) = ({num},), got {tuple(num_points.shape)}")
    if coords.is_floating_point():
        raise TypeError(f"{name}: coords must be an integer tensor (b, z, y, x), got {coords.dtype}")


def _batch_size(name: str, coords: Tensor, batch_size: int | None) -> int:
    found = int(coords[:, 0].max().item()) + 1 if coords.shape[0] else 0
    if coords.shape[0] and int(coords[:, 0].min().item()) < 0:
        raise ValueError(f"{name}: coords[:, 0] (the batch index) has negative values")
    if batch_size is None:
        return max(found, 1)
    if found > batch_size:
        raise ValueError(f"{name}: coords[:, 0] has batch index {found - 1} but batch_size={batch_size}")
    return batch_size


@MODELS.register_module()
class VoxelMasker(BaseMasker):
    """Drop a random ``ratio`` of the non-empty voxels of each sample (the paper: 0.9, single sweep).

    Exactly ``round(ratio * n_b)`` of the ``n_b`` voxels of sample b are dropped.

    Args:
        ratio: fraction of non-empty voxels masked out.
    """

    def _group_and_counts(self, coords: Tensor, batch_size: int, ratio: float) -> tuple[Tensor, Tensor]:
        group = coords[:, 0].long()
        counts = torch.bincount(group, minlength=batch_size)
        return group, num_to_mask(counts, ratio)

    def forward(
        self,
        voxels: Tensor,
        num_points: Tensor,
        coords: Tensor,
        generator: torch.Generator | None = None,
        batch_size: int | None = None,
        ratio: float | None = None,
    ) -> VoxelMaskResult:
        """Mask voxels.

        Args:
            voxels: (V, K, F) points of each non-empty voxel. Not modified.
            num_points: (V,) points per voxel.
            coords: (V, 4) int ``(b, z, y, x)`` voxel indices.
            generator: optional torch.Generator (else the global RNG).
            batch_size: B (default: 1 + the largest batch index in ``coords``).
            ratio: optional override of the configured ratio(s) for this call.

        Returns:
            :class:`VoxelMaskResult` (kept voxels (V', K, F), coords (V', 4), num_points (V',), mask (V,)).
        """
        name = type(self).__name__
        _check_voxels(name, voxels, num_points, coords)
        batch = _batch_size(name, coords, batch_size)
        group, num_masked = self._group_and_counts(coords, batch, self._ratio(ratio))
        mask = exact_count_mask(group, num_masked, generator)
        keep = ~mask
        return VoxelMaskResult(voxels=voxels[keep], coords=coords[keep], num_points=num_points[keep], mask=mask)


def _parse_bins(bins) -> tuple[tuple[float, float, float], ...]:
    if not isinstance(bins, Sequence) or isinstance(bins, str) or not bins:
        raise ConfigError(
            f"RangeAwareVoxelMasker: bins must be a non-empty list of (min_m, max_m, ratio), got {bins!r}"
        )
    parsed = []
    for i, b in enumerate(bins):
        if not isinstance(b, Sequence) or len(b) != 3:
            raise ConfigError(f"RangeAwareVoxelMasker: bins[{i}] must be (min_m, max_m, ratio), got {b!r}")
        lo, hi, r = b
        hi = math.inf if hi is None else hi
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) or not lo < hi:
            raise ConfigError(
                f"RangeAwareVoxelMasker: bins[{i}] needs numbers min_m < max_m (max_m may be None or inf), got {b!r}"
            )
        if parsed and lo < parsed[-1][1]:
            raise ConfigError(
                f"RangeAwareVoxelMasker: bins must be sorted and not overlap; bins[{i}] starts at {lo} "
                f"before bins[{i - 1}] ends at {parsed[-1][1]}"
            )
        parsed.append((float(lo), float(hi), check_ratio(r, "RangeAwareVoxelMasker", f"bins[{i}] ratio")))
    return tuple(parsed)


@MODELS.register_module()
class RangeAwareVoxelMasker(VoxelMasker):
    """Voxel-MAE's range-aware masking: the ratio depends on the voxel centre's horizontal range.

    A voxel at index ``(b, z, y, x)`` has its centre at ``x_min + (x + 0.5) vx``,
    ``y_min + (y + 0.5) vy``; its range is ``hypot(x_c, y_c)`` from the lidar
    (the origin of the lidar frame). Exactly ``round(ratio_k * n_{b,k})`` voxels
    are dropped among the ``n_{b,k}`` voxels of sample b in bin k; voxels in no
    bin are kept.

    Args:
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the pre-trainer): the
            voxel grid.
        bins: list of ``(min_m, max_m, ratio)``, sorted, not overlapping, ``min_m <=
            range < max_m``; ``max_m`` may be ``None`` / ``inf``. Default: Voxel-MAE's
            0-30 m: 0.9, 30-50 m: 0.7, beyond: 0.5.
    """

    def __init__(
        self,
        geometry: Geometry | Mapping | None = None,
        bins: Sequence = ((0.0, 30.0, 0.9), (30.0, 50.0, 0.7), (50.0, None, 0.5)),
    ):
        parsed = _parse_bins(bins)
        super().__init__(ratio=0.0)
        self.ratio = None  # one ratio per bin, in self.bins
        self.bins = parsed
        geometry = Geometry.build(geometry, "RangeAwareVoxelMasker")
        self.point_cloud_range = list(geometry.point_cloud_range)
        self.voxel_size = list(geometry.voxel_size)

    def voxel_range(self, coords: Tensor) -> Tensor:
        """(V,) float32 horizontal distance (m) of the voxel centres of (V, 4) ``(b, z, y, x)`` coords."""
        x = self.point_cloud_range[0] + (coords[:, 3].float() + 0.5) * self.voxel_size[0]
        y = self.point_cloud_range[1] + (coords[:, 2].float() + 0.5) * self.voxel_size[1]
        return torch.hypot(x, y)

    def _group_and_counts(self, coords: Tensor, batch_size: int, ratio: float | None) -> tuple[Tensor, Tensor]:
        dist = self.voxel_range(coords)
        lo = dist.new_tensor([b[0] for b in self.bins])
        hi = dist.new_tensor([b[1] for b in self.bins])
        inside = (dist[:, None] >= lo) & (dist[:, None] < hi)  # (V, K) at most one True per row
        num_bins = len(self.bins)
        # Group (b, k) = b * (K + 1) + k; k = K is "in no bin" (never masked).
        bin_idx = torch.where(inside.any(1), inside.float().argmax(1), num_bins)
        group = coords[:, 0].long() * (num_bins + 1) + bin_idx
        counts = torch.bincount(group, minlength=batch_size * (num_bins + 1))
        ratios = [b[2] for b in self.bins] + [0.0]
        if ratio is not None:  # a per-call override replaces every bin's ratio
            ratios = [ratio] * num_bins + [0.0]
        per_group = torch.tensor(ratios, dtype=torch.float64, device=coords.device).repeat(batch_size)
        return group, num_to_mask(counts, per_group)

    def _ratio(self, ratio: float | None):
        return None if ratio is None else check_ratio(ratio, type(self).__name__)

    def extra_repr(self) -> str:
        return f"bins={list(self.bins)}, point_cloud_range={self.point_cloud_range}, voxel_size={self.voxel_size}"


@MODELS.register_module()
class DepthPointMasker(BaseMasker):
    """Zero a random ``ratio`` of the projected lidar depth points fed to a depth-aware LSS (DepthLSS).

    The authors' code zeroed 90 % of them, in place, on a tensor the depth
    target aliased. Here the input is never modified: the masked copy is
    returned, and exactly ``round(ratio * n)`` of the ``n`` points of each camera
    image (pixels whose channel 0, the depth, is > 0) are zeroed in every channel.

    Args:
        ratio: fraction of depth points masked out (the authors: 0.9).
    """

    def forward(
        self, depth: Tensor, generator: torch.Generator | None = None, ratio: float | None = None
    ) -> DepthMaskResult:
        """Mask depth points.

        Args:
            depth: (B, N, C, H, W) sparse depth input (channel 0 = depth in m, 0 = no point). Not modified.
            generator: optional torch.Generator (else the global RNG).
            ratio: optional override of the configured ratio for this call.

        Returns:
            :class:`DepthMaskResult`: masked copy (B, N, C, H, W), mask (B, N, H, W) bool.
        """
        if not isinstance(depth, Tensor):
            raise TypeError(f"DepthPointMasker: depth must be a (B, N, C, H, W) tensor, got {type(depth).__name__}")
        if depth.dim() != 5:
            raise ValueError(f"DepthPointMasker: depth must be a (B, N, C, H, W) tensor, got {tuple(depth.shape)}")
        batch, cams, _, height, width = depth.shape
        has_point = (depth[:, :, 0] > 0).reshape(batch * cams, height * width)  # (B*N, H*W)
        image_idx, pixel_idx = has_point.nonzero(as_tuple=True)
        counts = torch.bincount(image_idx, minlength=batch * cams)
        picked = exact_count_mask(image_idx, num_to_mask(counts, self._ratio(ratio)), generator)
        mask = torch.zeros(batch * cams, height * width, dtype=torch.bool, device=depth.device)
        mask[image_idx[picked], pixel_idx[picked]] = True
        mask = mask.view(batch, cams, height, width)
        masked = depth.masked_fill(mask.unsqueeze(2), 0)  # out of place: a new tensor
        return DepthMaskResult(depth=masked, mask=mask)
