"""Lidar encoders: the mean VFE, the SECOND / VoxelNet sparse conv encoder and PointPillars' pillar encoder.

All of them read voxels (V, K, F) with ``num_points`` (V,) and coordinates
``voxel_coords`` (V, 4) ``(b, z, y, x)``, and end in a BEV map ``(B, C, Y, X)``
(rows along y, columns along x, origin at (x_min, y_min)). ``VoxelImageFusion`` (VFF) wraps a voxel
encoder and fuses camera features sampled at the projected voxel centres into its output.
"""

from nsmae.models.lidar.pillars import PillarFeatureNet, PointPillarsScatter
from nsmae.models.lidar.sparse_encoder import SparseBasicBlock, SparseConvModule, SparseEncoder
from nsmae.models.lidar.vfe import HardSimpleVFE
from nsmae.models.lidar.voxel_image_fusion import VoxelImageFusion

__all__ = [
    "HardSimpleVFE",
    "SparseConvModule",
    "SparseBasicBlock",
    "SparseEncoder",
    "PillarFeatureNet",
    "PointPillarsScatter",
    "VoxelImageFusion",
]
