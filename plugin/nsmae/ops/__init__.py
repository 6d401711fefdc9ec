"""Tensor kernels with no learnable state, in plain PyTorch (CPU and CUDA alike)."""

from nsmae.ops.bev_pool import bev_cell_index, bev_pool, grid_cells
from nsmae.ops.box_iou import box_iou_3d, box_iou_rotated_bev, box_overlap_bev
from nsmae.ops.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d
from nsmae.ops.volume_rendering import RenderOutput, render_rays
from nsmae.ops.voxelize import voxel_grid_shape, voxel_mean, voxelize

__all__ = [
    "bev_cell_index", "bev_pool", "grid_cells",
    "box_overlap_bev", "box_iou_rotated_bev", "box_iou_3d",
    "SparseTensor", "SubMConv3d", "SparseConv3d", "SparseInverseConv3d",
    "RenderOutput", "render_rays",
    "voxelize", "voxel_mean", "voxel_grid_shape",
]
