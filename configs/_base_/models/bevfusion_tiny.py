_base_ = ["../datasets/synthetic_tiny.py"]

# A CPU-sized BEVFusion-like detector: TinyConvEncoder + LSS camera branch, mean VFE +
# sparse SECOND-layout lidar branch, ConvFuser. Only `embedding` is pre-trained by
# NS-MAE; the task heads come with the detectors. The geometry and class list come from the
# dataset base, set once there and handed to every part that takes them.
dbound = [1.0, 49.0, 1.0]  # 48 depth bins of 1 m (bin i covers [1 + i, 2 + i) m)
camera_channels = 32
embedding = dict(
    type="EmbeddingNetwork",
    img_backbone=dict(type="TinyConvEncoder", in_channels=3, channels=[16, 32, 64], out_indices=[1, 2]),
    img_neck=dict(type="GeneralizedLSSFPN", in_channels=[32, 64], out_channels=64, num_outs=2),
    view_transform=dict(
        type="LSSTransform",
        in_channels=64,
        out_channels=camera_channels,
        image_size=image_size,
        feature_size=[image_size[0] // 8, image_size[1] // 8],
        zbound=[-10.0, 10.0, 20.0],
        dbound=dbound,
        bev_stride=bev_stride,  # 1 m cells, the lidar branch's grid
        downsample=1,
        # BEVFusion's camera + lidar DepthLSSTransform: the lidar points projected into each image are a
        # second input of the depth net (NS-MAE masks 90 % of them in pre-training).
        depth_input=True,
    ),
    pts_voxel_encoder=dict(type="HardSimpleVFE", num_features=4),
    pts_middle_encoder=dict(
        type="SparseEncoder",
        in_channels=4,  # the grid is the geometry's sparse_shape: (Z + 1, Y, X) = (41, 256, 256)
        base_channels=8,
        # Three stages, two strided convs: output stride 4 (1 m cells, 64 x 64) with z 41 -> 21 -> 11 -> 4
        # after conv_out, so 16 x 4 = 64 BEV channels. SECOND's fourth stage (stride 8, 2 m cells) made every
        # pedestrian, cone and cycle smaller than a cell (docs/benchmarks.md, "Tiny detectors from scratch").
        output_channels=16,
        encoder_channels=[[8, 8, 16], [16, 16, 32], [32, 32]],
        encoder_paddings=[[0, 0, 1], [0, 0, [0, 1, 1]], [0, 0]],
        block_type="basicblock",
    ),
    fuser=dict(type="ConvFuser", in_channels=[camera_channels, 64], out_channels=64),
)
# BEV decoder after the fuser (BEVFusion's `decoder`, CenterPoint's pts_backbone + pts_neck): the 1 m fused
# map at strides 1 and 2, back to 1 m (out_size_factor 4 voxels) for the heads. Not pre-trained: fine-tuning
# initialises it.
out_size_factor = 4
bev_channels = 64  # channels of the fused map (ConvFuser out_channels; the lidar map alone is also 64)
decoder = dict(
    backbone=dict(type="SECOND", in_channels=bev_channels, out_channels=[64, 128], layer_nums=[2, 2],
                  layer_strides=[1, 2]),
    neck=dict(type="SECONDFPN", in_channels=[64, 128], out_channels=[64, 64], upsample_strides=[1, 2]),
)
# Four task groups rather than CenterPoint's six nuScenes groups: each group is a full set of separate heads on
# the 1 m map, so six made the heads two thirds of a CPU training step (pillar CenterPoint, 1 thread: 2.8 s ->
# 1.6 s per batch of 4 with three). The car has its own group: sharing the heatmap loss's normalisation with the
# car, which outnumbers them 4 to 1, held trucks, buses and trailers back (tiny BEVFusion, val 120 at epoch 12:
# truck AP 45.3, bus 31.1 with four groups; at epoch 20 with three: 21.9 and 4.9; docs/benchmarks.md).
tasks = [
    dict(class_names=["car"]),
    dict(class_names=["truck", "construction_vehicle", "bus", "trailer"]),
    dict(class_names=["barrier", "traffic_cone"]),
    dict(class_names=["motorcycle", "bicycle", "pedestrian"]),
]
object_head = dict(
    type="CenterHead",
    in_channels=128,
    tasks=tasks,
    # SECOND's direction classifier: rot regresses (sin 2yaw, cos 2yaw), `dir` picks the half-turn, so L1 never
    # averages two opposite headings (docs/method.md, "Heading").
    common_heads=dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2), vel=(2, 2), dir=(2, 2)),
    share_conv_channel=64,
    head_conv=32,
    # One hidden conv per task shared by its seven outputs instead of a branch each (7x fewer FLOPs there):
    # the separate branches were a quarter of a training step (docs/benchmarks.md, "Training step cost").
    shared_branches=True,
    out_size_factor=out_size_factor,
    train_cfg=dict(gaussian_overlap=0.1, min_radius=2, max_objs=500,
                   code_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]),
    test_cfg=dict(max_per_img=500, score_threshold=0.05, pre_max_size=1000, post_max_size=83, nms_type="rotate",
                  nms_thr=0.2),
)
# BEV map segmentation of the six layers on the geometry's map grid (the tiny range at 0.5 m; BEVFusion: +-50 m).
# Its convs run on the 1 m decoder map and their output is resampled to the 0.5 m map grid (conv_first): 4x
# fewer FLOPs than BEVFusion's resample-then-convolve, which was a fifth of a training step.
map_head = dict(type="BEVSegHead", in_channels=128, channels=64, num_convs=2, loss="focal", conv_first=True)
model = dict(type="BEVFusion", embedding=embedding, decoder=decoder, heads=dict(object=object_head, map=map_head))
