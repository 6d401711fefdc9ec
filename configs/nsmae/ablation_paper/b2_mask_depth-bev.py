# Table 6, B2 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, BEV depth D^BEV only.
# Validated, selected and stopped on the BEV depth error (no perspective render head).
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(render_heads=dict(per=None), losses=dict(color=None, depth_per=None))
val_evaluator = dict(views=["bev"])
checkpoint = dict(save_best="bev/RMSE")
early_stopping = dict(monitor="bev/RMSE")
