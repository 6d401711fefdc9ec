"""The KITTI object benchmark evaluation: AP_R40 for 2D boxes ('bbox'), BEV and 3D boxes.


This follows the official devkit (``evaluate_object.cpp``) as ported to Python by
second.pytorch / OpenPCDet (``kitti_object_eval_python/eval.py``) and mmdet3d
(``evaluation/functional/kitti_utils/eval.py``), rule for rule:

- Difficulties easy / moderate / hard: a ground truth (GT) box counts when its 2D box
  height is above 40 / 25 / 25 px, its ``occluded`` level at most 0 / 1 / 2 and its
  ``truncated`` fraction at most 0.15 / 0.3 / 0.5; a GT of the class that fails these
  is ignored (it neither needs a detection nor makes one a false positive), and so is a
  GT of the neighbouring class (``Van`` for ``Car``, ``Person_sitting`` for
  ``Pedestrian``). A detection whose 2D height is below the difficulty's minimum is
  ignored. ``DontCare`` regions swallow unmatched detections for the 'bbox' metric
  (intersection over the detection's area above the minimum overlap).
- A detection matches a GT when their overlap is strictly above the class's minimum
  overlap: 0.7 for Car (and Van, Truck), 0.5 for Pedestrian and Cyclist (and
  Person_sitting), the same for 'bbox', 'bev' and '3d'. Score thresholds are picked
  from the sorted scores of the true positives of a greedy highest-score matching
  (``get_thresholds``, 41 sample points); at each threshold the detections are
  re-matched, GT by GT, to the highest-overlap unassigned detection, and true
  positives, false positives and misses are counted.
- AP_R40 = 100 / 40 * sum over threshold positions 1..40 of the precision envelope
  (position 0 excluded). As in the official code, a class and difficulty without any
  counted GT gives 0, and AP_R40 reaches 100 only with at least 41 counted GT (with n
  perfect detections of n GT the score positions are ~n: 1 GT gives 0, 40 GT 97.5).

The only deliberate difference: the rotated overlaps are computed exactly in float64
(:mod:`nsmae.ops.box_iou`) instead of the devkit's float32 GPU kernel, and a threshold
where no detection is counted gets precision 0 where the devkit would produce NaN.

Boxes. KITTI labels are in the rectified camera frame (x right, y down, z forward), with
``location`` the bottom centre, ``dimensions`` (h, w, l) and ``rotation_y`` about the
camera's y axis (0: heading along +x). For 'bev' and '3d' each box is turned into the
nsmae convention ``(x, y, z, dx, dy, dz, yaw)`` in the same frame with relabelled axes
(:func:`nsmae.structures.kitti_to_nsmae_boxes`): ``X = z_cam`` (forward), ``Y = -x_cam`` (left),
``Z = -y_cam`` (up), centre lifted by h/2 to the geometric centre, ``(dx, dy, dz) = (l, w,
h)``, ``yaw = -rotation_y - pi/2``. This is a rotation of the frame, so every overlap is
the one the devkit computes in the camera's x-z plane and along its y axis. (It is not
the Velodyne frame: no calibration is applied.)
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nsmae.errors import DataError
from nsmae.evaluation.base import BaseMetric
from nsmae.evaluation.kitti.format import DIFFICULTIES, KITTI_METRICS, MIN_OVERLAPS, kitti_annos, write_kitti_labels
from nsmae.evaluation.validate import InputProblems, describe, number_type_ok
from nsmae.ops.box_iou import box_iou_3d, box_overlap_bev
from nsmae.registry import METRICS
from nsmae.structures import KITTI_CLASSES, check_kitti_anno, kitti_to_nsmae_boxes, to_numpy

__all__ = ["KITTI_TYPES", "KittiMetric", "check_kitti_annos", "evaluate_kitti"]

#: The object types of KITTI label files (the devkit's readme); the evaluation compares them in lower case.
KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")
_TYPES_LOWER = [t.lower() for t in KITTI_TYPES]
_NUMERIC_KEYS = ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score")

_MIN_HEIGHT = (40, 25, 25)  # px, per difficulty
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.3, 0.5)
_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}  # class -> neighbour, whose GT are ignored
_N_SAMPLE_PTS = 41
_NO_DETECTION = -10000000.0


# ------------------------------------------------------------------------------------ overlaps
def _image_overlap(boxes: np.ndarray, query: np.ndarray, over_boxes_area: bool = False) -> np.ndarray:
    """(N, K) IoU of (N, 4) and (K, 4) ``(x1, y1, x2, y2)`` boxes, or intersection / area of ``boxes``."""
    iw = np.minimum(boxes[:, None, 2], query[None, :, 2]) - np.maximum(boxes[:, None, 0], query[None, :, 0])
    ih = np.minimum(boxes[:, None, 3], query[None, :, 3]) - np.maximum(boxes[:, None, 1], query[None, :, 1])
    hit = (iw > 0) & (ih > 0)
    inter = np.where(hit, iw * ih, 0.0)
    area_b = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    if over_boxes_area:
        denom = np.broadcast_to(area_b[:, None], inter.shape)
    else:
        area_q = (query[:, 2] - query[:, 0]) * (query[:, 3] - query[:, 1])
        denom = area_b[:, None] + area_q[None, :] - inter
    return np.where(hit, inter / np.where(hit, denom, 1.0), 0.0)


def _frame_overlaps(
    gt_annos: Sequence[dict], dt_annos: Sequence[dict], metric: str, relevant: set[str]
) -> list[np.ndarray]:
    """Per frame, the (num_dt, num_gt) overlaps for ``metric``.

    Only pairs with a GT whose (lower-case) name is in ``relevant`` are computed, the
    others (never looked at by the matching) are 0; every detection takes part, since a
    low detection of any class is an ignored detection that can absorb a GT. The rotated
    overlaps of all frames go to the box kernel at once, as aligned pairs.
    """
    n_dt = np.array([len(a["name"]) for a in dt_annos], dtype=np.int64)
    n_gt = np.array([len(a["name"]) for a in gt_annos], dtype=np.int64)
    if metric == "bbox":
        return [_image_overlap(dt["bbox"], gt["bbox"]) for dt, gt in zip(dt_annos, gt_annos)]

    def boxes(annos):
        if not annos:
            return np.zeros((0, 7))
        return kitti_to_nsmae_boxes(
            np.concatenate([a["location"] for a in annos]),
            np.concatenate([a["dimensions"] for a in annos]),
            np.concatenate([a["rotation_y"] for a in annos]),
        )

    dt_boxes, gt_boxes = boxes(dt_annos), boxes(gt_annos)
    gt_names = np.concatenate([a["name"] for a in gt_annos]).astype(str) if gt_annos else np.zeros(0, str)
    gt_rel = np.isin(np.char.lower(gt_names), sorted(relevant))
    # Every (dt, gt) pair of every frame, frame by frame, dt-major.
    pairs = n_dt * n_gt
    frame = np.repeat(np.arange(len(pairs)), pairs)
    local = np.arange(pairs.sum()) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    dt_idx = np.repeat(np.cumsum(n_dt) - n_dt, pairs) + local // np.maximum(n_gt[frame], 1)
    gt_idx = np.repeat(np.cumsum(n_gt) - n_gt, pairs) + local % np.maximum(n_gt[frame], 1)
    values = np.zeros(len(local))
    keep = np.nonzero(gt_rel[gt_idx])[0]
    if keep.size:
        a = torch.from_numpy(dt_boxes[dt_idx[keep]])
        b = torch.from_numpy(gt_boxes[gt_idx[keep]])
        if metric == "bev":
            values[keep] = box_overlap_bev(a, b, mode="iou", aligned=True).numpy()
        else:
            values[keep] = box_iou_3d(a, b, aligned=True).numpy()
    splits = np.split(values, np.cumsum(pairs)[:-1])
    return [v.reshape(d, g) for v, d, g in zip(splits, n_dt, n_gt)]


# ---------------------------------------------------------------------------------- validation
def _type_problem(value: Any) -> str | None:
    """What is wrong with the element types of an annotation's numeric field, or None.

    ``astype(float64)`` turns the strings ``"1"`` and the booleans of a hand-made annotation into numbers
    without a word, so the types are checked first: a NumPy array or tensor by its dtype, a (nested) list by
    the set of its elements' types.
    """
    if isinstance(value, (list, tuple)):
        try:
            items = np.asarray(value, dtype=object).ravel().tolist()
        except ValueError:  # ragged: the shape check says so
            return None
        bad = [v for v in items if not number_type_ok(type(v))]
        if not bad:
            return None
        return f"got {describe(value)}, whose element {describe(bad[0], kind=True)} is not a number; expected numbers"
    arr = to_numpy(value, None)
    if arr.dtype.kind in "iuf":
        return None
    if arr.dtype.kind == "O":
        return _type_problem(arr.tolist())
    shown = describe(arr.ravel()[:4].tolist()) + ("..." if arr.size > 4 else "")
    return f"got {shown} of dtype {arr.dtype}; expected numbers, not strings or booleans"


def check_kitti_annos(
    annos: Sequence[Any],
    prediction: bool,
    where: Callable[[int], str],
    locate: Callable[[int, int], str] | None = None,
    problems: InputProblems | None = None,
) -> list[dict[str, np.ndarray]] | None:
    """Validate frames of KITTI labels; every problem is noted, not just the first.

    On top of :func:`nsmae.structures.check_kitti_anno` (keys, shapes, finite values), as the devkit's
    reader needs them: numeric fields hold numbers (not strings or booleans), ``name`` is a KITTI object type
    (:data:`KITTI_TYPES`, any case as the evaluation compares them; a prediction is never ``DontCare``), the
    ``dimensions`` (h, w, l) of every object but a ``DontCare`` region are > 0, and a prediction's score is
    above the devkit's no-detection value (-1e7), below which a detection would silently not count. Scores
    need not be in [0, 1]: the KITTI devkit only ranks them.

    Args:
        annos: one annotation per frame (the :func:`nsmae.structures.read_kitti_label` layout).
        prediction: detections (``score`` needed) or ground truth.
        where: frame index -> how messages name the frame (a file, ``dt_annos[3]``).
        locate: (frame index, object row) -> how messages name an object (``path:line``); default
            ``"<where>, object <row>"``.
        problems: where to note problems; None raises them here.
    Returns:
        The checked annotations (float64 / int64 / str arrays), or None when a problem was noted.
    """
    own = problems is None
    problems = InputProblems("the KITTI labels") if problems is None else problems
    before = problems.total
    locate = locate or (lambda i, r: f"{where(i)}, object {r}")
    checked: list[dict[str, np.ndarray] | None] = []
    for i, anno in enumerate(annos):
        bad_types = False
        if isinstance(anno, Mapping):
            for key in _NUMERIC_KEYS:
                problem = _type_problem(anno[key]) if key in anno else None
                if problem:
                    problems.add(f"{where(i)}: field {key!r}: {problem}")
                    bad_types = True
        try:
            checked.append(None if bad_types else check_kitti_anno(anno, where(i), prediction=prediction))
        except DataError as e:
            problems.add(str(e))
            checked.append(None)
    good = [i for i, a in enumerate(checked) if a is not None]
    if good:
        frame = np.concatenate([np.full(len(checked[i]["name"]), i) for i in good])
        row = np.concatenate([np.arange(len(checked[i]["name"])) for i in good])
        names = np.concatenate([checked[i]["name"] for i in good]).astype(str)
        lower = np.char.lower(names)
        dims = np.concatenate([checked[i]["dimensions"] for i in good]).reshape(-1, 3)
        unknown = ~np.isin(lower, _TYPES_LOWER) | ((lower == "dontcare") if prediction else False)
        bad_dims = ~unknown & (lower != "dontcare") & ~(dims > 0).all(1)
        for j in np.flatnonzero(unknown).tolist():
            what = (f"{describe(str(names[j]))}, an unlabelled region of the ground truth, not a detection"
                    if lower[j] == "dontcare" else f"{describe(str(names[j]))}, not a KITTI object type")
            kinds = [t for t in KITTI_TYPES if not (prediction and t == "DontCare")]
            problems.add(f"{locate(int(frame[j]), int(row[j]))}: field 'name' (the type, column 1) is {what}; "
                         f"expected one of {kinds} (any case)")
        for j in np.flatnonzero(bad_dims).tolist():
            problems.add(f"{locate(int(frame[j]), int(row[j]))}: field 'dimensions' (height, width, length: columns "
                         f"9-11) is {describe(dims[j].tolist())}; expected sizes > 0 in metres")
        if prediction:
            scores = np.concatenate([checked[i]["score"] for i in good])
            for j in np.flatnonzero(scores <= _NO_DETECTION).tolist():
                problems.add(f"{locate(int(frame[j]), int(row[j]))}: field 'score' (column 16) is {scores[j]:g}; "
                             f"expected a score above {_NO_DETECTION:g}, the devkit's value for no detection")
    if problems.total > before:
        if own:
            problems.raise_if_any()
        return None
    return checked


# ------------------------------------------------------------------------------------ matching
def _clean_data(gt: dict, dt: dict, cls: str, difficulty: int):
    """The devkit's ``clean_data`` for one frame.

    Returns ``ignored_gt`` (G,) int: 0 counted, 1 ignored (neighbouring class, or the class
    outside the difficulty), -1 other class; ``ignored_dt`` (D,) int: 0 counted, 1 ignored
    (2D height below the minimum, any class), -1 other class; ``dontcare`` (C, 4) boxes.
    """
    cls = cls.lower()
    gt_names = np.char.lower(gt["name"].astype(str))
    height = gt["bbox"][:, 3] - gt["bbox"][:, 1]
    same = gt_names == cls
    neighbour = (gt_names == _NEIGHBOUR[cls]) if cls in _NEIGHBOUR else np.zeros_like(same)
    outside = (
        (gt["occluded"] > _MAX_OCCLUSION[difficulty])
        | (gt["truncated"] > _MAX_TRUNCATION[difficulty])
        | (height <= _MIN_HEIGHT[difficulty])
    )
    ignored_gt = np.where(same & ~outside, 0, np.where(neighbour | (same & outside), 1, -1))
    dontcare = gt["bbox"][gt["name"] == "DontCare"]
    dt_height = np.abs(dt["bbox"][:, 3] - dt["bbox"][:, 1])
    dt_same = np.char.lower(dt["name"].astype(str)) == cls
    ignored_dt = np.where(dt_height < _MIN_HEIGHT[difficulty], 1, np.where(dt_same, 0, -1))
    return ignored_gt, ignored_dt, dontcare


def _true_positive_scores(
    overlaps: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_dt: np.ndarray,
    scores: np.ndarray,
    min_overlap: float,
) -> list[float]:
    """``compute_statistics_jit(compute_fp=False)``: scores of the true positives of the greedy matching.

    GT by GT (in order), the unassigned detection of highest score (first on ties) among
    those with overlap above ``min_overlap`` is assigned; it is a true positive when
    neither it nor the GT is ignored. Inputs hold only entries with ignored != -1.
    """
    assigned = np.zeros(len(scores), dtype=bool)
    eligible = (overlaps > min_overlap) & (scores > _NO_DETECTION)[:, None]
    out = []
    for i in range(overlaps.shape[1]):
        cand = eligible[:, i] & ~assigned
        if not cand.any():
            continue
        j = int(np.argmax(np.where(cand, scores, -np.inf)))
        assigned[j] = True
        if ignored_gt[i] == 0 and ignored_dt[j] == 0:
            out.append(float(scores[j]))
    return out


def _counts(
    overlaps: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_dt: np.ndarray,
    scores: np.ndarray,
    in_dontcare: np.ndarray,
    min_overlap: float,
    thresholds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``compute_statistics_jit(compute_fp=True)`` at every threshold at once: (T,) tp, fp, fn.

    At threshold t the detections with score >= t take part. GT by GT (in order), the
    unassigned counted detection of highest overlap (first on ties) above ``min_overlap``
    is assigned, else the first such ignored detection. A counted GT is a true positive
    when it got a counted detection, a miss when it got none. Unassigned counted
    detections are false positives unless ``in_dontcare``. Inputs hold only entries with
    ignored != -1; ``in_dontcare`` (D,) bool.
    """
    above = scores[None, :] >= thresholds[:, None]  # (T, D)
    assigned = np.zeros_like(above)
    counted, low = ignored_dt == 0, ignored_dt == 1
    tp = np.zeros(len(thresholds), dtype=np.int64)
    fn = np.zeros_like(tp)
    if len(scores) == 0:  # nothing to assign: every counted GT is missed
        return tp, tp.copy(), fn + int((ignored_gt == 0).sum())
    for i in range(overlaps.shape[1]):
        ov = overlaps[:, i]
        cand = above & ~assigned & (ov > min_overlap)[None, :]
        cand_counted = cand & counted[None, :]
        cand_low = cand & low[None, :]
        has_counted, has_low = cand_counted.any(axis=1), cand_low.any(axis=1)
        j = np.where(
            has_counted,
            np.argmax(np.where(cand_counted, ov[None, :], -np.inf), axis=1),
            np.argmax(cand_low, axis=1),
        )
        found = has_counted | has_low
        rows = np.nonzero(found)[0]
        assigned[rows, j[rows]] = True
        if ignored_gt[i] == 0:
            tp += has_counted
            fn += ~found
    fp = (above & ~assigned & (counted & ~in_dontcare)[None, :]).sum(axis=1)
    return tp, fp, fn


def _get_thresholds(scores: list[float], num_gt: int) -> np.ndarray:
    """The devkit's ``get_thresholds``: up to ~41 scores spread evenly over recall."""
    scores_desc = sorted(scores, reverse=True)
    current_recall = 0.0
    out = []
    last = len(scores_desc) - 1
    for i, score in enumerate(scores_desc):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < last else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < last:
            continue
        out.append(score)
        current_recall += 1 / (_N_SAMPLE_PTS - 1.0)
    return np.array(out, dtype=np.float64)


def _ap_r40(tp: np.ndarray, fp: np.ndarray) -> float:
    """AP_R40 in percent from the (T,) counts at the thresholds."""
    precision = np.zeros(max(_N_SAMPLE_PTS, len(tp)))
    denom = tp + fp
    precision[: len(tp)] = np.where(denom > 0, tp / np.maximum(denom, 1), 0.0)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(envelope[1:_N_SAMPLE_PTS].sum() / (_N_SAMPLE_PTS - 1) * 100)


def _class_ap(
    dt_annos: Sequence[dict],
    overlaps: list[np.ndarray],
    cleaned: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    cls: str,
    metric: str,
) -> float:
    """AP_R40 of one class, difficulty (``cleaned``: :func:`_clean_data` per frame) and metric."""
    min_overlap = MIN_OVERLAPS[cls]
    frames = []
    num_valid_gt = 0
    for dt, ov, (ignored_gt, ignored_dt, dontcare) in zip(dt_annos, overlaps, cleaned):
        g, d = ignored_gt != -1, ignored_dt != -1
        if not g.any() and not d.any():
            continue
        num_valid_gt += int((ignored_gt == 0).sum())
        in_dc = np.zeros(int(d.sum()), dtype=bool)
        if metric == "bbox" and len(dontcare):
            in_dc = (_image_overlap(dt["bbox"][d], dontcare, over_boxes_area=True) > min_overlap).any(axis=1)
        frames.append((ov[np.ix_(d, g)], ignored_gt[g], ignored_dt[d], dt["score"][d], in_dc))
    scores: list[float] = []
    for ov, ig, idt, sc, _ in frames:
        scores += _true_positive_scores(ov, ig, idt, sc, min_overlap)
    if not scores:
        return 0.0
    thresholds = _get_thresholds(scores, num_valid_gt)
    tp = np.zeros(len(thresholds), dtype=np.int64)
    fp = np.zeros_like(tp)
    for ov, ig, idt, sc, in_dc in frames:
        t, f, _ = _counts(ov, ig, idt, sc, in_dc, min_overlap, thresholds)
        tp += t
        fp += f
    return _ap_r40(tp, fp)


def evaluate_kitti(
    gt_annos: Sequence[Mapping[str, Any]],
    dt_annos: Sequence[Mapping[str, Any]],
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
) -> dict[str, dict[str, list[float]]]:
    """KITTI AP_R40 (percent) per class, metric and difficulty, as the official devkit computes it.

    Args:
        gt_annos: one dict per frame in the :func:`read_kitti_label` layout (``DontCare``
            entries included).
        dt_annos: one dict per frame, the same layout plus ``score`` (N,) (``truncated``,
            ``occluded`` and ``alpha`` are optional); a frame without detections has
            empty arrays.
        classes: any of ``MIN_OVERLAPS`` (Car, Pedestrian, Cyclist, Van, Person_sitting,
            Truck).

    Returns:
        ``{class: {"bbox": [easy, moderate, hard], "bev": [...], "3d": [...]}}``.
    Raises:
        DataError: the frame counts differ, an unknown class, or malformed annotations
            (:func:`check_kitti_annos`: every problem of every frame in one error).
    """
    if len(gt_annos) != len(dt_annos):
        raise DataError(
            f"evaluate_kitti: {len(gt_annos)} ground-truth frames but {len(dt_annos)} prediction frames"
        )
    unknown = [c for c in classes if c not in MIN_OVERLAPS]
    if unknown:
        raise DataError(f"evaluate_kitti: unknown classes {unknown}; supported: {sorted(MIN_OVERLAPS)}")
    problems = InputProblems("gt_annos and dt_annos")
    gts = check_kitti_annos(gt_annos, False, lambda i: f"gt_annos[{i}]", problems=problems)
    dts = check_kitti_annos(dt_annos, True, lambda i: f"dt_annos[{i}]", problems=problems)
    problems.raise_if_any()
    relevant = {c.lower() for c in classes} | {
        _NEIGHBOUR[c.lower()] for c in classes if c.lower() in _NEIGHBOUR
    }
    overlaps = {metric: _frame_overlaps(gts, dts, metric, relevant) for metric in KITTI_METRICS}
    result = {c: {metric: [0.0] * len(DIFFICULTIES) for metric in KITTI_METRICS} for c in classes}
    for c in classes:
        for d in range(len(DIFFICULTIES)):
            cleaned = [_clean_data(gt, dt, c, d) for gt, dt in zip(gts, dts)]
            for metric in KITTI_METRICS:
                result[c][metric][d] = _class_ap(dts, overlaps[metric], cleaned, c, metric)
    return result


# -------------------------------------------------------------------------------------- metric
@METRICS.register_module()
class KittiMetric(BaseMetric):
    """KITTI AP_R40 (percent) of a detector's predictions against ground-truth KITTI annotations.

    ``process(batch, predictions)`` reads, per sample i, the ground truth ``batch[gt_key][i]``: a dict in the
    :func:`nsmae.structures.read_kitti_label` layout (numpy arrays, lists or tensors of ``name``,
    ``truncated``, ``occluded``, ``alpha``, ``bbox`` (N, 4) image boxes in px, camera-frame bottom-centre
    ``location`` (N, 3), ``dimensions`` (N, 3) (h, w, l), ``rotation_y`` (N,), its ``DontCare`` entries
    included), and the detector's ``predictions[i]``: ``boxes_3d`` (K, >=7) in the sample's lidar frame,
    ``scores_3d`` (K,), ``labels_3d`` (K,) indices into ``classes``, which it turns into KITTI labels with the
    batch's calibration (:func:`~nsmae.evaluation.kitti.format.kitti_annos`: ``kitti_lidar2rect`` /
    ``kitti_P2``, else camera 0). ``compute_metrics`` returns flat keys ``{class}_{metric}_{difficulty}``
    (AP_R40 in percent), e.g. ``Car_3d_moderate``; ``format_results`` writes the predicted label files.

    Args:
        classes: the class names the predicted labels index (the config's class list), all scored (see
            ``MIN_OVERLAPS``).
        gt_key: the batch key of the list of per-sample ground-truth annotations.
        prefix: optional prefix of every metric name.
    """

    def __init__(
        self,
        classes: Sequence[str] = KITTI_CLASSES,
        gt_key: str = "gt_kitti_anno",
        prefix: str | None = None,
    ):
        super().__init__(prefix=prefix)
        unknown = [c for c in classes if c not in MIN_OVERLAPS]
        if unknown:
            raise DataError(f"KittiMetric: unknown classes {unknown}; supported: {sorted(MIN_OVERLAPS)}")
        self.classes = tuple(classes)
        self.gt_key = gt_key

    def process(self, batch: dict, predictions: list) -> None:
        if self.gt_key not in batch:
            raise DataError(f"KittiMetric: the batch has no {self.gt_key!r}; it has {sorted(batch)}")
        gts = batch[self.gt_key]
        if len(gts) != len(predictions):
            raise DataError(
                f"KittiMetric: batch[{self.gt_key!r}] has {len(gts)} samples but there are "
                f"{len(predictions)} predictions"
            )
        names = batch.get("sample_token", batch.get("sample_idx"))
        names = names.tolist() if hasattr(names, "tolist") else names  # sample_idx may be a tensor
        names = [str(n) for n in names] if names is not None else [str(len(self.results) + i) for i in range(len(gts))]
        problems = InputProblems(f"KittiMetric: the batch of samples {names}")
        gt_checked = check_kitti_annos(gts, False, lambda i: f"KittiMetric: sample {names[i]!r}, "
                                       f"batch[{self.gt_key!r}][{i}]", problems=problems)
        dt_checked = check_kitti_annos(kitti_annos(batch, predictions, self.classes), True,
                                       lambda i: f"KittiMetric: sample {names[i]!r}, predictions[{i}]",
                                       problems=problems)
        problems.raise_if_any()
        for name, gt, dt in zip(names, gt_checked, dt_checked):
            self.results.append({"name": name, "gt": gt, "dt": dt})

    def compute_metrics(self, results: list) -> dict[str, float]:
        ap = evaluate_kitti([r["gt"] for r in results], [r["dt"] for r in results], self.classes)
        return {
            f"{cls}_{metric}_{diff}": value
            for cls, per_metric in ap.items()
            for metric, values in per_metric.items()
            for diff, value in zip(DIFFICULTIES, values)
        }

    def format_results(self, results: list, out: str | os.PathLike) -> str:
        """Write the predicted labels of ``results`` as ``<stem>_kitti/<sample>.txt`` beside ``out``."""
        out = Path(out)
        folder = write_kitti_labels(out.with_name(out.stem + "_kitti"), {r["name"]: r["dt"] for r in results})
        return f"KITTI labels written to {folder}/"
