"""``HardSimpleVFE``: the mean voxel feature encoder of SECOND / VoxelNet / BEVFusion (no weights).

Each voxel's feature is the mean of its points' first ``num_features``
channels, averaged over the voxel's TRUE number of points (``num_points``), not
over the padded K slots: padding rows are masked out, so whatever a
voxeliser leaves in them does not matter.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.registry import MODELS

__all__ = ["HardSimpleVFE"]


@MODELS.register_module()
class HardSimpleVFE(nn.Module):
    """Mean of the points of each voxel.

    Args:
        num_features: how many leading point channels to average
            (4 = x, y, z, intensity; 5 adds the sweep time lag).
    """

    def __init__(self, num_features: int = 4):
        super().__init__()
        if int(num_features) < 1:
            raise ConfigError(f"HardSimpleVFE: num_features must be >= 1, got {num_features!r}")
        self.num_features = int(num_features)

    def forward(self, voxels: Tensor, num_points: Tensor) -> Tensor:
        """Average the valid points of each voxel.

        Args:
            voxels: (V, K, F) points per voxel, the first ``num_points[v]`` rows valid.
            num_points: (V,) integer count of valid points, 1 <= n <= K.

        Returns:
            (V, num_features) mean point features.
        """
        if voxels.dim() != 3 or voxels.shape[2] < self.num_features:
            raise DataError(
                f"HardSimpleVFE: voxels must be (V, K, F) with F >= num_features={self.num_features}, "
                f"got {tuple(voxels.shape)}"
            )
        if num_points.shape != voxels.shape[:1]:
            raise ValueError(
                f"HardSimpleVFE: num_points must be (V,) = ({voxels.shape[0]},), got {tuple(num_points.shape)}"
            )
        k = voxels.shape[1]
        if voxels.shape[0] and (int(num_points.min()) < 1 or int(num_points.max()) > k):
            raise ValueError(
                f"HardSimpleVFE: every voxel needs 1..K={k} points, got num_points in "
                f"[{int(num_points.min())}, {int(num_points.max())}]"
            )
        valid = torch.arange(k, device=voxels.device) < num_points.unsqueeze(1)  # (V, K)
        feats = voxels[:, :, : self.num_features]
        total = torch.where(valid.unsqueeze(2), feats, feats.new_zeros(())).sum(dim=1)  # (V, F')
        return total / num_points.unsqueeze(1).to(feats.dtype)
