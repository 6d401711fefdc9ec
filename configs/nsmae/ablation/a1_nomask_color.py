# Table 6, A1: no masking, colour reconstruction only.
# "No masking" is of the images and voxels; the depth-aware LSS's lidar depth input stays 90 % masked in every
# row, since those points are the D^PER targets (unmasked, the camera branch would be handed them).
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(maskers=dict(img=None, voxel=None), render_heads=dict(bev=None),
             losses=dict(depth_per=None, depth_bev=None))
# No BEV render head in this row, and no depth loss: the best checkpoint is picked by the colour it trains
# (PSNR against the unmasked image), not by a depth error it never supervises.
val_evaluator = [dict(type="DepthMetric", views=["per"], zero_target_views=[]), dict(type="ColorMetric")]
checkpoint = dict(save_best="per/PSNR", rule="greater")
early_stopping = dict(monitor="per/PSNR", rule="greater")
