# Table 6, A2 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, colour reconstruction only.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(render_heads=dict(bev=None), losses=dict(depth_per=None, depth_bev=None))
# Colour is the only supervised target: the best checkpoint and early stopping follow the colour PSNR against the
# unmasked image (ColorMetric), not a depth error this row never supervises. The rendered perspective depth is
# still reported (unsupervised here).
val_evaluator = [dict(type="DepthMetric", views=["per"], zero_target_views=[]), dict(type="ColorMetric")]
checkpoint = dict(save_best="per/PSNR", rule="greater")
early_stopping = dict(monitor="per/PSNR", rule="greater")
