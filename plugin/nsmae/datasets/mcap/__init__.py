"""MCAP robot logs (ROS 1, ROS 2, Foxglove) read directly as nsmae datasets.

- :class:`McapDataset` (DATASETS): lidar sweeps + nearest camera images, calibration and poses from TF, as the
  results dict a :class:`~nsmae.datasets.MultiModalDataset` pipeline sees after loading.
- :class:`McapIndex`: random access to one file's messages (summary / chunk indexes, or one cached scan;
  truncated files read as far as they are intact).
- :mod:`~nsmae.datasets.mcap.decoders`: PointCloud2 / Image / CompressedImage / CameraInfo / TFMessage and the
  Foxglove schemas (protobuf or JSON) into arrays.
- :class:`TfTree`: transforms between frames at a time (static, interpolated, tf2's time travel).
- :func:`export_infos_to_mcap`: an nsmae info file as a ROS 2 MCAP (PointCloud2, CompressedImage, CameraInfo, TF).

Command-line tools: ``data_tools/inspect_mcap.py`` (topics, rates, TF tree, a starting config),
``data_tools/convert_mcap.py`` (MCAP -> info format) and ``data_tools/export_mcap.py`` (info format -> MCAP).
"""

from nsmae.datasets.mcap.dataset import DEFAULT_FIELDS, CameraConfig, LidarConfig, McapDataset
from nsmae.datasets.mcap.decoders import (
    CameraInfo,
    ChannelDecoder,
    ImageMsg,
    PointCloud,
    Transform,
    decode_compressed,
    image_to_rgb,
    schema_kind,
    transform_matrix,
)
from nsmae.datasets.mcap.reader import ChannelInfo, DamageReport, McapIndex, SchemaInfo, TruncationReport
from nsmae.datasets.mcap.tf_tree import TfTree, slerp
from nsmae.datasets.mcap.writer import ROS2_MSGDEFS, Ros2McapWriter, export_infos_to_mcap

__all__ = [
    "McapDataset", "LidarConfig", "CameraConfig", "DEFAULT_FIELDS",
    "McapIndex", "SchemaInfo", "ChannelInfo", "TruncationReport", "DamageReport",
    "ChannelDecoder", "PointCloud", "ImageMsg", "CameraInfo", "Transform", "image_to_rgb", "decode_compressed",
    "schema_kind", "transform_matrix",
    "TfTree", "slerp",
    "Ros2McapWriter", "export_infos_to_mcap", "ROS2_MSGDEFS",
]
