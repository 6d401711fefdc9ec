# Table 6, Default at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, colour + D^PER + D^BEV, i.e.
# configs/nsmae/nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py itself, one file per row so that
# data_tools/study.py --ablation and the table find every row in this folder.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
