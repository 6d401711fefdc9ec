# Table 5, label-efficient BEV map segmentation, 10 % of the labels, from scratch:
# bevfusion-swint_seg_9sweeps-256x704_20e_nuscenes.py on the same 10 % subset as the detection row (label_ratio
# 0.1, label_seed 0), for the same iterations as 100 % (max_iters_100pct = 35180; see the detection config
# bevfusion-swint_9sweeps-256x704-10pct_20e_nuscenes.py for how they are counted).
_base_ = ["../bevfusion-swint_seg_9sweeps-256x704_20e_nuscenes.py"]
train_dataloader = dict(dataset=dict(label_ratio=0.1, label_seed=0))
train_cfg = dict(_delete_=True, by_epoch=False, max_iters=max_iters_100pct, val_interval=iters_per_epoch)
checkpoint = dict(by_epoch=False, interval=iters_per_epoch)
