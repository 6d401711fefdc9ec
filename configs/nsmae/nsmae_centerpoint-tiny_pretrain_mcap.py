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
# The model, masking, loss, evaluation and schedule are nsmae_centerpoint-tiny_pretrain_synthetic.py's; this file
# swaps in the recording.
_base_ = ["./nsmae_centerpoint-tiny_pretrain_synthetic.py"]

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
_targets = [
    dict(type="PointsRangeFilter"),
    dict(type="MakeDepthTargets", bev_downsample=bev_stride),  # BEV depth from the UNMASKED points (stride 4)
    dict(type="Voxelize", max_num_points=10, max_voxels=60000),
]
train_pipeline = [
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D"),
] + _targets
test_pipeline = _targets
_dataset = dict(_delete_=True, type="McapDataset", data_root=data_root, files=mcap_files, **mcap_topics)
train_dataloader = dict(dataset=dict(_dataset, pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(_dataset, pipeline=test_pipeline))
test_dataloader = val_dataloader

model = dict(detector=dict(heads=dict(map=None)))  # the lidar-only CenterPoint of centerpoint_tiny.py: no map
train_cfg = dict(max_epochs=20)  # a recording has few sweeps: more epochs of them
