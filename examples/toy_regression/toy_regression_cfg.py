# A complete training config that uses the plugin beside it (toy_regression.py):
#   python train.py examples/toy_regression/toy_regression_cfg.py
custom_imports = dict(imports=["toy_regression"], allow_failed_imports=False)

model = dict(type="ToyMLP", in_dim=8, hidden=64, depth=2, dropout=0.1)

train_dataloader = dict(
    batch_size=32,
    num_workers=0,
    dataset=dict(type="ToyRegressionDataset", num_samples=2048, seed=0),
)
val_dataloader = dict(batch_size=256, dataset=dict(type="ToyRegressionDataset", num_samples=512, seed=1))
val_evaluator = dict(type="RegressionMetric")

train_cfg = dict(by_epoch=True, max_epochs=8, val_interval=1)
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=3e-3, weight_decay=0.01), clip_grad=dict(max_norm=10.0))
param_scheduler = dict(type="OneCycleLR", pct_start=0.3)
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="r2")
early_stopping = dict(monitor="r2", patience=3, min_delta=1e-4)
log_config = dict(interval=20)
randomness = dict(seed=0, deterministic=False)
custom_hooks = [dict(type="LearningCurveHook", interval=1)]
