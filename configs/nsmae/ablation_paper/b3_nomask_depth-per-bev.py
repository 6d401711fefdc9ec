# Table 6, B3 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): no masking, D^PER + D^BEV.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(maskers=dict(_delete_=True), losses=dict(color=None))
