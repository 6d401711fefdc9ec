# Table 6, B3: no masking, D^PER + D^BEV.
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(maskers=dict(_delete_=True), losses=dict(color=None))
