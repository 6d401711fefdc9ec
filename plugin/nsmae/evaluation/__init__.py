"""Metrics: nuScenes detection, BEV map segmentation, KITTI AP_R40, depth and colour reconstruction.

Importing this package registers every metric in ``METRICS``. A metric receives the detector's lidar-frame
predictions and makes the benchmark's own forms itself (nuScenes submission boxes, KITTI labels), with the
batch's poses and calibration; the label and box formats are in :mod:`nsmae.structures`.
"""

from nsmae.evaluation.base import BaseMetric
from nsmae.evaluation.bev_seg import BEVSegMetric
from nsmae.evaluation.color import ColorMetric
from nsmae.evaluation.depth import DepthMetric
from nsmae.evaluation.kitti import KittiMetric, evaluate_kitti
from nsmae.evaluation.nuscenes import NuScenesMetric, evaluate_nuscenes

__all__ = [
    "BaseMetric",
    "BEVSegMetric",
    "ColorMetric",
    "DepthMetric",
    "KittiMetric",
    "NuScenesMetric",
    "evaluate_kitti",
    "evaluate_nuscenes",
]
