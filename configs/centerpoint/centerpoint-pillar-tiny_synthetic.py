# Lidar-only CenterPoint with a pillar encoder (CenterPoint's "pillar" variant) at CPU size: 0.5 m pillars
# over +-32 m (PillarFeatureNet + PointPillarsScatter -> 64 x 128 x 128), the SECOND + SECONDFPN decoder
# (strides 2 and 4, back to 1 m cells) and CenterHead. Dense 2D convolutions only, so a training step costs
# a fraction of the sparse-voxel tiny CenterPoint's on the CPU.
_base_ = ["./centerpoint-tiny_synthetic.py"]
pillar_size = [0.5, 0.5, point_cloud_range[5] - point_cloud_range[2]]
pillar_grid = [int((point_cloud_range[4] - point_cloud_range[1]) / pillar_size[1]),
               int((point_cloud_range[3] - point_cloud_range[0]) / pillar_size[0])]  # (Y, X) = 128 x 128
model = dict(
    embedding=dict(
        _delete_=True,
        type="EmbeddingNetwork",
        pts_voxel_encoder=dict(type="PillarFeatureNet", in_channels=4, feat_channels=[64], voxel_size=pillar_size,
                               point_cloud_range=point_cloud_range),
        pts_middle_encoder=dict(type="PointPillarsScatter", in_channels=64, output_shape=pillar_grid),
    ),
    decoder=dict(
        backbone=dict(in_channels=64, out_channels=[64, 128], layer_nums=[3, 3], layer_strides=[2, 2]),
        neck=dict(in_channels=[64, 128], out_channels=[64, 64], upsample_strides=[1, 2]),
    ),
)
_pillarize = dict(type="Voxelize", point_cloud_range=point_cloud_range, voxel_size=pillar_size, max_num_points=20,
                  max_voxels=16000)
train_pipeline = train_pipeline[:-1] + [_pillarize]
test_pipeline = test_pipeline[:-1] + [_pillarize]
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
