# The embedded procedural driving dataset at CPU size: every camera of the rig at
# 64 x 176, lidar cropped to 64 m x 64 m, 0.25 x 0.25 x 0.2 m voxels (z as BEVFusion). The geometry and the
# class list are stated once here: the runner hands both to the dataset's pipeline steps, the model's parts and
# the metrics (docs/conventions.md, "Grids"), so no step or part below restates a grid.
data_root = "data/synthetic"
geometry = dict(point_cloud_range=[-32.0, -32.0, -3.0, 32.0, 32.0, 5.0], voxel_size=[0.25, 0.25, 0.2],
                map_resolution=0.5)  # 256 x 256 x 40 voxels; map layers on the whole range at 0.5 m
class_names = ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
               "pedestrian", "traffic_cone"]
image_size = [64, 176]  # (H, W) after ImageAug3D
render_stride = 4  # perspective targets at image_size / 4
bev_stride = 4  # voxels per BEV cell: the sparse encoder's output stride (1 m cells)
img_norm = dict(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])

# Steps shared by both pipelines (names with a leading underscore are not config keys).
_load = [
    dict(type="LoadMultiViewImages"),
    dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
    dict(type="LoadMapMasks"),
]
_targets = [
    dict(type="PointsRangeFilter"),
    dict(type="ObjectRangeFilter"),
    dict(type="MakeDepthTargets", downsample=render_stride, min_depth=1.0, max_depth=60.0, bev_downsample=bev_stride),
    dict(type="Voxelize", max_num_points=10, max_voxels=40000),
    dict(type="NormalizeImages", **img_norm),
]
train_pipeline = _load + [
    dict(type="ImageAug3D", final_dim=image_size, resize_lim=[0.48, 0.55], bot_pct_lim=[0.0, 0.0],
         rot_lim=[0.0, 0.0], rand_flip=True, is_train=True),
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D"),
] + _targets
test_pipeline = _load + [
    dict(type="ImageAug3D", final_dim=image_size, resize_lim=[0.5, 0.5], bot_pct_lim=[0.0, 0.0],
         rot_lim=[0.0, 0.0], rand_flip=False, is_train=False),
] + _targets
train_dataloader = dict(
    batch_size=2,
    num_workers=2,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="infos_train.json",
                 pipeline=train_pipeline, test_mode=False),
)
val_dataloader = dict(
    batch_size=2,
    num_workers=2,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="infos_val.json",
                 pipeline=test_pipeline, test_mode=True),
)
test_dataloader = val_dataloader
