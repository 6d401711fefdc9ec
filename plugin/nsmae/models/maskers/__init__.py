"""Maskers: hide part of each input from the encoder (1 = masked out), never touching the targets."""

from nsmae.models.maskers.base import BaseMasker
from nsmae.models.maskers.image_patch import ImageMaskResult, ImagePatchMasker
from nsmae.models.maskers.voxel import (
    DepthMaskResult,
    DepthPointMasker,
    RangeAwareVoxelMasker,
    VoxelMasker,
    VoxelMaskResult,
)

__all__ = [
    "BaseMasker",
    "ImagePatchMasker",
    "ImageMaskResult",
    "VoxelMasker",
    "RangeAwareVoxelMasker",
    "DepthPointMasker",
    "VoxelMaskResult",
    "DepthMaskResult",
]
