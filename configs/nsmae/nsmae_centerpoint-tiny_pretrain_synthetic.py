# NS-MAE pre-training of a lidar-only (CenterPoint-like) tiny embedding: 90 % of the
# voxels masked, BEV depth rendered from the sparse encoder's BEV map and supervised.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]

model = dict(
    detector=dict(type="CenterPoint",
                  embedding=dict(img_backbone=None, img_neck=None, view_transform=None, fuser=None)),
    maskers=dict(img=None),
    render_heads=dict(per=None, bev=dict(in_channels=64)),
    losses=dict(color=None, depth_per=None),
)
# No perspective render to score: the BEV depth error is logged every step (depth_bev_err).
val_evaluator = None
checkpoint = dict(save_best=None)
early_stopping = None
