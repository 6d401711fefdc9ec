# MCAP robot logs read directly (nsmae.datasets.mcap.McapDataset): no conversion step.
#
# Start from what the file holds: `python data_tools/inspect_mcap.py FILE` lists its topics, schemas, counts,
# rates, the fields of its point clouds and its TF tree, and prints a starting `mcap_topics`. The same dict
# drives `python data_tools/convert_mcap.py FILE... --config THIS_FILE --out DIR` for users who want files on disk.
#
# This example reads the Ouster OS1-64 ROS 1 recording of the shared data (lidar only); the commented camera
# entry shows a ROS 2 (rosbag2) camera. One MCAP file is one scene; list several in `mcap_files`.
data_root = "../shared/data/ouster_os1_64_ros1_mcap"
mcap_files = ["test.mcap"]
# indoor scan, max range ~14.7 m: 320 x 320 x 40 voxels (the runner hands the geometry to the steps and the model)
geometry = dict(point_cloud_range=[-16.0, -16.0, -3.0, 16.0, 16.0, 5.0], voxel_size=[0.1, 0.1, 0.2])

mcap_topics = dict(
    # The lidar: a sensor_msgs/PointCloud2 (ROS 1 / ROS 2) or foxglove.PointCloud topic; one sample per message.
    lidar=dict(
        topic="/os1_cloud_node/points",
        # Points are returned in this frame (x forward, y left, z up). The Ouster driver's `os1_lidar` frame is
        # turned 180 degrees about z; `os1_sensor` is the sensor body frame (mapped through /tf_static).
        # None: the message's frame_id as it is.
        frame="os1_sensor",
        # Output columns (x, y, z first), and the message field each comes from (defaults try common names:
        # intensity/i/reflectivity, ring/channel/laser_id/line, time/t/timestamp/time_offset/offset_time).
        features=["x", "y", "z", "intensity", "ring"],
        fields=dict(intensity="intensity", ring="ring", time="t"),
        time_scale=1e-9,  # seconds per unit of the time field (Ouster `t` is in ns); used with feature "time"
        intensity_range=[0.0, 1000.0],  # raw range of the intensity field; normalize_intensity maps it to [0, 1]
        normalize_intensity=True,
        drop_invalid=True,  # drop non-finite points and (0, 0, 0) "no return" points (the organised cloud has many)
        remove_close=0.0,  # drop points within this BEV radius (m)
        time_lag=False,  # True: append LoadPoints' time-lag column (with max_sweeps > 0)
    ),
    # Cameras, in output order: an image topic (sensor_msgs/Image or CompressedImage, foxglove.RawImage or
    # CompressedImage) and its calibration topic (sensor_msgs/CameraInfo or foxglove.CameraCalibration), or a
    # fixed 3x3 cam_intrinsic. The optical frame is the image's frame_id unless `frame` is given.
    cameras=dict(
        # CAM_FRONT=dict(image_topic="/camera/front/image_raw/compressed", info_topic="/camera/front/camera_info",
        #                intrinsic="K"),  # "P" for rectified images
    ),
    ego_frame=None,  # the vehicle body frame, e.g. "base_link" (None: the lidar frame is the ego frame)
    global_frame=None,  # a world-fixed frame, e.g. "map" or "odom", for ego2global and motion compensation
    tf_topics=None,  # default ["/tf"] where present (tf2_msgs/TFMessage or foxglove.FrameTransform(s))
    tf_static_topics=None,  # default ["/tf_static"] where present
    tolerance=0.05,  # seconds: a sweep whose camera image is farther away in time is skipped (and counted)
    tf_tolerance=0.05,  # seconds a TF lookup may fall outside the sampled range of a /tf transform
    time_source="header",  # "header": sensor header stamps (read once, cached); "log": the recorder's log time
    max_sweeps=0,  # previous lidar messages stacked on each sample (motion-compensated through global_frame)
)

# The pipeline starts after loading: McapDataset gives what LoadPoints / LoadMultiViewImages would produce (see
# nsmae.datasets.mcap.dataset). A lidar-only dataset has no images: leave ImageAug3D / NormalizeImages out.
train_pipeline = [
    dict(type="PointsRangeFilter"),
    dict(type="GlobalRotScaleTrans", rot_range=[-0.3925, 0.3925], scale_ratio_range=[0.95, 1.05]),
    dict(type="RandomFlip3D"),
    dict(type="Voxelize", max_num_points=10, max_voxels=60000),
]
test_pipeline = [
    dict(type="PointsRangeFilter"),
    dict(type="Voxelize", max_num_points=10, max_voxels=60000),
]
train_dataloader = dict(
    batch_size=1,
    num_workers=2,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="McapDataset", data_root=data_root, files=mcap_files, pipeline=train_pipeline, **mcap_topics),
)
val_dataloader = dict(
    batch_size=1,
    num_workers=2,
    collate_fn=dict(type="multimodal_collate"),
    dataset=dict(type="McapDataset", data_root=data_root, files=mcap_files, pipeline=test_pipeline, **mcap_topics),
)
test_dataloader = val_dataloader
