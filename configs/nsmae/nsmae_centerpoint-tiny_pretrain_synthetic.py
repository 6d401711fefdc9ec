# NS-MAE pre-training of a lidar-only (CenterPoint-like) tiny embedding: 90 % of the
# voxels masked, BEV depth rendered from the sparse encoder's BEV map and supervised.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]

model = dict(
    detector=dict(type="CenterPoint",
                  embedding=dict(img_backbone=None, img_neck=None, view_transform=None, fuser=None)),
    maskers=dict(img=None, depth=None),
    render_heads=dict(per=None, bev=dict(in_channels=64)),
    losses=dict(color=None, depth_per=None),
)
val_evaluator = dict(views=["bev"])
checkpoint = dict(save_best="bev/RMSE")
early_stopping = dict(monitor="bev/RMSE")
