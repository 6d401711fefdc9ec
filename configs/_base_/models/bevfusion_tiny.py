_base_ = ["../datasets/synthetic_tiny.py"]

# A CPU-sized BEVFusion-like detector: TinyConvEncoder + LSS camera branch, mean VFE +
# sparse SECOND-layout lidar branch, ConvFuser. Only `embedding` is pre-trained by
# NS-MAE; the task heads come with the detectors. Grid values come from the dataset
# base (point_cloud_range, voxel_size, image_size), set once there.
dbound = [1.0, 49.0, 1.0]  # 48 depth bins of 1 m (bin i covers [1 + i, 2 + i) m)
camera_channels = 32
embedding = dict(
    type="EmbeddingNetwork",
    img_backbone=dict(type="TinyConvEncoder", in_channels=3, channels=[16, 32, 64], out_indices=[1, 2]),
    img_neck=dict(type="GeneralizedLSSFPN", in_channels=[32, 64], out_channels=64, num_outs=2),
    view_transform=dict(
        type="LSSTransform",
        in_channels=64,
        out_channels=camera_channels,
        image_size=image_size,
        feature_size=[image_size[0] // 8, image_size[1] // 8],
        xbound=[point_cloud_range[0], point_cloud_range[3], voxel_size[0] * 8],
        ybound=[point_cloud_range[1], point_cloud_range[4], voxel_size[1] * 8],
        zbound=[-10.0, 10.0, 20.0],
        dbound=dbound,
        downsample=1,
    ),
    pts_voxel_encoder=dict(type="HardSimpleVFE", num_features=4),
    pts_middle_encoder=dict(
        type="SparseEncoder",
        in_channels=4,
        sparse_shape=[41, 256, 256],  # (Z + 1, Y, X) of the 40 x 256 x 256 voxel grid
        base_channels=8,
        output_channels=32,
        encoder_channels=[[8, 8, 16], [16, 16, 32], [32, 32, 64], [64, 64]],
        encoder_paddings=[[0, 0, 1], [0, 0, 1], [0, 0, [0, 1, 1]], [0, 0]],
        block_type="basicblock",
    ),
    fuser=dict(type="ConvFuser", in_channels=[camera_channels, 64], out_channels=64),
)
model = dict(type="BEVFusion", embedding=embedding)
