"""``MultiModalDataset``: samples of an nsmae info file (docs/dataset_format.md) through a pipeline.

The raw sample dict (:meth:`MultiModalDataset.get_data_info`, before the pipeline)
-------------------------------------------------------------------------------------
Identity: ``sample_idx`` (int), ``sample_token``, ``scene_token``, ``frame_idx``, ``timestamp`` (s).

Lidar: ``lidar_path`` (absolute, checked to stay inside the data root),
``num_features``, ``point_features`` (column names), ``intensity_range``,
``lidar_sensor2lidar`` (4, 4) float64 (the info's optional ``lidar.sensor2lidar``: raw
keyframe sensor frame -> lidar frame; identity when absent), ``sweeps`` (list, newest
first, at most ``max_sweeps``: ``path``, ``timestamp``, ``sensor2lidar`` (4, 4) float64).

Cameras (N = the selected cameras, in ``cam_names`` order): ``img_paths``,
``img_sizes`` (N, 2) int64 (H, W) from the info; float32 matrices
``cam_intrinsic`` (N, 4, 4) (K in the top-left), ``cam2lidar``, ``lidar2cam``
(its inverse, in float64 before the cast), ``lidar2img = K4 @ lidar2cam``,
``cam2ego``; ``img_aug_matrix`` (N, 4, 4) and ``lidar_aug_matrix`` (4, 4)
start as identities (augmentations compose into them).

Poses: ``lidar2ego`` and ``ego2global`` (4, 4) float64, ``ego_translation``
(3,) float64 (the ego position in the global frame).

Labels (when the dataset has them, see ``test_mode``): ``gt_bboxes_3d`` (M, 9)
float32 ``(x, y, z, dx, dy, dz, yaw, vx, vy)`` in the lidar frame, yaw wrapped
to [-pi, pi), an unknown (null) velocity set to 0 as mmdetection3d does;
``gt_labels_3d`` (M,) int64, the index of the name in ``classes``; and, row for
row, ``gt_names``, ``gt_attrs``, ``gt_instance_ids`` (object arrays of str) and
``gt_num_lidar_pts`` (int64). Boxes whose class is not in ``classes`` are left
out. With ``with_nusc_gt`` (and labels): ``gt_nusc_boxes``, the sample's GT in
the nuScenes global form (:meth:`get_nusc_gt`).

Map (when the sample has one): ``map_path``, ``map_range``, ``map_resolution``, ``map_layers``.

What the pipeline adds is documented in :mod:`nsmae.pipelines`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from nsmae.datasets.infos import load_infos, resolve_path
from nsmae.errors import ConfigError, DataError
from nsmae.pipelines import Compose
from nsmae.registry import DATASETS
from nsmae.structures import (
    CLASSES,
    Geometry,
    camera_block,
    geometry_context,
    kitti_anno_from_info,
    kitti_camera_geometry,
    nusc_gt_boxes,
    pose_block,
    wrap_angle,
)

__all__ = ["MultiModalDataset", "class_balanced_indices", "label_subset"]


def label_subset(n: int, ratio: float, seed: int = 0) -> np.ndarray:
    """Sorted indices of a deterministic ``round(ratio * n)``-sample subset (at least 1) of ``range(n)``.

    One seeded permutation of ``range(n)`` is cut at the requested size, so the
    same ``(ratio, seed)`` always selects the same samples and a smaller ratio's
    subset is contained in a larger one's (1 % within 5 % within 10 %).
    """
    if not 0.0 < ratio <= 1.0:
        raise ConfigError(f"label_ratio must be in (0, 1], got {ratio}")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    k = min(n, max(1, round(ratio * n)))
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[:k])


def class_balanced_indices(present: Sequence[Sequence[int]], num_classes: int, seed: int = 0) -> np.ndarray:
    """Class-balanced grouping and sampling (CBGS, Zhu et al. 2019; mmdetection3d's ``CBGSDataset``).

    Each class ``c`` collects the samples that contain it (a sample with three classes is listed three times),
    and is then drawn, with replacement, ``len(S_c) * (1 / K) / (len(S_c) / D)`` times, so every class with
    samples contributes ``D / K`` draws: ``D`` the listings of all ``K`` classes together. A class that no
    sample contains draws nothing (mmdetection3d's division by zero).

    Args:
        present: per sample, the label indices it contains (repeats allowed).
        num_classes: K.
        seed: seed of the draws (the same seed, the same resampled list).

    Returns:
        (N',) int64 indices into ``present``, class by class in label order.
    """
    per_class: list[list[int]] = [[] for _ in range(num_classes)]
    for i, labels in enumerate(present):
        for c in sorted({int(c) for c in labels}):
            if 0 <= c < num_classes:
                per_class[c].append(i)
    draws = sum(len(v) for v in per_class) // num_classes  # len(S_c) * (1 / K) / (len(S_c) / D) = D / K
    rng = np.random.default_rng(seed)
    out = [rng.choice(np.asarray(v, np.int64), draws) for v in per_class if v]
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


@DATASETS.register_module()
class MultiModalDataset(Dataset):
    """Camera + lidar samples of one nsmae info file, each run through a TRANSFORMS pipeline.

    Args:
        data_root: the folder every path of the info file is relative to.
        ann_file: the info file, relative to ``data_root`` or absolute.
        pipeline: list of TRANSFORMS config dicts (or callables) applied in order.
        load_interval: keep every ``load_interval``-th sample (before ``label_ratio``).
        label_ratio: keep a deterministic ``round(ratio * n)`` subset of whole
            samples (at least 1) for label-efficient fine-tuning; only on a
            train split. Nested for growing ratios (:func:`label_subset`).
        label_seed: seed of that subset.
        class_balanced: resample the (labelled) samples with CBGS (:func:`class_balanced_indices`, mmdetection3d's
            ``CBGSDataset``; seed ``label_seed``): samples with rare classes repeat, so one epoch is longer (about
            the mean number of classes per sample times the samples). A class counts in a sample where one of
            its boxes has a lidar point (nuScenes' valid flag).
        cameras: camera names to load, in this order (None: ``metainfo.cameras``).
        max_sweeps: at most this many previous sweeps per sample (None: all the info lists).
        test_mode: False: every sample must have ``annos`` (labels are loaded).
            True: labels are optional (evaluation, inference, pre-training on
            unlabelled logs); they are loaded when every selected sample has them.
        classes: class names; a label is the index of its name here (handed down from the config's
            ``class_names``; default: the info file's ``metainfo.classes``).
        geometry: the config's :class:`~nsmae.structures.Geometry`, handed down (with ``classes``) to
            each pipeline step that takes it.
        with_nusc_gt: add ``gt_nusc_boxes`` when the dataset has labels; with ``sample_token`` and
            ``ego_translation`` (always present) it is what
            :class:`~nsmae.evaluation.nuscenes.NuScenesMetric` reads (default: ``test_mode``).
    """

    def __init__(self, data_root: str | os.PathLike, ann_file: str | os.PathLike, pipeline: Sequence | None = None,
                 load_interval: int = 1, label_ratio: float | None = None, label_seed: int = 0,
                 class_balanced: bool = False,
                 cameras: Sequence[str] | None = None, max_sweeps: int | None = None, test_mode: bool = False,
                 classes: Sequence[str] | None = None, with_nusc_gt: bool | None = None,
                 geometry: Geometry | Mapping | None = None):
        self.data_root = Path(data_root)
        if not self.data_root.is_dir():
            raise DataError(f"MultiModalDataset: data_root {self.data_root} is not a directory")
        ann = Path(ann_file)
        self.ann_file = ann if ann.is_absolute() else self.data_root / ann
        infos = load_infos(self.ann_file)
        self.metainfo = infos["metainfo"]
        self.data_list = infos["data_list"]
        if int(load_interval) < 1:
            raise ConfigError(f"MultiModalDataset: load_interval must be >= 1, got {load_interval}")
        indices = np.arange(0, len(self.data_list), int(load_interval))
        if label_ratio is not None:
            split = str(self.metainfo.get("split", ""))
            if not split.startswith("train"):
                raise ConfigError(f"MultiModalDataset: label_ratio selects a labelled subset of a train split, but "
                                  f"{self.ann_file} is the {split!r} split")
            indices = indices[label_subset(len(indices), float(label_ratio), int(label_seed))]
        self.indices = indices
        self.label_ratio = label_ratio

        all_cams = list(self.metainfo["cameras"])
        self.cameras = list(all_cams if cameras is None else cameras)
        unknown = [c for c in self.cameras if c not in all_cams]
        if unknown:
            raise ConfigError(f"MultiModalDataset: cameras {unknown} are not in {self.ann_file}'s metainfo.cameras "
                              f"{all_cams}")
        if max_sweeps is not None and int(max_sweeps) < 0:
            raise ConfigError(f"MultiModalDataset: max_sweeps must be >= 0 or None, got {max_sweeps}")
        self.max_sweeps = None if max_sweeps is None else int(max_sweeps)
        self.classes = tuple(self.metainfo["classes"] if classes is None else classes)
        self._label_of = {n: i for i, n in enumerate(self.classes)}
        self.test_mode = bool(test_mode)
        unlabelled = [int(i) for i in self.indices if "annos" not in self.data_list[int(i)]]
        if unlabelled and not self.test_mode:
            i = unlabelled[0]
            raise DataError(f"MultiModalDataset: {self.ann_file}: data_list[{i}] (token "
                            f"{self.data_list[i]['token']!r}) has no 'annos' ({len(unlabelled)} samples lack them); "
                            f"training needs labels. Set test_mode=True for unlabelled data.")
        self.with_labels = not unlabelled
        self.class_balanced = bool(class_balanced)
        if self.class_balanced:
            if not self.with_labels:
                raise ConfigError(f"MultiModalDataset: class_balanced resamples by the labels, but {self.ann_file} "
                                  f"has samples without 'annos'")
            present = []
            for i in self.indices:
                a = self.data_list[int(i)]["annos"]
                pts = np.asarray(a.get("num_lidar_pts", [1] * len(a["gt_names"])), dtype=np.int64)
                present.append([self._label_of[n] for n, k in zip(a["gt_names"], pts) if n in self._label_of
                                and k > 0])
            self.indices = self.indices[class_balanced_indices(present, len(self.classes), int(label_seed))]
        self.with_nusc_gt = self.test_mode if with_nusc_gt is None else bool(with_nusc_gt)
        ctx = {**geometry_context(geometry, "MultiModalDataset"), "classes": self.classes}
        self.geometry = ctx.get("geometry")
        self.pipeline = Compose(pipeline or [], context=ctx)

    def __len__(self) -> int:
        return len(self.indices)

    def __repr__(self) -> str:
        return (f"MultiModalDataset({self.ann_file}, {len(self)} samples, cameras={self.cameras}, "
                f"label_ratio={self.label_ratio}, class_balanced={self.class_balanced}, test_mode={self.test_mode})")

    def _resolve(self, rel: str, field: str) -> str:
        return str(resolve_path(self.data_root, rel, self.ann_file, field))

    def _raw(self, index: int) -> tuple[int, dict]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"MultiModalDataset index {index} out of range for {len(self)} samples")
        j = int(self.indices[index])
        return j, self.data_list[j]

    def get_data_info(self, index: int) -> dict:
        """The raw sample dict of item ``index`` (before the pipeline); keys in the module docstring."""
        j, s = self._raw(index)
        p = f"data_list[{j}]"
        lidar = s["lidar"]
        res: dict = {
            "sample_idx": int(s["sample_idx"]),
            "sample_token": s["token"],
            "scene_token": s["scene_token"],
            "frame_idx": int(s["frame_idx"]),
            "timestamp": float(s["timestamp"]),
            "lidar_path": self._resolve(lidar["path"], f"{p}.lidar.path"),
            "num_features": int(lidar["num_features"]),
            "point_features": list(self.metainfo["point_features"]),
            "intensity_range": tuple(float(v) for v in self.metainfo["intensity_range"]),
            "lidar_sensor2lidar": _f64(lidar["sensor2lidar"]) if "sensor2lidar" in lidar else np.eye(4),
        }
        sweeps = s["sweeps"] if self.max_sweeps is None else s["sweeps"][: self.max_sweeps]
        res["sweeps"] = [
            {"path": self._resolve(sw["path"], f"{p}.sweeps[{k}].path"), "timestamp": float(sw["timestamp"]),
             "sensor2lidar": _f64(sw["sensor2lidar"]),
             **({"num_points": int(sw["num_points"])} if sw.get("num_points") is not None else {})}
            for k, sw in enumerate(sweeps)
        ]
        if lidar.get("num_points") is not None:  # LoadPoints checks the file against it (a cut .bin)
            res["lidar_num_points"] = int(lidar["num_points"])
        cams = [s["cameras"][c] for c in self.cameras]
        res["cam_names"] = list(self.cameras)
        res["img_paths"] = [self._resolve(c["path"], f"{p}.cameras.{name}.path") for c, name in zip(cams, self.cameras)]
        res.update(camera_block([c["cam_intrinsic"] for c in cams], [c["cam2lidar"] for c in cams],
                                [c["cam2ego"] for c in cams], [[c["height"], c["width"]] for c in cams]))
        res.update(pose_block(lidar["lidar2ego"], s["ego2global"]))
        if "map" in s:
            res["map_path"] = self._resolve(s["map"]["path"], f"{p}.map.path")
            res["map_range"] = tuple(float(v) for v in s["map"]["range"])
            res["map_resolution"] = float(s["map"]["resolution"])
            res["map_layers"] = list(self.metainfo["map_layers"])
        if self.with_labels:
            res.update(self._labels(s["annos"]))
        if self.with_nusc_gt and self.with_labels:
            res["gt_nusc_boxes"] = self._nusc_boxes(s, res["lidar2ego"], res["ego2global"])
        if "kitti_calib" in s:  # KITTI: the label frame (rectified camera 0) and P2; KittiMetric labels with them
            geo = kitti_camera_geometry(s["kitti_calib"], f"{p}.kitti_calib")
            res["kitti_lidar2rect"], res["kitti_P2"] = geo["lidar2rect"], geo["P2"]
        if self.with_labels and "kitti" in s.get("annos", {}):
            res["gt_kitti_anno"] = kitti_anno_from_info(s)
        return res

    def _labels(self, annos: dict) -> dict:
        names = np.asarray(annos["gt_names"], dtype=object)
        m = len(names)
        boxes = _f64(annos["gt_boxes"]).reshape(m, 7)
        vel = np.nan_to_num(_f64(annos["gt_velocity"]).reshape(m, 2), nan=0.0)  # unknown (null) -> 0
        labels = np.full(m, -1, dtype=np.int64)
        if m:
            uniq, inverse = np.unique(names.astype(str), return_inverse=True)
            labels = np.array([self._label_of.get(u, -1) for u in uniq], dtype=np.int64)[inverse.reshape(-1)]
        keep = labels >= 0
        boxes[:, 6] = wrap_angle(boxes[:, 6])
        return {
            "gt_bboxes_3d": np.concatenate([boxes, vel], axis=1)[keep].astype(np.float32),
            "gt_labels_3d": labels[keep],
            "gt_names": names[keep],
            "gt_attrs": np.asarray(annos["gt_attrs"], dtype=object)[keep],
            "gt_num_lidar_pts": np.asarray(annos["num_lidar_pts"], dtype=np.int64).reshape(m)[keep],
            "gt_instance_ids": np.asarray(annos["instance_ids"], dtype=object)[keep],
        }

    @staticmethod
    def _nusc_boxes(s: dict, lidar2ego: np.ndarray, ego2global: np.ndarray) -> list[dict]:
        a = s["annos"]
        names = np.asarray(a["gt_names"], dtype=object)
        m = len(names)
        keep = np.isin(names, CLASSES) if m else np.zeros(0, bool)
        boxes = np.concatenate([_f64(a["gt_boxes"]).reshape(m, 7), _f64(a["gt_velocity"]).reshape(m, 2)], axis=1)
        return nusc_gt_boxes(boxes[keep], list(names[keep]), list(np.asarray(a["gt_attrs"], dtype=object)[keep]),
                             np.asarray(a["num_lidar_pts"], dtype=np.int64).reshape(m)[keep], s["token"],
                             lidar2ego, ego2global)

    def get_nusc_gt(self, index: int) -> dict:
        """The nuScenes-style ground truth of item ``index`` for :func:`~nsmae.evaluation.nuscenes.evaluate_nuscenes`.

        Returns ``{"sample_token", "ego_translation": [x, y, z], "gt_nusc_boxes": [box dicts]}``; each box
        has ``translation``, ``size`` (w, l, h), ``rotation`` (w, x, y, z), ``velocity`` (NaN where
        unknown), ``detection_name``, ``attribute_name`` and ``num_pts``, in the global frame (via
        ``lidar2ego`` and ``ego2global``). Only boxes of the ten nuScenes classes are listed.
        """
        _, s = self._raw(index)
        l2e, e2g = _f64(s["lidar"]["lidar2ego"]), _f64(s["ego2global"])
        boxes = self._nusc_boxes(s, l2e, e2g) if "annos" in s else []
        return {"sample_token": s["token"], "ego_translation": e2g[:3, 3].tolist(), "gt_nusc_boxes": boxes}

    def __getitem__(self, index: int) -> dict:
        results = self.get_data_info(index)
        return self.pipeline(results)
