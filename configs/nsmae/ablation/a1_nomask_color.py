# Table 6, A1: no masking, colour reconstruction only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(maskers=dict(_delete_=True), render_heads=dict(bev=None), losses=dict(depth_per=None, depth_bev=None))
val_evaluator = dict(views=["per"])  # no BEV render head in this row
