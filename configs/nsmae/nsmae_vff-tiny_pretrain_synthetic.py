# NS-MAE pre-training of the tiny VFF-like embedding on the synthetic world (the paper's appendix B, "VFF"):
# the tiny BEVFusion recipe (masking, weights, schedule, evaluation) on the detector of
# configs/_base_/models/vff_tiny.py. VFF has no frustum, so colour and perspective depth are rendered by the
# FPN-like perspective head from the camera encoder's stride-8 and stride-16 maps; BEV depth from the sparse
# encoder's map (the only BEV branch); the camera reaches the voxels, not an LSS, so there is no depth input.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(
    detector=dict(
        type="VFFSECOND",  # as vff_tiny.py; tests/models/detectors/test_pretrained_weights_load.py holds them equal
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
    ),
    maskers=dict(depth=None),
    render_heads=dict(
        per=dict(_delete_=True, type="FPNPerspectiveRenderHead", in_channels=[32, 64], channels=32, num_convs=1,
                 dbound=dbound, out_channels=3, upsample=2, sigma_activation=sigma_activation),  # 8 x 22 -> 16 x 44
        bev=dict(in_channels=64),
    ),
)
val_evaluator = [dict(type="DepthMetric", views=["per", "bev"], zero_target_views=["bev"]), dict(type="ColorMetric")]
