# Table 6, B4: masked inputs, D^PER + D^BEV.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(losses=dict(color=None))
