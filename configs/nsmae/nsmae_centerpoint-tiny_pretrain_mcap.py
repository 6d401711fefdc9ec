# NS-MAE pre-training of the tiny lidar embedding (CenterPoint-like: mean VFE + sparse encoder) on your own MCAP
# recording, read directly (McapDataset): 90 % of the non-empty voxels masked, BEV depth rendered and supervised.
#
#   python data_tools/inspect_mcap.py LOG.mcap --config-out my_log.py    # this config, filled in for LOG
#   python train.py my_log.py                                            # pre-train
#   python data_tools/export_embedding.py work_dirs/my_log/latest.pth embedding.pth
#
# The five variables below are all a recording needs; inspect_mcap.py writes them (the topic config from the
# file's topics, TF tree and measured intensity; the range from the points' extent). The geometry follows
# point_cloud_range and voxel_size: the sparse encoder's grid, the BEV depth targets and the render head all
# derive from it (docs/conventions.md, "Grids"). Defaults: the Ouster OS1-64 example recording.
_base_ = ["../_base_/models/centerpoint_tiny.py", "../_base_/default_runtime.py",
          "../_base_/schedules/pretrain_50e.py"]

data_root = "../shared/data/ouster_os1_64_ros1_mcap"  # the folder the files are relative to
mcap_files = ["test.mcap"]
mcap_topics = dict(
    lidar=dict(topic="/os1_cloud_node/points", frame="os1_sensor", features=["x", "y", "z", "intensity"],
               intensity_range=[0.0, 850.0], normalize_intensity=True, drop_invalid=True),
    cameras=dict(),
)
point_cloud_range = [-16.0, -16.0, -3.0, 16.0, 16.0, 5.0]  # x, y, z min then max (m), in the lidar frame
voxel_size = [0.125, 0.125, 0.2]  # m; the range must be a whole number of voxels (refused otherwise)

geometry = dict(point_cloud_range=point_cloud_range, voxel_size=voxel_size)
bev_stride = 4  # the tiny sparse encoder's output stride
_targets = [
    dict(type="PointsRangeFilter"),
    dict(type="MakeDepthTargets", bev_downsample=bev_stride),  # BEV depth from the UNMASKED points
    dict(type="Voxelize", max_num_points=10, max_voxels=60000),
]
train_pipeline = [
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D"),
] + _targets
test_pipeline = _targets
_dataset = dict(_delete_=True, type="McapDataset", data_root=data_root, files=mcap_files, **mcap_topics)
train_dataloader = dict(batch_size=2, num_workers=2, collate_fn=dict(type="multimodal_collate"),
                        dataset=dict(_dataset, pipeline=train_pipeline))
val_dataloader = dict(batch_size=2, num_workers=2, collate_fn=dict(type="multimodal_collate"),
                      dataset=dict(_dataset, pipeline=test_pipeline))
test_dataloader = val_dataloader

model = dict(
    _delete_=True,
    type="NSMAEPretrainer",
    detector=model,
    maskers=dict(voxel=dict(type="VoxelMasker", ratio=0.9)),
    render_heads=dict(bev=dict(type="BEVRenderHead", in_channels=64, hidden_channels=32, num_layers=1,
                               sigma_activation="softplus")),
    losses=dict(depth_bev=dict(type="ReconstructionLoss", p=1, weight=1.0, modality="depth_bev")),
)
val_evaluator = dict(type="DepthMetric", views=["bev"], zero_target_views=["bev"])
test_evaluator = val_evaluator
train_cfg = dict(by_epoch=True, max_epochs=20, val_interval=1)
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=3e-3, weight_decay=0.01))
param_scheduler = dict(type="OneCycleLR", max_lr=3e-3, pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="bev/RMSE", rule="less")
early_stopping = dict(monitor="bev/RMSE", rule="less", patience=5)
log_config = dict(interval=1)
