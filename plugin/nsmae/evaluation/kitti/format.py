"""The KITTI forms of an evaluation: the prediction labels of a batch, the files written, the results table.

A detector predicts boxes in the sample's lidar frame; the KITTI benchmark scores labels in the rectified
camera-0 frame with 2D boxes in image_2 (the layout of :func:`nsmae.structures.read_kitti_label`).
:func:`kitti_annos` turns a batch's predictions into those labels with the sample's calibration
(:func:`nsmae.structures.lidar_boxes_to_kitti_anno`), :func:`write_kitti_labels` writes them as the
``label_2``-style files the benchmark (and ``python -m nsmae.evaluation.kitti``) reads, and
:func:`format_table` prints :func:`~nsmae.evaluation.kitti.evaluate_kitti`'s result.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.structures import KITTI_CLASSES, lidar_boxes_to_kitti_anno, to_numpy, write_kitti_label

__all__ = [
    "DIFFICULTIES",
    "KITTI_METRICS",
    "MIN_OVERLAPS",
    "kitti_annos",
    "write_kitti_labels",
    "format_table",
]

DIFFICULTIES = ("easy", "moderate", "hard")
KITTI_METRICS = ("bbox", "bev", "3d")
# Minimum overlap for a match, per class, for every metric (the devkit's "AP@0.70, 0.70, 0.70"
# for Car and "AP@0.50, 0.50, 0.50" for Pedestrian and Cyclist).
MIN_OVERLAPS = {
    "Car": 0.7,
    "Pedestrian": 0.5,
    "Cyclist": 0.5,
    "Van": 0.7,
    "Person_sitting": 0.5,
    "Truck": 0.7,
}

_PREDICTION_KEYS = ("boxes_3d", "scores_3d", "labels_3d")


def _camera(batch: Mapping, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample i's label frame and its projection: (lidar -> label frame (4, 4), projection (4, 4) or (3, 3))."""
    if "kitti_lidar2rect" in batch:  # a KITTI sample: the label frame and P2 from its calibration
        return to_numpy(batch["kitti_lidar2rect"][i]), to_numpy(batch["kitti_P2"][i])
    if "lidar2img" in batch and "lidar2cam" in batch:  # any other dataset: its camera 0
        return to_numpy(batch["lidar2cam"][i])[0], to_numpy(batch["cam_intrinsic"][i])[0]
    raise DataError(f"KITTI predictions need kitti_lidar2rect / kitti_P2 or the camera matrices in the batch "
                    f"(it has {sorted(batch)})")


def kitti_annos(batch: Mapping, predictions: Sequence, classes: Sequence[str] = KITTI_CLASSES) -> list[dict]:
    """The KITTI prediction labels of a batch's lidar-frame predictions, one per sample.

    Args:
        batch: a collated batch with, per sample, ``kitti_lidar2rect`` (4, 4) and ``kitti_P2`` (4, 4) (KITTI
            infos), else ``lidar2cam`` and ``cam_intrinsic`` (N, 4, 4) of which camera 0 is used; the image
            size from ``ori_img_shape`` or ``img_sizes`` (N, 2) (H, W) when present.
        predictions: the detector's per-sample dicts: ``boxes_3d`` (K, >=7) in the sample's lidar frame,
            ``scores_3d`` (K,), ``labels_3d`` (K,) indices into ``classes``.
        classes: the KITTI names the labels index.
    Returns:
        B dicts in the :func:`nsmae.structures.read_kitti_label` layout with ``score``
        (:func:`nsmae.structures.lidar_boxes_to_kitti_anno`: boxes whose projection misses the image dropped).
    """
    out = []
    for i, pred in enumerate(predictions):
        if not isinstance(pred, Mapping) or any(k not in pred for k in _PREDICTION_KEYS):
            have = sorted(pred) if isinstance(pred, Mapping) else type(pred).__name__
            raise DataError(f"KITTI predictions: predictions[{i}] needs {list(_PREDICTION_KEYS)}; it has {have}")
        lidar2rect, proj = _camera(batch, i)
        shape = batch.get("ori_img_shape", batch.get("img_sizes"))
        shape = None if shape is None else to_numpy(shape[i]).reshape(-1, 2)[0]
        out.append(lidar_boxes_to_kitti_anno(to_numpy(pred["boxes_3d"]), to_numpy(pred["scores_3d"]),
                                             to_numpy(pred["labels_3d"], np.int64), classes, lidar2rect, proj, shape))
    return out


def _file_stem(name: Any) -> str:
    """A sample's name as a safe file stem (other characters as ``_``, at most 120)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))[:120] or "sample"


def write_kitti_labels(folder: str | os.PathLike, annos: Mapping[Any, Mapping]) -> Path:
    """Write ``{sample name: label}`` as ``folder/<name>.txt`` files (:func:`nsmae.structures.write_kitti_label`).

    Returns the folder (created).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, anno in annos.items():
        write_kitti_label(folder / f"{_file_stem(name)}.txt", anno)
    return folder


def format_table(result: Mapping[str, Mapping[str, Sequence[float]]]) -> str:
    """A plain-text table of :func:`evaluate_kitti`'s result."""
    lines = [f"{'class':<15}{'IoU':>5}  {'metric':<6}{'easy':>9}{'moderate':>10}{'hard':>9}"]
    for cls, per_metric in result.items():
        for k, (metric, aps) in enumerate(per_metric.items()):
            head = f"{cls:<15}{MIN_OVERLAPS[cls]:>5.2f}" if k == 0 else " " * 20
            lines.append(f"{head}  {metric:<6}" + "".join(f"{v:>{w}.2f}" for v, w in zip(aps, (9, 10, 9))))
    return "\n".join(lines)
