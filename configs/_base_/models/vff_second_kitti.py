# VFF-SECOND on KITTI at the paper's size (VFF's SECOND config, camera-lidar): ResNet-50 C3 features of the
# left colour camera sampled at the projected voxel centres and fused into the mean-VFE voxel features
# (VoxelImageFusion), the SECOND sparse encoder (41 x 1600 x 1408 voxels of 0.05 x 0.05 x 0.1 m), a SECOND
# + SECONDFPN BEV decoder (512 x 200 x 176) and the three-class anchor head.
# The geometry and classes are stated once here; the runner hands them to the dataset's steps, the model's
# parts and the metrics (docs/conventions.md, "Grids"): 1408 x 1600 x 40 voxels, sparse_shape (41, 1600, 1408).
geometry = dict(point_cloud_range=[0.0, -40.0, -3.0, 70.4, 40.0, 1.0], voxel_size=[0.05, 0.05, 0.1])
image_size = [368, 1232]  # (H, W) after ImageAug3D: KITTI's 370-376 x 1224-1242 images cropped to one size
class_names = ["Car", "Pedestrian", "Cyclist"]
out_size_factor = 8
embedding = dict(
    type="EmbeddingNetwork",
    img_backbone=dict(type="ResNet", depth=50, out_indices=[1]),  # C3: 512 channels at stride 8
    pts_voxel_encoder=dict(
        type="VoxelImageFusion",
        voxel_encoder=dict(type="HardSimpleVFE", num_features=4),
        image_size=image_size,
        img_channels=512,
        reduced_channels=16,
        fusion="concat",
    ),
    pts_middle_encoder=dict(
        type="SparseEncoder",
        in_channels=4,
        base_channels=16,
        output_channels=128,
        encoder_channels=[[16], [32, 32, 32], [64, 64, 64], [64, 64, 64]],  # mmdet3d's SECOND KITTI layout
        encoder_paddings=[[1], [1, 1, 1], [1, 1, 1], [[0, 1, 1], 1, 1]],
        block_type="conv_module",
    ),
)
decoder = dict(
    backbone=dict(type="SECOND", in_channels=256, out_channels=[128, 256], layer_nums=[5, 5], layer_strides=[1, 2]),
    neck=dict(type="SECONDFPN", in_channels=[128, 256], out_channels=[256, 256], upsample_strides=[1, 2]),
)
object_head = dict(
    type="AnchorHead3D",
    in_channels=512,
    out_size_factor=out_size_factor,
)
model = dict(type="VFFSECOND", embedding=embedding, decoder=decoder, heads=dict(object=object_head))
