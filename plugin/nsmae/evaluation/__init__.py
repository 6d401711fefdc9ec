"""Metrics: nuScenes detection, BEV map segmentation, KITTI AP_R40, depth reconstruction.

Importing this package registers every metric in ``METRICS``.
"""

from nsmae.evaluation.base import BaseMetric
from nsmae.evaluation.bev_seg import BEVSegMetric
from nsmae.evaluation.depth import DepthMetric
from nsmae.evaluation.kitti import KittiMetric, evaluate_kitti, read_kitti_label, write_kitti_label
from nsmae.evaluation.nuscenes import NuScenesMetric, evaluate_nuscenes

__all__ = [
    "BaseMetric",
    "BEVSegMetric",
    "DepthMetric",
    "KittiMetric",
    "NuScenesMetric",
    "evaluate_kitti",
    "evaluate_nuscenes",
    "read_kitti_label",
    "write_kitti_label",
]
