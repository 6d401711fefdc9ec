# Table 6, B1 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, perspective depth D^PER only.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(render_heads=dict(bev=None), losses=dict(color=None, depth_bev=None))
val_evaluator = dict(views=["per"])
