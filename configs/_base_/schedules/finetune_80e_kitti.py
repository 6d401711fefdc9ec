# Fine-tuning schedule on KITTI (docs/method.md, "Hyper-parameters"): 80 epochs.
lr = 3e-3
train_cfg = dict(by_epoch=True, max_epochs=80, val_interval=5)
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=lr, weight_decay=0.01), clip_grad=dict(max_norm=10, norm_type=2))
param_scheduler = dict(type="OneCycleLR", max_lr=lr, pct_start=0.4, div_factor=10.0, final_div_factor=1e4)
