"""Datasets in the nsmae info format (docs/dataset_format.md) and the nuScenes box conversions.

The synthetic generator lives in :mod:`nsmae.datasets.synthetic` and the converters of nuScenes and KITTI in
:mod:`nsmae.datasets.converters` (imported on their own). :class:`~nsmae.datasets.mcap.McapDataset` reads robot
logs (MCAP: ROS 1, ROS 2, Foxglove) directly.
"""

from nsmae.datasets.infos import (
    SUPPORTED_VERSIONS,
    check_relative_path,
    load_infos,
    resolve_path,
    validate_infos,
    write_infos,
)
from nsmae.datasets.mcap import McapDataset
from nsmae.datasets.multimodal import MultiModalDataset, label_subset
from nsmae.datasets.nusc_format import (
    global_boxes_to_lidar,
    lidar_boxes_to_global,
    lidar_boxes_to_nusc,
    nusc_gt_boxes,
    quaternion_to_rotmat,
    rotmat_to_quaternion,
)

__all__ = [
    "SUPPORTED_VERSIONS",
    "load_infos",
    "validate_infos",
    "write_infos",
    "resolve_path",
    "check_relative_path",
    "MultiModalDataset",
    "McapDataset",
    "label_subset",
    "lidar_boxes_to_global",
    "global_boxes_to_lidar",
    "lidar_boxes_to_nusc",
    "nusc_gt_boxes",
    "rotmat_to_quaternion",
    "quaternion_to_rotmat",
]
