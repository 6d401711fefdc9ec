# CenterPoint L (lidar only) on nuScenes at the paper's scale, trained from scratch (Table 3, CenterPoint, 9 sweeps):
# the BEVFusion lidar branch as the embedding (mean VFE + the 0.075 m SECOND-layout sparse encoder, 256 x 180 x 180),
# SECOND + SECONDFPN and CenterHead with the six task groups (mmdet3d's centerpoint_voxel0075 recipe). No GT-database
# sampler (docs/method.md, "Hyper-parameters": no label-based augmentation) and no CBGS. 20 epochs, AdamW 1e-4,
# one-cycle, 2 per GPU on 8 GPUs.
# A lidar-only pipeline: no images are read. The points are loaded exactly as in the NS-MAE pre-training of this
# embedding (nuscenes_paper.py: intensity mapped to [0, 1], points within 1 m of the sensor dropped, time lag), so
# the pre-trained lidar encoder sees the same input; the global augmentation is CenterPoint's.
_base_ = ["../_base_/models/centerpoint_paper.py", "../_base_/datasets/nuscenes_paper.py",
          "../_base_/default_runtime.py", "../_base_/schedules/finetune_20e.py"]
_points = dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=num_sweeps, time_lag=True, normalize_intensity=True,
               remove_close=1.0)
train_pipeline = [
    _points,
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D", flip_ratio_bev_horizontal=0.5, flip_ratio_bev_vertical=0.5),
    dict(type="PointsRangeFilter"),
    dict(type="ObjectRangeFilter"),
    dict(type="Voxelize", max_num_points=10, max_voxels=120000),
]
test_pipeline = [
    _points,
    dict(type="PointsRangeFilter"),
    dict(type="Voxelize", max_num_points=10, max_voxels=160000),
]
train_dataloader = dict(batch_size=2, dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
val_evaluator = nusc_metric
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="NDS", rule="greater")
