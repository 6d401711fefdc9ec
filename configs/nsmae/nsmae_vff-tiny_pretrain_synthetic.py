# NS-MAE pre-training of the tiny VFF-like embedding on the synthetic world (the paper's appendix B, "VFF"):
# 50 % of 4 x 4 image patches and 90 % of the voxels masked; colour and perspective depth rendered by the
# FPN-like perspective head from the camera encoder's stride-8 and stride-16 maps (VFF has no frustum), BEV
# depth by a 3 x 3 conv head from the sparse encoder's map; the tiny BEVFusion recipe's weights and schedule.
_base_ = ["../_base_/models/vff_tiny.py", "../_base_/default_runtime.py", "../_base_/schedules/pretrain_50e.py"]
model = dict(
    _delete_=True,
    type="NSMAEPretrainer",
    detector=model,
    maskers=dict(
        img=dict(type="ImagePatchMasker", patch_size=4, ratio=0.5),
        voxel=dict(type="VoxelMasker", ratio=0.9),
    ),
    render_heads=dict(
        per=dict(type="FPNPerspectiveRenderHead", in_channels=[32, 64], channels=32, num_convs=1, dbound=dbound,
                 out_channels=3, upsample=2, sigma_activation="softplus"),  # 8 x 22 -> the 16 x 44 target grid
        bev=dict(type="BEVRenderHead", in_channels=64, hidden_channels=32, num_layers=1,
                 sigma_activation="softplus"),
    ),
    losses=dict(
        color=dict(type="ReconstructionLoss", p=2, weight=1.0, modality="color", channel_dim=2),
        depth_per=dict(type="ReconstructionLoss", p=1, weight=0.1, modality="depth_per"),
        depth_bev=dict(type="ReconstructionLoss", p=1, weight=0.1, modality="depth_bev"),
    ),
)
# The tiny BEVFusion pre-training's evaluation and schedule (nsmae_bevfusion-tiny_pretrain_synthetic.py says why).
val_evaluator = [dict(type="DepthMetric", views=["per", "bev"], zero_target_views=["bev"]), dict(type="ColorMetric")]
train_cfg = dict(by_epoch=True, max_epochs=10, val_interval=1)
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=3e-3, weight_decay=0.01))
param_scheduler = dict(type="OneCycleLR", max_lr=3e-3, pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="per/RMSE", rule="less")
early_stopping = dict(monitor="per/RMSE", rule="less", patience=5)
log_config = dict(interval=10)
