# Table 6, B2: masked inputs, BEV depth D^BEV only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(render_heads=dict(per=None), losses=dict(color=None, depth_per=None))
val_evaluator = dict(views=["bev"])  # no perspective render head in this row
checkpoint = dict(save_best="bev/RMSE")
early_stopping = dict(monitor="bev/RMSE")
