"""Datasets in the nsmae info format (docs/dataset_format.md).

The synthetic generator lives in :mod:`nsmae.datasets.synthetic` and the converters of nuScenes and KITTI in
:mod:`nsmae.datasets.converters` (imported on their own). :class:`~nsmae.datasets.mcap.McapDataset` reads robot
logs (MCAP: ROS 1, ROS 2, Foxglove) directly. The nuScenes and KITTI box formats live in
:mod:`nsmae.structures` (``nuscenes``, ``kitti``).
"""

from nsmae.datasets.collate import build_collate, default_collate, multimodal_collate
from nsmae.datasets.infos import (
    SUPPORTED_VERSIONS,
    check_relative_path,
    load_infos,
    resolve_path,
    validate_infos,
    write_infos,
)
from nsmae.datasets.mcap import McapDataset
from nsmae.datasets.multimodal import MultiModalDataset, class_balanced_indices, label_subset
from nsmae.datasets.sharded import ShardedDataset

__all__ = [
    "SUPPORTED_VERSIONS",
    "load_infos",
    "validate_infos",
    "write_infos",
    "resolve_path",
    "check_relative_path",
    "MultiModalDataset",
    "McapDataset",
    "ShardedDataset",
    "class_balanced_indices", "label_subset",
    "build_collate",
    "default_collate",
    "multimodal_collate",
]
