# VFF-like camera + lidar detector at CPU size (the paper's appendix B, "VFF", on the synthetic world): the
# camera features reach the voxels through VoxelImageFusion (the TinyConvEncoder's stride-8 map sampled at the
# projected voxel centres, 16 channels concatenated to the mean VFE), the tiny sparse encoder (1 m cells), and
# the tiny BEVFusion's decoder and heads. No LSS and no fuser: the lidar BEV map is the fused map.
_base_ = ["./bevfusion_tiny.py"]
model = dict(
    type="VFFSECOND",
    embedding=dict(
        img_neck=None,
        view_transform=None,
        fuser=None,
        pts_voxel_encoder=dict(
            _delete_=True,
            type="VoxelImageFusion",
            voxel_encoder=dict(type="HardSimpleVFE", num_features=4),
            image_size=image_size,
            img_channels=32,  # TinyConvEncoder stage 1 (stride 8)
            img_feat_index=0,
            reduced_channels=16,
            fusion="concat",
        ),
    ),
)
