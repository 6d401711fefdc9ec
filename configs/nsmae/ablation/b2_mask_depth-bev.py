# Table 6, B2: masked inputs, BEV depth D^BEV only.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(render_heads=dict(per=None), losses=dict(color=None, depth_per=None))
