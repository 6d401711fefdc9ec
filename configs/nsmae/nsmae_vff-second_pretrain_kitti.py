# NS-MAE pre-training of VFF-SECOND's embedding on KITTI (Table 2; the paper's appendix B, "VFF"): the camera
# features reach the voxels through VoxelImageFusion, so there is no camera frustum: colour and perspective depth
# are rendered by the FPN-like perspective head from the ResNet-50 C3 map (one level, stride 8: 46 x 154 rays of
# 138 depth bins of 0.5 m), BEV depth by one 3 x 3 conv from the sparse encoder's BEV map (40 height bins of
# 0.1 m). 50 % of 8 x 8 image patches and 90 % of the non-empty voxels masked; the paper's p (2, 1, 1) and
# weights (1e4, 1e-2, 1e-2).
_base_ = ["../_base_/datasets/kitti_paper.py", "../_base_/default_runtime.py",
          "../_base_/schedules/pretrain_50e.py"]
model = dict(
    _delete_=True,
    type="NSMAEPretrainer",
    detector=model,
    maskers=dict(
        img=dict(type="ImagePatchMasker", patch_size=8, ratio=0.5),
        voxel=dict(type="VoxelMasker", ratio=0.9),
    ),
    render_heads=dict(
        per=dict(type="FPNPerspectiveRenderHead", in_channels=[512], channels=64, num_convs=1,
                 dbound=[1.0, 70.0, 0.5], out_channels=3),  # the stride-8 grid of MakeDepthTargets(downsample=8)
        bev=dict(type="BEVRenderHead", in_channels=256, hidden_channels=256, num_layers=0, kernel_size=3),
    ),
    losses=dict(
        color=dict(type="ReconstructionLoss", p=2, weight=1e4, modality="color", channel_dim=2),
        depth_per=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_per"),
        depth_bev=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_bev"),
    ),
)
val_evaluator = [dict(type="DepthMetric", views=["per", "bev"], zero_target_views=["bev"]), dict(type="ColorMetric")]
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="bev/RMSE", rule="less")
early_stopping = dict(monitor="bev/RMSE", rule="less", patience=5)
train_dataloader = dict(batch_size=2)  # 8 GPUs x 2 = the paper's batch 16
