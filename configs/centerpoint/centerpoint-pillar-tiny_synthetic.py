# Lidar-only CenterPoint with a pillar encoder (CenterPoint's "pillar" variant) at CPU size: 0.5 m pillars
# over +-32 m (PillarFeatureNet + PointPillarsScatter -> 64 x 128 x 128), the SECOND + SECONDFPN decoder
# (strides 2 and 4, back to 1 m cells) and CenterHead. Dense 2D convolutions only, so a training step costs
# a fraction of the sparse-voxel tiny CenterPoint's on the CPU.
_base_ = ["./centerpoint-tiny_synthetic.py"]
# The pillars are this model's voxels: the range of the dataset base, 0.5 m cells spanning the whole z range.
# Everything derived from the geometry follows (the pillar grid, the voxelisation, the head's 1 m cells).
geometry = dict(point_cloud_range=geometry["point_cloud_range"], voxel_size=[0.5, 0.5, 8.0], map_resolution=0.5)
model = dict(
    embedding=dict(
        _delete_=True,
        type="EmbeddingNetwork",
        pts_voxel_encoder=dict(type="PillarFeatureNet", in_channels=4, feat_channels=[64]),
        pts_middle_encoder=dict(type="PointPillarsScatter", in_channels=64),
    ),
    decoder=dict(
        backbone=dict(in_channels=64, out_channels=[64, 128], layer_nums=[3, 3], layer_strides=[2, 2]),
        neck=dict(in_channels=[64, 128], out_channels=[64, 64], upsample_strides=[1, 2]),
    ),
    heads=dict(object=dict(out_size_factor=2)),  # 2 pillars = 1 m per head cell
)
_pillarize = dict(type="Voxelize", max_num_points=20, max_voxels=16000)
train_pipeline = train_pipeline[:-1] + [_pillarize]
test_pipeline = test_pipeline[:-1] + [_pillarize]
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
