# BEVFusion LC 3D detection on nuScenes with 1 lidar sweep (the keyframe) and 128 x 352 images, trained from scratch
# (Table 1, first row; the baseline of the Table 6 ablation). The 9-sweep 256 x 704 config at half the image size:
# ImageAug3D resizes by half as much (test 0.24 instead of 0.48), LSS lifts the 16 x 44 stride-8 map, and LoadPoints
# reads no sweeps (the time-lag column stays, all 0, so the voxel features keep their 5 channels).
# bevfusion-swint_nsmae_1sweep-128x352_20e_nuscenes.py starts the same model from NS-MAE.
_base_ = ["./bevfusion-swint_9sweeps-256x704_20e_nuscenes.py"]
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
model = dict(embedding=dict(view_transform=dict(
    image_size=image_size, feature_size=[image_size[0] // image_stride, image_size[1] // image_stride])))
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader
