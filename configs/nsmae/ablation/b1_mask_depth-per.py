# Table 6, B1: masked inputs, perspective depth D^PER only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(render_heads=dict(bev=None), losses=dict(color=None, depth_bev=None))
val_evaluator = dict(views=["per"])  # no BEV render head in this row
