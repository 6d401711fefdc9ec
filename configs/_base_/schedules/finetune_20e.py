# Fine-tuning schedule on nuScenes (docs/method.md, "Hyper-parameters"): 20 epochs, no CBGS.
lr = 1e-4
train_cfg = dict(by_epoch=True, max_epochs=20, val_interval=1)
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=lr, weight_decay=0.01), clip_grad=dict(max_norm=35, norm_type=2))
param_scheduler = dict(type="OneCycleLR", max_lr=lr, pct_start=0.4, div_factor=10.0, final_div_factor=1e4)
