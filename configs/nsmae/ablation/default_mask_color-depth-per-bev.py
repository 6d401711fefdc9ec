# Table 6, default: masked inputs, colour + D^PER + D^BEV (the full NS-MAE objective).
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
