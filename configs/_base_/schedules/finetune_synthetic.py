# Fine-tuning / from-scratch training on the embedded synthetic data (CPU size): AdamW with a one-cycle
# schedule, mmdet3d's gradient clipping. The paper's nuScenes schedule is finetune_20e.py.
lr = 2e-3
train_cfg = dict(by_epoch=True, max_epochs=20, val_interval=4)  # epochs 16 and 20 span the last fifth
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=lr, weight_decay=0.01), clip_grad=dict(max_norm=35, norm_type=2))
param_scheduler = dict(type="OneCycleLR", max_lr=lr, pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
