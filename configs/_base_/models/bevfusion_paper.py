# The paper's BEVFusion embedding network on nuScenes (NS-MAE appendix, "BEVFusion"; BEVFusion's
# camera+lidar Swin-T / 0.075 m config): Swin-T on six 256 x 704 cameras + GeneralizedLSSFPN + LSS
# (Cam2World) for e_I^PER and e_I^BEV, mean VFE + the SECOND-layout sparse encoder for e_L^BEV, ConvFuser.
# Only `embedding` is pre-trained by NS-MAE; the decoder and task heads below are initialised by fine-tuning.
_base_ = ["../nuscenes_paper_geometry.py"]  # geometry, class_names, image_size, dbound, strides

camera_channels = 80  # C of e_I^PER and of e_I^BEV (one height slice: zbound is a single 20 m cell)
lidar_channels = 128  # conv_out channels of the sparse encoder
lidar_bev_channels = lidar_channels * 2  # e_L^BEV: z 41 -> 21 -> 11 -> 5 -> 2 slices folded into channels = 256
embedding = dict(
    type="EmbeddingNetwork",
    img_backbone=dict(
        type="SwinTransformer",  # Swin-T: 96 channels, depths 2-2-6-2, window 7; stages 1-3 (192, 384, 768)
        embed_dims=96,
        depths=[2, 2, 6, 2],
        num_heads=[3, 6, 12, 24],
        window_size=7,
        mlp_ratio=4.0,
        drop_path_rate=0.2,
        out_indices=[1, 2, 3],
    ),
    img_neck=dict(type="GeneralizedLSSFPN", in_channels=[192, 384, 768], out_channels=256, num_outs=3),
    view_transform=dict(
        type="LSSTransform",
        in_channels=256,
        out_channels=camera_channels,
        image_size=image_size,
        feature_size=[image_size[0] // image_stride, image_size[1] // image_stride],
        zbound=[-10.0, 10.0, 20.0],
        dbound=dbound,
        bev_stride=bev_stride,  # 0.6 m cells (180 x 180), splatted on 0.3 m cells and downsampled
        downsample=lss_downsample,
        depth_input=True,  # BEVFusion's camera + lidar DepthLSSTransform (the projected lidar depth as input)
    ),
    pts_voxel_encoder=dict(type="HardSimpleVFE", num_features=5),  # x, y, z, intensity, time lag
    pts_middle_encoder=dict(
        type="SparseEncoder",
        in_channels=5,
        # the grid is the geometry's sparse_shape (41, 1440, 1440): z padded to 41 so that it ends at 2 slices
        base_channels=16,
        output_channels=lidar_channels,
        encoder_channels=[[16, 16, 32], [32, 32, 64], [64, 64, 128], [128, 128]],
        encoder_paddings=[[0, 0, 1], [0, 0, 1], [0, 0, [0, 1, 1]], [0, 0]],
        block_type="basicblock",
    ),
    fuser=dict(type="ConvFuser", in_channels=[camera_channels, lidar_bev_channels], out_channels=256),
)
# BEVFusion's decoder and heads (its mmdet3d config): SECOND + SECONDFPN on the 180 x 180 fused map
# (512 channels out), TransFusionHead (200 queries, one decoder layer) and the BEV map head
# (six layers on [-50, 50] m at 0.5 m). Fine-tuning initialises these; NS-MAE pre-trains `embedding`.
out_size_factor = bev_stride
decoder = dict(
    backbone=dict(type="SECOND", in_channels=256, out_channels=[128, 256], layer_nums=[5, 5], layer_strides=[1, 2]),
    neck=dict(type="SECONDFPN", in_channels=[128, 256], out_channels=[256, 256], upsample_strides=[1, 2]),
)
object_head = dict(
    type="TransFusionHead",
    in_channels=512,
    hidden_channel=128,
    num_proposals=200,
    num_decoder_layers=1,
    num_heads=8,
    ffn_channel=256,
    dropout=0.1,
    nms_kernel_size=3,
    out_size_factor=out_size_factor,
    train_cfg=dict(gaussian_overlap=0.1, min_radius=2,
                   code_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],
                   assigner=dict(cls_cost=0.15, reg_cost=0.25, iou_cost=0.25)),
    test_cfg=dict(score_threshold=0.0),  # post_center_range: the geometry's range + 8 m (mmdet3d: 61.2)
)
map_head = dict(type="BEVSegHead", in_channels=512, channels=512, num_convs=2, loss="focal")  # the geometry's map grid
model = dict(type="BEVFusion", embedding=embedding, decoder=decoder, heads=dict(object=object_head, map=map_head))
