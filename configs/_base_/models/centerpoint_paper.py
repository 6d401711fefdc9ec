# CenterPoint (voxel, 0.075 m, 9 sweeps) at the paper's size on nuScenes: the BEVFusion lidar branch as the
# embedding (mean VFE + SECOND-layout sparse encoder, 256 x 180 x 180), SECOND + SECONDFPN (512 x 180 x 180)
# and CenterHead with the six nuScenes task groups (mmdet3d's centerpoint_voxel0075 config).
_base_ = ["./bevfusion_paper.py"]
tasks = [
    dict(class_names=["car"]),
    dict(class_names=["truck", "construction_vehicle"]),
    dict(class_names=["bus", "trailer"]),
    dict(class_names=["barrier"]),
    dict(class_names=["motorcycle", "bicycle"]),
    dict(class_names=["pedestrian", "traffic_cone"]),
]
model = dict(
    type="CenterPoint",
    embedding=dict(img_backbone=None, img_neck=None, view_transform=None, fuser=None),
    heads=dict(
        _delete_=True,
        object=dict(
            type="CenterHead",
            in_channels=512,
            tasks=tasks,
            common_heads=dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2), vel=(2, 2)),
            share_conv_channel=64,
            head_conv=64,
            out_size_factor=out_size_factor,
            train_cfg=dict(gaussian_overlap=0.1, min_radius=2, max_objs=500,
                           code_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]),
            test_cfg=dict(max_per_img=500,  # post_center_limit_range: the geometry's range + 8 m (mmdet3d: 61.2)
                          score_threshold=0.1, pre_max_size=1000, post_max_size=83, nms_type="rotate", nms_thr=0.2),
        ),
    ),
)
