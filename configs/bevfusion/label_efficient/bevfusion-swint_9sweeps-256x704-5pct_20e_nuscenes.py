# Table 5, label-efficient detection, 5 % of the labels, from scratch: bevfusion-swint_9sweeps-256x704_20e_nuscenes.py
# fine-tuned on a fixed 5 % subset of the train keyframes (MultiModalDataset label_ratio / label_seed: one seeded
# permutation cut at round(0.05 n) samples, so the 1 % subset lies inside the 5 % one, which lies inside the 10 % one).
# Same iterations as 100 %: the paper fine-tunes every ratio "for the same iterations as the default fine-tuning
# setting", so the schedule is iteration-based with max_iters = max_iters_100pct = 20 epochs x 1759 iterations of the
# full split (computed in the 100 % config from 28130 keyframes, 8 GPUs, 2 per GPU) = 35180: the small subset is
# cycled through many more epochs and the one-cycle learning rate follows the 100 % run's curve step by step.
# Validation and checkpoints every iters_per_epoch iterations (one 100 % epoch). Another seed: --cfg-options
# train_dataloader.dataset.label_seed=1.
_base_ = ["../bevfusion-swint_9sweeps-256x704_20e_nuscenes.py"]
train_dataloader = dict(dataset=dict(label_ratio=0.05, label_seed=0))
train_cfg = dict(_delete_=True, by_epoch=False, max_iters=max_iters_100pct, val_interval=iters_per_epoch)
checkpoint = dict(by_epoch=False, interval=iters_per_epoch)
