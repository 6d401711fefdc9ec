# nuScenes at the paper's scale (BEVFusion's pipeline): six cameras at 256 x 704, the keyframe + 9 sweeps
# (x, y, z, intensity, time lag), 0.075 m voxels in [-54, 54] m, map layers on [-50, 50] m at 0.5 m.
# Info files from data_tools/convert_nuscenes.py:
#   python data_tools/convert_nuscenes.py --root data/nuscenes --version v1.0-trainval \
#       --out data/nuscenes/nsmae_infos --max-sweeps 9
_base_ = ["../nuscenes_paper_geometry.py"]
data_root = "data/nuscenes"
num_sweeps = 9
image_aug_train = dict(type="ImageAug3D", final_dim=image_size, resize_lim=[0.38, 0.55], bot_pct_lim=[0.0, 0.0],
                       rot_lim=[-5.4, 5.4], rand_flip=True, is_train=True)
image_aug_test = dict(type="ImageAug3D", final_dim=image_size, resize_lim=[0.48, 0.48], bot_pct_lim=[0.0, 0.0],
                      rot_lim=[0.0, 0.0], rand_flip=False, is_train=False)
_load = [
    dict(type="LoadMultiViewImages"),
    dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=num_sweeps, time_lag=True, normalize_intensity=True,
         remove_close=1.0),
    dict(type="LoadMapMasks"),  # the geometry's map grid: [-50, 50] m at 0.5 m
]
_targets = [
    dict(type="PointsRangeFilter"),
    dict(type="ObjectRangeFilter"),
    dict(type="MakeDepthTargets", downsample=image_stride, min_depth=dbound[0], max_depth=dbound[1],
         bev_downsample=bev_stride, keyframe_only=True),
    dict(type="Voxelize", max_num_points=10, max_voxels=120000),
    dict(type="NormalizeImages", mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]),
]
train_pipeline = _load + [
    image_aug_train,
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.9, 1.1],
         translation_std=[0.5, 0.5, 0.5]),
    dict(type="RandomFlip3D"),
] + _targets
test_pipeline = _load + [image_aug_test] + _targets
train_dataloader = dict(
    batch_size=4,
    num_workers=4,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="nsmae_infos/infos_train.json",
                 pipeline=train_pipeline, test_mode=False),
)
val_dataloader = dict(
    batch_size=1,
    num_workers=4,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="nsmae_infos/infos_val.json",
                 pipeline=test_pipeline, test_mode=True),
)
test_dataloader = val_dataloader
nusc_metric = dict(type="NuScenesMetric")
map_metric = dict(type="BEVSegMetric")
