# NS-MAE pre-training of the paper's BEVFusion embedding on nuScenes with 1 lidar sweep (the keyframe) and 128 x 352
# images (Table 1, first row; Table 6, "Default"): 50 % of 4 x 4 image patches masked (docs/method.md, "Masking"),
# 90 % of the non-empty voxels dropped uniformly (single sweep), colour (p=2, weight 1e4), perspective depth and BEV
# depth (p=1, weight 1e-2) rendered and supervised; 50 epochs, AdamW 1e-4, weight decay 0.01, one-cycle, 2 per GPU on
# 8 GPUs (16 in all), early stopping on the validation perspective depth error. It is
# nsmae_bevfusion-swint_pretrain_nuscenes.py at the 1-sweep 128 x 352 input of
# configs/bevfusion/bevfusion-swint_1sweep-128x352_20e_nuscenes.py (the same embedding, so the export loads there).
# The Table 6 rows (configs/nsmae/ablation_paper/) are this config minus masking or render targets.
_base_ = ["./nsmae_bevfusion-swint_pretrain_nuscenes.py"]
image_size = [128, 352]
num_sweeps = 0


def _at_this_size(step):
    """A pipeline step of the 9-sweep 256 x 704 config at this config's image size and sweep count."""
    step = dict(step)
    if step["type"] == "ImageAug3D":
        step.update(final_dim=image_size, resize_lim=[r * image_size[0] / 256 for r in step["resize_lim"]])
    elif step["type"] == "LoadPoints":
        step.update(max_sweeps=num_sweeps)
    return step


train_pipeline = [_at_this_size(s) for s in train_pipeline]
test_pipeline = [_at_this_size(s) for s in test_pipeline]
model = dict(
    detector=dict(embedding=dict(view_transform=dict(
        image_size=image_size, feature_size=[image_size[0] // image_stride, image_size[1] // image_stride]))),
    maskers=dict(img=dict(patch_size=4), voxel=dict(_delete_=True, type="VoxelMasker", ratio=0.9)),
)
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
# The paper stops early (its patience is not given): 5 validations without a lower perspective depth RMSE.
early_stopping = dict(monitor="per/RMSE", rule="less", patience=5)
