# NS-MAE pre-training of CenterPoint's lidar embedding on nuScenes (Table 3 row): 90 % of the voxels dropped,
# BEV depth rendered from the sparse encoder's BEV map (40 height bins) and supervised.
_base_ = ["./nsmae_bevfusion-swint_pretrain_nuscenes.py"]
model = dict(
    detector=dict(type="CenterPoint", embedding=dict(img_backbone=None, img_neck=None, view_transform=None,
                                                     fuser=None)),
    maskers=dict(img=None, depth=None),
    render_heads=dict(per=None, bev=dict(in_channels=lidar_bev_channels, hidden_channels=lidar_bev_channels)),
    losses=dict(color=None, depth_per=None),
)
val_evaluator = dict(views=["bev"])
checkpoint = dict(save_best="bev/RMSE")
early_stopping = dict(monitor="bev/RMSE")
