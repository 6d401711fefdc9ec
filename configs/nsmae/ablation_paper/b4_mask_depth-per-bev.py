# Table 6, B4 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, D^PER + D^BEV.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(losses=dict(color=None))
