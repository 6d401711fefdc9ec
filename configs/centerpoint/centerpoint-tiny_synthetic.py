# Lidar-only CenterPoint at CPU size on the embedded synthetic data, trained from scratch (for a
# fine-tune from NS-MAE weights, see centerpoint-tiny_nsmae_synthetic.py). Lidar-only pipelines: no images
# are loaded.
_base_ = ["../_base_/models/centerpoint_tiny.py", "../_base_/datasets/synthetic_tiny_det_eval.py",
          "../_base_/default_runtime.py", "../_base_/schedules/finetune_synthetic.py"]

_voxelize = dict(type="Voxelize", max_num_points=10, max_voxels=40000)
train_pipeline = [
    dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D"),
    dict(type="PointsRangeFilter"),
    dict(type="ObjectRangeFilter"),
    _voxelize,
]
test_pipeline = [
    dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
    dict(type="PointsRangeFilter"),
    _voxelize,
]
train_dataloader = dict(batch_size=4, num_workers=1, dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(batch_size=4, num_workers=1, dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
val_evaluator = nusc_metric
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="NDS", rule="greater")
