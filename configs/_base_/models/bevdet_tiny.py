# Camera-only BEVDet at CPU size: the tiny BEVFusion camera branch (TinyConvEncoder + LSS) as the embedding,
# the SECOND + SECONDFPN decoder on the camera BEV map and CenterHead; no lidar, no map head.
_base_ = ["./bevfusion_tiny.py"]
model = dict(
    type="BEVDet",
    embedding=dict(pts_voxel_encoder=None, pts_middle_encoder=None, fuser=None,
                   view_transform=dict(depth_input=False)),  # camera only: no lidar depth input
    decoder=dict(backbone=dict(in_channels=camera_channels)),
    heads=dict(map=None),
)
