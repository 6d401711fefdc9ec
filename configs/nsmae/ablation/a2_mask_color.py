# Table 6, A2: masked inputs, colour reconstruction only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(render_heads=dict(bev=None), losses=dict(depth_per=None, depth_bev=None))
val_evaluator = dict(views=["per"])  # no BEV render head in this row
