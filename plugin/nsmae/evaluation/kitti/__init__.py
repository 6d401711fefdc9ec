"""The KITTI object benchmark evaluation: AP_R40 for 2D boxes ('bbox'), BEV and 3D boxes.

- :mod:`~nsmae.evaluation.kitti.format`: a detector's lidar-frame predictions as KITTI labels, the label
  files written at test time and the results table (the label format itself is
  :mod:`nsmae.structures.kitti`);
- :mod:`~nsmae.evaluation.kitti.metric`: the official devkit's AP_R40 (:func:`evaluate_kitti`) and
  :class:`KittiMetric`, which the runner evaluates with;
- :mod:`~nsmae.evaluation.kitti.cli`: the command line::

    python -m nsmae.evaluation.kitti --gt-dir label_2 --pred-dir pred_2 [--split val.txt] [--out m.json]
"""

from nsmae.evaluation.kitti.cli import main
from nsmae.evaluation.kitti.format import (
    DIFFICULTIES,
    KITTI_METRICS,
    MIN_OVERLAPS,
    format_table,
    kitti_annos,
    write_kitti_labels,
)
from nsmae.evaluation.kitti.metric import KittiMetric, evaluate_kitti

__all__ = [
    "DIFFICULTIES",
    "KITTI_METRICS",
    "MIN_OVERLAPS",
    "KittiMetric",
    "evaluate_kitti",
    "format_table",
    "kitti_annos",
    "write_kitti_labels",
    "main",
]
