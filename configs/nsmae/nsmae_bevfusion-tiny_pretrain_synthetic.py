# NS-MAE pre-training of the tiny BEVFusion-like embedding on the embedded synthetic
# dataset (CPU size). The paper's recipe (docs/method.md, "Pipeline" to "Hyper-parameters") at small scale: 50 %
# of 4x4 image patches, 90 % of the non-empty voxels and 90 % of the lidar depth points the depth-aware LSS
# reads masked; colour, perspective depth and BEV depth rendered and supervised (p = 2, 1, 1). BEV depth is
# rendered from the concatenated branch embeddings [e_I^BEV; e_L^BEV] (32 + 64 channels), as the paper; the
# post-fuser variant is nsmae_bevfusion-tiny-postfuser_pretrain_synthetic.py.
#
# Loss weights: the paper's 1e4 / 1e-2 / 1e-2 make the colour term about 1e6 times the
# depth terms at this scale, and colour alone is rendered best with all density in the
# first bins: overfitting 2 samples with those weights, colour error fell 58x while the
# perspective depth error ROSE (10.2 -> 12.6 m). With 1 / 0.1 / 0.1 all three fall
# (21x, 14x, 15x in 150 steps). The paper-scale configs keep the paper's weights.
_base_ = ["../_base_/models/bevfusion_tiny.py", "../_base_/default_runtime.py",
          "../_base_/schedules/pretrain_50e.py"]

# Density through softplus, not the authors' ReLU: with ReLU the tiny model can start dead
# (seen: with the image masked, every sigma logit was negative at initialisation, sigma = 0
# on every ray and no gradient reached any parameter; the config test catches it).
sigma_activation = "softplus"
model = dict(
    _delete_=True,
    type="NSMAEPretrainer",
    detector=model,
    maskers=dict(
        img=dict(type="ImagePatchMasker", patch_size=4, ratio=0.5),
        voxel=dict(type="VoxelMasker", ratio=0.9),
        depth=dict(type="DepthPointMasker", ratio=0.9),  # the depth-aware LSS's lidar input (SPEC: 0.9)
    ),
    bev_input="concat",
    render_heads=dict(
        per=dict(type="PerspectiveRenderHead", in_channels=camera_channels, hidden_channels=32, num_layers=1,
                 dbound=dbound, out_channels=3, upsample=2, sigma_activation=sigma_activation),
        bev=dict(type="BEVRenderHead", in_channels=camera_channels + 64, hidden_channels=32, num_layers=1,
                 sigma_activation=sigma_activation),  # one height bin per voxel layer of the geometry
    ),
    losses=dict(
        color=dict(type="ReconstructionLoss", p=2, weight=1.0, modality="color", channel_dim=2),
        depth_per=dict(type="ReconstructionLoss", p=1, weight=0.1, modality="depth_per"),
        depth_bev=dict(type="ReconstructionLoss", p=1, weight=0.1, modality="depth_bev"),
    ),
)
# Rendered depth vs lidar (AbsRel, RMSE, delta1 over pixels / columns with a target). BEV depth is
# measured from z_max and legitimately 0 where the top voxel layer is occupied: those columns count
# in bev/RMSE only.
val_evaluator = dict(type="DepthMetric", views=["per", "bev"], zero_target_views=["bev"])
train_cfg = dict(by_epoch=True, max_epochs=10, val_interval=1)
# lr 3e-3 rather than 1e-3: at 1e-3 the colour term had not left its grey-image plateau after 20
# epochs of the demo (colour error 0.09, flat grey renders); at 3e-3 it reached 0.035 and the
# renders show sky, road and buildings (perspective RMSE 3.4 m vs 3.9 m).
optim_wrapper = dict(optimizer=dict(type="AdamW", lr=3e-3, weight_decay=0.01))
param_scheduler = dict(type="OneCycleLR", max_lr=3e-3, pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
# Selected on RMSE: early in training AbsRel is dominated by the few near pixels and can rise
# while the depth error in metres falls (seen here: epoch 1 -> 6, AbsRel 0.74 -> 1.90, RMSE 9.9 -> 7.5 m).
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="per/RMSE", rule="less")
early_stopping = dict(monitor="per/RMSE", rule="less", patience=5)
log_config = dict(interval=10)
