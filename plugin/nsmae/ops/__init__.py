"""Geometric kernels in plain PyTorch: exact rotated-box overlaps (BEV and 3D)."""

from nsmae.ops.box_iou import box_iou_3d, box_iou_rotated_bev, box_overlap_bev

__all__ = ["box_overlap_bev", "box_iou_rotated_bev", "box_iou_3d"]
