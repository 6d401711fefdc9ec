# NS-MAE pre-training of a camera-only (BEVDet-like) tiny embedding: the tiny BEVFusion
# recipe without the lidar branch. The BEV render head reads the camera BEV map e_I^BEV,
# so D^BEV still supervises the lift-splat geometry.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]

model = dict(
    detector=dict(type="BEVDet", embedding=dict(pts_voxel_encoder=None, pts_middle_encoder=None, fuser=None,
                                                view_transform=dict(depth_input=False))),
    maskers=dict(voxel=None, depth=None),
    render_heads=dict(bev=dict(in_channels=camera_channels)),
)
