# KITTI 3D object detection at the paper's size (VFF-SECOND): the left colour camera (image_2, CAM2) cropped to
# 368 x 1232, the Velodyne keyframe (x, y, z, reflectance; no sweeps, no time lag), SECOND's voxels and
# augmentation. Info files from data_tools/convert_kitti.py (official ImageSets/{train,val}.txt splits):
#   python data_tools/convert_kitti.py --root data/kitti --out data/kitti/nsmae_infos
# which writes nsmae_infos/infos_train.json and nsmae_infos/infos_val.json with paths relative to data/kitti.
# The geometry, image_size, class_names and out_size_factor come from the model base, inherited here: each
# _base_ file is run on its own, so a dataset base that reads the model's values must inherit it (and an
# experiment config then lists this file in place of the model base).
_base_ = ["../models/vff_second_kitti.py"]
data_root = "data/kitti"
image_stride = 8  # ResNet-50 C3, the map VoxelImageFusion samples: perspective depth targets at 46 x 154
# KITTI images are 370-376 x 1224-1242: no resize, a crop to image_size (the top rows, i.e. sky, are cut; a
# 1224-wide image gets 8 zero columns on the right). No image flip: RandomFlip3D mirrors the scene instead.
image_aug_train = dict(type="ImageAug3D", final_dim=image_size, resize_lim=[1.0, 1.0], bot_pct_lim=[0.0, 0.0],
                       rot_lim=[0.0, 0.0], rand_flip=False, is_train=True)
image_aug_test = dict(type="ImageAug3D", final_dim=image_size, resize_lim=[1.0, 1.0], bot_pct_lim=[0.0, 0.0],
                      rot_lim=[0.0, 0.0], rand_flip=False, is_train=False)
_load = [
    dict(type="LoadMultiViewImages"),
    dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
]
_targets = [
    dict(type="PointsRangeFilter"),
    dict(type="ObjectRangeFilter"),
    # NS-MAE's depth targets from the unmasked points (read by the pre-trainer, ignored by the detector)
    dict(type="MakeDepthTargets", downsample=image_stride, min_depth=1.0, max_depth=geometry["point_cloud_range"][3],
         bev_downsample=out_size_factor),
]
_normalize = dict(type="NormalizeImages", mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])
train_pipeline = _load + [
    image_aug_train,
    dict(type="GlobalRotScaleTrans", rot_range=[-0.78539816, 0.78539816], scale_ratio_range=[0.95, 1.05]),
    # horizontal (y -> -y) only: the camera looks along +x, a vertical flip would put the scene behind it
    dict(type="RandomFlip3D", flip_ratio_bev_horizontal=0.5, flip_ratio_bev_vertical=0.0),
] + _targets + [
    dict(type="Voxelize", max_num_points=5, max_voxels=16000),
    _normalize,
]
test_pipeline = _load + [image_aug_test] + _targets + [
    dict(type="Voxelize", max_num_points=5, max_voxels=40000),
    _normalize,
]
train_dataloader = dict(
    batch_size=4,
    num_workers=4,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="nsmae_infos/infos_train.json",
                 pipeline=train_pipeline, test_mode=False, with_nusc_gt=False),
)
val_dataloader = dict(
    batch_size=1,
    num_workers=4,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="MultiModalDataset", data_root=data_root, ann_file="nsmae_infos/infos_val.json",
                 pipeline=test_pipeline, test_mode=True, with_nusc_gt=False),
)
test_dataloader = val_dataloader
# AP_R40 of the model's boxes, as KITTI labels through each frame's calibration, against the dataset's
# gt_kitti_anno (annos.kitti, DontCare included)
val_evaluator = dict(type="KittiMetric")
test_evaluator = val_evaluator
