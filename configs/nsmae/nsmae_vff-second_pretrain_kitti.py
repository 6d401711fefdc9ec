# NS-MAE pre-training of VFF-SECOND's embedding on KITTI (Table 2): the camera features reach the voxels through
# VoxelImageFusion (no camera frustum, so no perspective render head); 50 % of 8 x 8 image patches and 90 % of
# the non-empty voxels masked; BEV depth rendered from the sparse encoder's BEV map (40 height bins of 0.1 m)
# and supervised (p=1).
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
        bev=dict(type="BEVRenderHead", in_channels=256, hidden_channels=256, num_layers=0, kernel_size=3),
    ),
    losses=dict(depth_bev=dict(type="ReconstructionLoss", p=1, weight=1.0, modality="depth_bev")),
)
val_evaluator = dict(_delete_=True, type="DepthMetric", views=["bev"], zero_target_views=["bev"])
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="bev/RMSE", rule="less")
early_stopping = dict(monitor="bev/RMSE", rule="less", patience=5)
train_dataloader = dict(batch_size=2)  # 8 GPUs x 2 = the paper's batch 16
