# Table 6, A2: masked inputs, colour reconstruction only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(render_heads=dict(bev=None), losses=dict(depth_per=None, depth_bev=None))
# No BEV render head in this row, and no depth loss: the best checkpoint is picked by the colour it trains
# (PSNR against the unmasked image), not by a depth error it never supervises.
val_evaluator = [dict(type="DepthMetric", views=["per"], zero_target_views=[]), dict(type="ColorMetric")]
checkpoint = dict(save_best="per/PSNR", rule="greater")
early_stopping = dict(monitor="per/PSNR", rule="greater")
