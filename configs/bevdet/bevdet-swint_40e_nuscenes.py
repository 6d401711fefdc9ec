# BEVDet C on nuScenes trained from scratch for twice the epochs (Table 3, BEVDet "2x", 40 epochs): the 20-epoch
# config with max_epochs 40; the one-cycle schedule stretches over the whole run (its length comes from the run).
_base_ = ["./bevdet-swint_20e_nuscenes.py"]
train_cfg = dict(max_epochs=40)
