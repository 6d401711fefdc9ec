"""The nuScenes detection formats: the submission and ground-truth JSON, and the submission boxes of a batch.

Inputs, both in the nuScenes global frame (metres, m/s, quaternions (w, x, y, z)):

* predictions, the submission format::

    {"meta": {"use_camera": bool, ...},   # required by the command line, as by the devkit
     "results": {sample_token: [{"sample_token": str, "translation": [x, y, z],
                                 "size": [w, l, h], "rotation": [w, x, y, z],
                                 "velocity": [vx, vy], "detection_name": str,
                                 "detection_score": float, "attribute_name": str}, ...]}}

* ground truth::

    {"samples": {sample_token: {"ego_translation": [x, y, z]}},
     "results": {sample_token: [boxes as above without "detection_score",
                                with "num_pts" (lidar + radar points in the box)]}}

  Every sample to evaluate is listed in ``samples``; ``results`` may leave out
  samples without boxes. A GT velocity may be NaN or null (the devkit's
  database gives NaN for single-frame annotations); its velocity error is then
  ignored, as the devkit does.

Validation (:func:`parse_evaluation_input`, the devkit's ``DetectionBox`` and ``load_prediction`` rules and a
few more): every box has all fields; ``translation``, ``size``, ``rotation``, ``velocity`` are lists of 3, 3,
4, 2 numbers -- JSON numbers, not strings (``"1"``) or booleans (``true``) --, finite (a GT velocity may be
NaN / null), sizes > 0, a unit quaternion (tolerance 1e-3); ``detection_name`` is one of the ten classes,
``attribute_name`` is "" or an attribute of the box's class (vehicle.* for the vehicles, cycle.* for bicycle
and motorcycle, pedestrian.* for pedestrian; barriers and traffic cones have none); ``detection_score`` is a
number in [0, 1] and ``num_pts`` an integer >= 0; ``sample_token`` equals the key the box is listed under. A
sample has at most ``max_boxes_per_sample`` (500) predictions. The submission's samples are exactly the
ground truth's (the devkit asserts it): a sample without detections is listed with an empty list; an empty
``results`` is an error, and so is a ground truth without samples. ``meta``, when present, is an object whose
``use_*`` flags are booleans; the command line requires it, as the devkit does. Every problem found is
reported at once, in one :class:`~nsmae.evaluation.validate.InputDataError` (a
:class:`~nsmae.errors.DataError`; the first 20 listed, all counted), each naming the input, the sample token,
the box index, the field, the value and what was expected. Valid input costs one vectorised pass.

:func:`submission_boxes` makes the submission boxes of a detector's lidar-frame predictions
(:func:`nsmae.structures.lidar_boxes_to_nusc` with the batch's ``sample_token``, ``lidar2ego`` and
``ego2global``); :func:`submission` wraps them into the file ``test.py --out`` writes as ``<stem>_nusc.json``.

The yaw of a quaternion is the devkit's ``quaternion_yaw``: the heading of the
rotated x axis, ``atan2(R[1, 0], R[0, 0])`` of the normalised quaternion.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.evaluation.validate import InputProblems, describe, number_type_ok
from nsmae.structures import ATTRIBUTES, CLASSES, lidar_boxes_to_nusc

__all__ = [
    "TP_METRICS",
    "TP_SHORT_NAMES",
    "SUBMISSION_META",
    "BoxSet",
    "check_meta",
    "parse_boxes",
    "parse_evaluation_input",
    "parse_gt_samples",
    "submission_boxes",
    "submission",
    "format_table",
]

#: The five true-positive error metrics, with the devkit's names.
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
#: Their class means' names in the devkit's summary (mATE ... mAAE).
TP_SHORT_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE",
                  "attr_err": "mAAE"}
#: The ``meta`` of the submissions written here (the sensors a camera + lidar detector uses).
SUBMISSION_META = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False,
                   "use_external": False}

_QUAT_TOL = 1e-3  # allowed | ||q|| - 1 |
_CLASS_INDEX = {n: i for i, n in enumerate(CLASSES)}
# Attributes only need to be told apart (a match's attribute is right or wrong), so their order is irrelevant.
_ATTR_INDEX = {"": -1, **{n: i for i, n in enumerate(ATTRIBUTES)}}
_VECTOR_FIELDS = (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2))
_VECTOR_NAMES = tuple(f for f, _ in _VECTOR_FIELDS)
#: Length and meaning of each vector field, as the messages say it.
_VECTOR_MEANING = {"translation": (3, "x, y, z in metres, global frame"), "size": (3, "w, l, h in metres"),
                   "rotation": (4, "a unit quaternion w, x, y, z"), "velocity": (2, "vx, vy in m/s, global frame"),
                   "ego_translation": (3, "the ego position x, y, z in metres, global frame")}
_BOX_FIELDS = {
    False: ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
            "attribute_name"),
    True: ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "num_pts",
           "attribute_name"),
}
#: The attribute family of each class (the devkit's categories: vehicles, cycles, pedestrians; barriers and
#: traffic cones have none). Any class may have the empty attribute "".
_ATTRIBUTE_FAMILY = {"car": "vehicle.", "truck": "vehicle.", "construction_vehicle": "vehicle.", "bus": "vehicle.",
                     "trailer": "vehicle.", "motorcycle": "cycle.", "bicycle": "cycle.", "pedestrian": "pedestrian."}


def _class_attributes(name: str) -> list[str]:
    """The attributes a box of class ``name`` may have besides ""."""
    family = _ATTRIBUTE_FAMILY.get(name)
    return [a for a in ATTRIBUTES if family is not None and a.startswith(family)]


#: ``_ATTR_OK[class, attr + 1]``: whether a class may have an attribute (column 0: "").
_ATTR_OK = np.array([[True] + [a in _class_attributes(n) for a in ATTRIBUTES] for n in CLASSES])
_PREDICTION_KEYS = ("boxes_3d", "scores_3d", "labels_3d")


# --------------------------------------------------------------------------- parsing
@dataclass
class BoxSet:
    """A flat set of boxes; row i belongs to sample ``sample[i]`` (index into the GT's sample list)."""

    sample: np.ndarray  # (N,) int64
    cls: np.ndarray  # (N,) int64 index into CLASSES
    xy: np.ndarray  # (N, 2) BEV centre, m
    size: np.ndarray  # (N, 3) w, l, h, m
    yaw: np.ndarray  # (N,) rad
    vel: np.ndarray  # (N, 2) m/s (GT may be NaN)
    attr: np.ndarray  # (N,) int64 index into ATTRIBUTES, -1 for ""
    score: np.ndarray  # (N,) detection score (GT: -1)
    ego_dist: np.ndarray  # (N,) BEV distance to the sample's ego position, m
    num_pts: np.ndarray  # (N,) GT points in the box (predictions: -1)

    def subset(self, keep: np.ndarray) -> BoxSet:
        return BoxSet(**{k: v[keep] for k, v in self.__dict__.items()})


def _where(source: str, token: str, index: int, field: str | None = None) -> str:
    return f"{source}: sample {token!r}, box {index}" + (f", field {field!r}" if field else "")


def _vector_problem(value: Any, field: str, is_gt: bool) -> str | None:
    """What is wrong with the value of a vector field of one box (``_VECTOR_FIELDS``), or None."""
    n, meaning = _VECTOR_MEANING[field]
    allow_unknown = is_gt and field == "velocity"  # the devkit's GT velocity is NaN (JSON null) where unknown
    if not isinstance(value, (list, tuple, np.ndarray)) or (isinstance(value, np.ndarray) and value.ndim != 1):
        return f"got {describe(value)}; expected a list of {n} numbers ({meaning})"
    if len(value) != n:
        return f"got {describe(_plain(value))} ({len(value)} elements); expected a list of {n} numbers ({meaning})"
    for k, v in enumerate(value):
        if not (number_type_ok(type(v)) or (allow_unknown and v is None)):
            return (f"got {describe(_plain(value))}, whose element {k} is {describe(v, kind=True)}; expected a "
                    f"list of {n} numbers ({meaning})")
    arr = np.array([math.nan if v is None else v for v in value], dtype=np.float64)
    finite = np.isfinite(arr) | (np.isnan(arr) if allow_unknown else False)
    if not finite.all():
        unknown = " or NaN / null (unknown)" if allow_unknown else ""
        return f"got {describe(_plain(value))}; expected {n} finite numbers{unknown} ({meaning})"
    if field == "size" and not (arr > 0).all():
        return f"got {describe(_plain(value))}; expected {n} sizes > 0 ({meaning})"
    if field == "rotation" and abs(float(np.linalg.norm(arr)) - 1.0) > _QUAT_TOL:
        return (f"got {describe(_plain(value))}, whose norm is {np.linalg.norm(arr):.6g}; expected a unit "
                f"quaternion (w, x, y, z), norm 1 within {_QUAT_TOL}")
    return None


def _plain(value: Any) -> Any:
    """A field's value as plain Python (lists), for :func:`describe`."""
    return value.tolist() if isinstance(value, np.ndarray) else list(value) if isinstance(value, tuple) else value


def _box_problems(box: Any, source: str, token: str, index: int, is_gt: bool) -> list[str]:
    """Every problem of one box dict (the slow path: only boxes the vectorised checks rejected come here)."""
    if not isinstance(box, Mapping):
        return [f"{_where(source, token, index)}: got {describe(box)}; expected a box object with the fields "
                f"{list(_BOX_FIELDS[is_gt])}"]
    out = []
    missing = [f for f in _BOX_FIELDS[is_gt] if f not in box]
    if missing:
        names = f"field {missing[0]!r}" if len(missing) == 1 else "fields " + ", ".join(map(repr, missing))
        out.append(f"{_where(source, token, index)}, {names}: missing (the box has {sorted(map(str, box))})")
    if "sample_token" in box and box["sample_token"] != token:
        out.append(f"{_where(source, token, index, 'sample_token')}: got {describe(box['sample_token'])}, but the "
                   f"box is listed under sample {token!r}; expected {token!r}")
    for field, _ in _VECTOR_FIELDS:
        problem = _vector_problem(box[field], field, is_gt) if field in box else None
        if problem:
            out.append(f"{_where(source, token, index, field)}: {problem}")
    name = box.get("detection_name")
    cls = _CLASS_INDEX.get(name) if isinstance(name, str) else None
    if "detection_name" in box and cls is None:
        out.append(f"{_where(source, token, index, 'detection_name')}: got {describe(name)}, an unknown class; "
                   f"expected one of {list(CLASSES)}")
    attr = box.get("attribute_name")
    if "attribute_name" in box:
        if not isinstance(attr, str) or attr not in _ATTR_INDEX:
            out.append(f"{_where(source, token, index, 'attribute_name')}: got {describe(attr)}, an unknown "
                       f"attribute; expected '' or one of {list(ATTRIBUTES)}")
        elif cls is not None and not _ATTR_OK[cls, _ATTR_INDEX[attr] + 1]:
            allowed = _class_attributes(name)
            expected = f"'' or one of {allowed}" if allowed else f"'' (a {name} has no attribute)"
            out.append(f"{_where(source, token, index, 'attribute_name')}: got {describe(attr)}, which is not an "
                       f"attribute of a {name}; expected {expected}")
    field = "num_pts" if is_gt else "detection_score"
    if field in box:
        value = box[field]
        ok = number_type_ok(type(value)) and math.isfinite(value)
        if is_gt:
            ok = ok and value >= 0 and value == int(value)
            expected = "an integer >= 0 (the lidar and radar points in the box)"
        else:
            ok = ok and 0.0 <= value <= 1.0
            expected = "a finite number in [0, 1]"
        if not ok:
            out.append(f"{_where(source, token, index, field)}: got {describe(value, kind=True)}; expected {expected}")
    return out


def _fast_parse(flat: list, tokens_flat: list[str], is_gt: bool) -> dict[str, np.ndarray] | None:
    """Arrays of all boxes at once, or None when some box is malformed (a missing key, a wrong type or length).

    Each field's values are gathered once, in C: their lengths and the set of their types are checked (a
    string or a boolean among the numbers, which NumPy would turn into a number, sends the boxes to the slow
    path) and ``np.fromiter`` converts them, which is faster than ``np.array`` of the nested lists and pays
    for the type check.
    """
    n = len(flat)
    extra = "num_pts" if is_gt else "detection_score"
    try:
        if [b["sample_token"] for b in flat] != tokens_flat:
            return None
        cols = {f: [b[f] for b in flat] for f in (*_VECTOR_NAMES, extra)}
        if n and any(set(map(len, cols[f])) != {k} for f, k in _VECTOR_FIELDS):
            return None
        types = set(map(type, chain.from_iterable(chain.from_iterable(cols[f] for f in _VECTOR_NAMES))))
        types.update(map(type, cols[extra]))
        if not all(number_type_ok(t) or (is_gt and t is type(None)) for t in types):
            return None
        out = {f: np.fromiter(chain.from_iterable(cols[f]), np.float64, count=n * k).reshape(n, k)
               for f, k in _VECTOR_FIELDS}
        out[extra] = np.fromiter(cols[extra], np.float64, count=n)
        out["cls"] = np.array([_CLASS_INDEX[b["detection_name"]] for b in flat], dtype=np.int64)
        out["attr"] = np.array([_ATTR_INDEX[b["attribute_name"]] for b in flat], dtype=np.int64)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        return None
    return out


def _bad_rows(a: dict[str, np.ndarray], is_gt: bool) -> np.ndarray:
    """Rows of parsed boxes that ``_box_problems`` rejects (the same rules, vectorised)."""
    bad = ~np.isfinite(a["translation"]).all(1)
    bad |= ~np.isfinite(a["size"]).all(1) | ~(a["size"] > 0).all(1)
    bad |= ~np.isfinite(a["rotation"]).all(1) | (np.abs(np.linalg.norm(a["rotation"], axis=1) - 1.0) > _QUAT_TOL)
    vel_ok = np.isfinite(a["velocity"]) | (np.isnan(a["velocity"]) if is_gt else False)
    bad |= ~vel_ok.all(1)
    if is_gt:
        n = a["num_pts"]
        bad |= ~np.isfinite(n) | (n != np.round(n)) | ~(n >= 0)
    else:
        s = a["detection_score"]
        bad |= ~((s >= 0.0) & (s <= 1.0))  # NaN fails both
    bad |= ~_ATTR_OK[a["cls"], a["attr"] + 1]
    return bad


def _quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of quaternions (N, 4) (w, x, y, z): heading of the rotated x axis, as the devkit computes it."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)


def parse_boxes(results: Any, source: str, sample_index: dict[str, int], ego_xy: np.ndarray, is_gt: bool,
                max_boxes: int | None, problems: InputProblems | None = None) -> BoxSet | None:
    """Validate and flatten a ``{sample_token: [box, ...]}`` dict into arrays.

    Valid input (the common case, and every in-process evaluation) costs one vectorised pass; only the boxes
    that pass rejects are looked at one by one, to say what is wrong with each.

    Args:
        results: the ``results`` of a submission or of the ground truth.
        source: the input as the messages name it (a file name, "predictions").
        sample_index: the GT's sample token -> row; a sample not in it is a problem.
        ego_xy: (S, 2) the GT samples' ego positions.
        is_gt: ground-truth boxes (``num_pts``, velocity may be unknown) or predictions (``detection_score``).
        max_boxes: the most boxes a sample may have (None: no limit).
        problems: where to note the problems; None raises them here.
    Returns:
        The boxes, or None when a problem was noted (the caller raises ``problems``).
    Raises:
        DataError: with ``problems`` None, the problems found.
    """
    own = problems is None
    problems = InputProblems(source) if problems is None else problems
    before = problems.total
    if not isinstance(results, Mapping):
        problems.add(f"{source}: 'results': got {describe(results)}; expected an object of sample_token -> list of "
                     f"boxes")
        results = {}
    tokens, counts, flat = [], [], []
    for token, boxes in results.items():
        if token not in sample_index:
            problems.add(f"{source}: sample {token!r} is not in the ground truth's 'samples'; expected only the "
                         f"samples being evaluated")
            continue
        if not isinstance(boxes, list):
            problems.add(f"{source}: sample {token!r}: got {describe(boxes)}; expected a list of boxes")
            continue
        if max_boxes is not None and len(boxes) > max_boxes:
            problems.add(f"{source}: sample {token!r} has {len(boxes)} boxes; expected at most {max_boxes} per sample "
                         f"(max_boxes_per_sample)")
        tokens.append(token)
        counts.append(len(boxes))
        flat.extend(boxes)
    tokens_flat = [t for t, c in zip(tokens, counts) for _ in range(c)]
    parsed = _fast_parse(flat, tokens_flat, is_gt)
    rows = np.arange(len(flat)) if parsed is None else np.flatnonzero(_bad_rows(parsed, is_gt))
    if len(rows):
        starts = np.cumsum([0] + counts)
        sample_of = np.searchsorted(starts, rows, side="right") - 1
        for j, s in zip(rows.tolist(), sample_of.tolist()):
            found = _box_problems(flat[j], source, tokens[s], j - int(starts[s]), is_gt)
            for p in found:
                problems.add(p)
            if not found and parsed is not None:  # the two checks disagree: a bug, but say which box
                problems.add(f"{_where(source, tokens[s], j - int(starts[s]))}: failed validation")
    if problems.total > before:
        if own:
            problems.raise_if_any()
        return None
    sample = np.repeat(np.array([sample_index[t] for t in tokens], dtype=np.int64), counts)
    xy = parsed["translation"][:, :2]
    d = xy - ego_xy[sample]
    n = len(flat)
    return BoxSet(
        sample=sample,
        cls=parsed["cls"],
        xy=xy,
        size=parsed["size"],
        yaw=_quaternion_yaw(parsed["rotation"]),
        vel=parsed["velocity"],
        attr=parsed["attr"],
        score=parsed["detection_score"] if not is_gt else np.full(n, -1.0),
        ego_dist=np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2),
        num_pts=parsed["num_pts"].astype(np.int64) if is_gt else np.full(n, -1, np.int64),
    )


def parse_gt_samples(gt: Any, source: str = "ground truth",
                     problems: InputProblems | None = None) -> tuple[dict[str, int], np.ndarray] | None:
    """Sample token -> index and the (S, 2) ego BEV positions of the GT's ``samples``.

    Returns None when the ground truth is not a dict with ``samples`` and ``results`` (nothing else can be
    checked then) after noting that in ``problems``; a bad ego position is noted and its sample kept, so that
    its boxes are still checked. With ``problems`` None the problems are raised here.
    """
    own = problems is None
    problems = InputProblems(source) if problems is None else problems
    if not isinstance(gt, Mapping) or "samples" not in gt or "results" not in gt:
        have = f"has the keys {sorted(map(str, gt))}" if isinstance(gt, Mapping) else f"got {describe(gt)}"
        problems.add(f"{source}: {have}; expected an object with the keys 'samples' (sample_token -> "
                     f"{{'ego_translation': [x, y, z]}}) and 'results' (sample_token -> list of boxes)")
        if own:
            problems.raise_if_any()
        return None
    samples = gt["samples"]
    if not isinstance(samples, Mapping):
        problems.add(f"{source}: 'samples': got {describe(samples)}; expected an object of sample_token -> "
                     f"{{'ego_translation': [x, y, z]}}")
        samples = {}
    elif not samples:
        problems.add(f"{source}: 'samples' is empty; expected the samples to evaluate (sample_token -> "
                     f"{{'ego_translation': [x, y, z]}}): a split with zero samples has no metrics")
    index = {token: i for i, token in enumerate(samples)}
    ego = _fast_egos(samples)
    if ego is None:  # some ego position is bad: say which
        ego = np.zeros((len(samples), 2))
        for i, (token, rec) in enumerate(samples.items()):
            e = rec.get("ego_translation") if isinstance(rec, Mapping) else None
            problem = (_vector_problem(e, "ego_translation", False) if e is not None else
                       f"got {describe(rec)}; expected {{'ego_translation': [x, y, z]}}, the ego position in the "
                       f"global frame")
            if problem:
                problems.add(f"{source}: sample {token!r}, field 'ego_translation': {problem}")
            else:
                ego[i] = np.asarray(e, dtype=np.float64)[:2]
    if own:
        problems.raise_if_any()
    return index, ego


def _fast_egos(samples: Mapping) -> np.ndarray | None:
    """The (S, 2) ego BEV positions when every sample has 3 finite numbers as its ``ego_translation``, else None."""
    try:
        egos = [rec["ego_translation"] for rec in samples.values()]
        if not all(number_type_ok(t) for t in set(map(type, chain.from_iterable(egos)))):
            return None
        arr = np.array(egos, dtype=np.float64).reshape(len(egos), -1) if egos else np.zeros((0, 3))
    except (KeyError, TypeError, ValueError, IndexError):
        return None
    return arr[:, :2].copy() if arr.shape[1] == 3 and np.isfinite(arr).all() else None


def check_meta(pred: Mapping, source: str, problems: InputProblems, required: bool) -> None:
    """Note the problems of a submission's ``meta`` block: an object whose sensor flags are booleans.

    The devkit's ``load_prediction`` reads ``data['meta']`` (a submission without it fails there), so a file
    given on the command line (``required``) must have one; the in-process evaluation has none. Keys beyond
    the five flags are allowed (the devkit copies ``meta`` into its summary without reading it).
    """
    if "meta" not in pred:
        if required:
            problems.add(f"{source}: no 'meta'; expected a block like {json.dumps(SUBMISSION_META)} (the nuScenes "
                         f"submission format; the devkit's load_prediction reads it)")
        return
    meta = pred["meta"]
    if not isinstance(meta, Mapping):
        problems.add(f"{source}: 'meta': got {describe(meta)}; expected an object like {json.dumps(SUBMISSION_META)}")
        return
    for key in SUBMISSION_META:
        if key in meta and not isinstance(meta[key], bool):
            problems.add(f"{source}: 'meta', field {key!r}: got {describe(meta[key], kind=True)}; expected true or "
                         f"false")


def parse_evaluation_input(gt: Any, pred: Any, max_boxes: int, gt_source: str = "ground truth",
                           pred_source: str = "predictions", require_meta: bool = False) -> tuple[BoxSet, BoxSet]:
    """Validate a ground truth and a submission together and parse their boxes; every problem in one error.

    The submission's samples must be exactly the ground truth's (the devkit's ``DetectionEval`` asserts it):
    a sample missing from ``results`` -- give it an empty list when it has no detections -- and a sample the
    ground truth does not have are both problems, and so is a submission without samples.

    Raises:
        InputDataError: the problems of both inputs (the first :data:`~nsmae.evaluation.validate.MAX_LISTED`
            listed), each naming its input, sample token, box, field, value and what was expected.
    """
    problems = InputProblems(f"{gt_source} and {pred_source}")
    parsed_samples = parse_gt_samples(gt, gt_source, problems)
    if parsed_samples is None:
        problems.raise_if_any()
    sample_index, ego_xy = parsed_samples
    gt_boxes = parse_boxes(gt["results"], gt_source, sample_index, ego_xy, True, None, problems)
    pred_boxes = None
    if not isinstance(pred, Mapping) or "results" not in pred:
        have = f"has the keys {sorted(map(str, pred))}" if isinstance(pred, Mapping) else f"got {describe(pred)}"
        problems.add(f"{pred_source}: {have}; expected an object with the keys 'results' (sample_token -> list of "
                     f"boxes) and 'meta', the nuScenes submission format")
    else:
        check_meta(pred, pred_source, problems, require_meta)
        results = pred["results"]
        if isinstance(results, Mapping) and not results and sample_index:
            problems.add(f"{pred_source}: 'results' holds no samples; expected a list of boxes (empty where there are "
                         f"no detections) for each of the {len(sample_index)} samples of the ground truth")
        elif isinstance(results, Mapping):
            missing = [t for t in sample_index if t not in results]
            if missing:
                shown = ", ".join(map(repr, missing[:5])) + (", ..." if len(missing) > 5 else "")
                problems.add(f"{pred_source}: 'results' lacks {len(missing)} of the {len(sample_index)} samples of "
                             f"the ground truth ({shown}); expected every evaluated sample, with an empty list where "
                             f"there are no detections, as the devkit requires")
        pred_boxes = parse_boxes(results, pred_source, sample_index, ego_xy, False, max_boxes, problems)
    problems.raise_if_any()
    return gt_boxes, pred_boxes


# --------------------------------------------------------------------------- submission
def submission_boxes(batch: Mapping, predictions: Sequence, classes: Sequence[str] = CLASSES) -> list[list[dict]]:
    """The nuScenes submission boxes (global frame) of a batch's lidar-frame predictions, one list per sample.

    Args:
        batch: a collated batch with ``sample_token`` (B,), ``lidar2ego`` and ``ego2global`` (B, 4, 4).
        predictions: B detector outputs, each with ``boxes_3d`` (K, 7 or 9) in the sample's lidar frame,
            ``scores_3d`` (K,) and ``labels_3d`` (K,) indices into ``classes``.
        classes: the detector's class names (nuScenes detection names).
    Returns:
        B lists of :func:`nsmae.structures.lidar_boxes_to_nusc` box dicts (attributes by
        :func:`nsmae.structures.default_attributes`).
    Raises:
        DataError: the batch lacks the sample tokens or poses, or a prediction lacks its boxes.
    """
    for key in ("sample_token", "lidar2ego", "ego2global"):
        if key not in batch:
            raise DataError(f"nuScenes submission boxes: the batch has no {key!r} (it has {sorted(batch)}); the "
                            f"dataset must provide each sample's token and poses")
    tokens = batch["sample_token"]
    if len(tokens) != len(predictions):
        raise DataError(f"nuScenes submission boxes: {len(tokens)} samples in the batch but {len(predictions)} "
                        f"predictions")
    out = []
    for i, (token, pred) in enumerate(zip(tokens, predictions)):
        if not isinstance(pred, Mapping) or any(k not in pred for k in _PREDICTION_KEYS):
            have = sorted(pred) if isinstance(pred, Mapping) else type(pred).__name__
            raise DataError(f"nuScenes submission boxes: prediction {i} (sample {token}) needs "
                            f"{list(_PREDICTION_KEYS)} (it has {have}); does the model have an object head?")
        out.append(lidar_boxes_to_nusc(pred["boxes_3d"], pred["scores_3d"], pred["labels_3d"], token,
                                       batch["lidar2ego"][i], batch["ego2global"][i], classes=classes))
    return out


def submission(results: Mapping[str, list[dict]]) -> dict[str, Any]:
    """The submission JSON ``{"meta": SUBMISSION_META, "results": {sample_token: [box dicts]}}``."""
    return {"meta": dict(SUBMISSION_META), "results": dict(results)}


# --------------------------------------------------------------------------- table
def format_table(metrics: Mapping[str, Any]) -> str:
    """A per-class text table (AP per threshold, mean AP, TP errors) followed by mAP, the mTPs and NDS."""

    def fmt(v: float) -> str:
        return f"{v:7.4f}" if not math.isnan(v) else f"{'-':>7}"

    ths = list(next(iter(metrics["ap"].values())))
    head = f"{'class':<22}" + "".join(f"{'AP@' + t:>8}" for t in ths) + f"{'AP':>8}"
    head += "".join(f"{TP_SHORT_NAMES[m][1:]:>8}" for m in TP_METRICS)
    lines = [head, "-" * len(head)]
    for name, aps in metrics["ap"].items():
        row = f"{name:<22}" + "".join(" " + fmt(aps[t]) for t in ths) + " " + fmt(metrics["mean_dist_aps"][name])
        row += "".join(" " + fmt(metrics["per_class_tp"][name][m]) for m in TP_METRICS)
        lines.append(row)
    lines.append("-" * len(head))
    lines.append(f"mAP: {metrics['mAP']:.4f}")
    lines.extend(f"{TP_SHORT_NAMES[m]}: {metrics['tp_errors'][m]:.4f}" for m in TP_METRICS)
    lines.append(f"NDS: {metrics['NDS']:.4f}")
    return "\n".join(lines)
