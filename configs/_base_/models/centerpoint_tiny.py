# Lidar-only CenterPoint at CPU size: the tiny BEVFusion lidar branch (mean VFE + sparse SECOND-layout
# encoder) as the embedding, the same SECOND + SECONDFPN decoder and CenterHead; no camera, no map head.
_base_ = ["./bevfusion_tiny.py"]
model = dict(
    type="CenterPoint",
    embedding=dict(img_backbone=None, img_neck=None, view_transform=None, fuser=None),
    heads=dict(map=None),
)
