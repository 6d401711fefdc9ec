"""nuScenes detection metrics (mAP, TP errors, NDS) with the official devkit's semantics.

- :mod:`~nsmae.evaluation.nuscenes.format`: the submission and ground-truth JSON (global frame), their
  validation, the submission boxes of a detector's lidar-frame predictions and the text table;
- :mod:`~nsmae.evaluation.nuscenes.metric`: the devkit's ``detection_cvpr_2019`` evaluation
  (:func:`evaluate_nuscenes`) and :class:`NuScenesMetric`, which the runner evaluates with;
- :mod:`~nsmae.evaluation.nuscenes.cli`: the command line::

    python -m nsmae.evaluation.nuscenes --gt gt.json --pred pred.json [--out metrics.json]
"""

from nsmae.evaluation.nuscenes.cli import main
from nsmae.evaluation.nuscenes.format import TP_METRICS, format_table, submission, submission_boxes
from nsmae.evaluation.nuscenes.metric import (
    DETECTION_CVPR_2019,
    NuScenesMetric,
    evaluate_nuscenes,
    flatten_nuscenes_metrics,
)

__all__ = [
    "TP_METRICS",
    "DETECTION_CVPR_2019",
    "evaluate_nuscenes",
    "flatten_nuscenes_metrics",
    "format_table",
    "submission",
    "submission_boxes",
    "NuScenesMetric",
    "main",
]
