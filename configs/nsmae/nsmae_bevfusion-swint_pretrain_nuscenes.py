# NS-MAE pre-training of the paper's BEVFusion embedding on nuScenes (docs/method.md, "Hyper-parameters"; the paper's
# default row): 50 % of 8 x 8 image patches masked (one learnable token, independent masks per image),
# non-empty voxels dropped range-aware (9 sweeps), 90 % of the depth-aware LSS's lidar depth points zeroed;
# colour (p=2, weight 1e4), perspective depth and BEV depth (p=1, weight 1e-2) rendered through the LSS depth
# bins and 40 height bins and supervised. Data: the converter's
# infos (configs/_base_/datasets/nuscenes_paper.py; 9 sweeps, 256 x 704 cameras).
_base_ = ["../_base_/models/bevfusion_paper.py", "../_base_/datasets/nuscenes_paper.py",
          "../_base_/default_runtime.py", "../_base_/schedules/pretrain_50e.py"]
model = dict(
    _delete_=True,
    type="NSMAEPretrainer",
    detector=model,
    maskers=dict(
        img=dict(type="ImagePatchMasker", patch_size=8, ratio=0.5),
        # 9 sweeps: range-aware voxel masking (Voxel-MAE's bins: 90 % within 30 m, 70 % to 50 m, 50 % beyond)
        voxel=dict(type="RangeAwareVoxelMasker"),
        depth=dict(type="DepthPointMasker", ratio=0.9),  # the depth-aware LSS's lidar input (SPEC: 0.9)
    ),
    bev_input="concat",  # BEV depth from [e_I^BEV; e_L^BEV] (80 + 256 channels), as the authors' BEV head
    render_heads=dict(
        per=dict(type="PerspectiveRenderHead", in_channels=camera_channels, hidden_channels=camera_channels,
                 num_layers=0, dbound=dbound, out_channels=3, kernel_size=1),
        bev=dict(type="BEVRenderHead", in_channels=camera_channels + lidar_bev_channels,
                 hidden_channels=camera_channels + lidar_bev_channels, num_layers=0, kernel_size=3),  # 40 bins
    ),
    losses=dict(
        color=dict(type="ReconstructionLoss", p=2, weight=1e4, modality="color", channel_dim=2),
        depth_per=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_per"),
        depth_bev=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_bev"),
    ),
)
train_dataloader = dict(batch_size=2)
val_evaluator = dict(type="DepthMetric", views=["per", "bev"], zero_target_views=["bev"])
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="per/RMSE", rule="less")
early_stopping = dict(monitor="per/RMSE", rule="less", patience=5)  # the paper's early stopping
