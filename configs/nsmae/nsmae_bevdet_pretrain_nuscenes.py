# NS-MAE pre-training of BEVDet's camera embedding on nuScenes (Table 3 row): 50 % of 8 x 8 patches masked,
# colour and perspective depth rendered through the LSS depth bins; BEV depth rendered from the camera BEV map.
_base_ = ["./nsmae_bevfusion-swint_pretrain_nuscenes.py"]
model = dict(
    detector=dict(type="BEVDet", embedding=dict(pts_voxel_encoder=None, pts_middle_encoder=None, fuser=None,
                                                view_transform=dict(depth_input=False))),
    maskers=dict(voxel=None, depth=None),
    render_heads=dict(bev=dict(in_channels=camera_channels, hidden_channels=camera_channels)),
)
