"""The nuScenes detection formats: the submission and ground-truth JSON, and the submission boxes of a batch.

Inputs, both in the nuScenes global frame (metres, m/s, quaternions (w, x, y, z)):

* predictions, the submission format::

    {"meta": {...},                      # optional, ignored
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

Validation: at most ``max_boxes_per_sample`` (500) predictions per sample;
every box has all fields, finite numbers, sizes > 0, a unit quaternion
(tolerance 1e-3), a known class and attribute, and its ``sample_token``
equals the key it is listed under. A violation raises
:class:`~nsmae.errors.DataError` naming the sample token, the box index and
the field. A prediction for a sample that is not in the ground truth is an
error; a GT sample without predictions has none (the devkit instead
requires the two sets of samples to be equal).

:func:`submission_boxes` makes the submission boxes of a detector's lidar-frame predictions
(:func:`nsmae.structures.lidar_boxes_to_nusc` with the batch's ``sample_token``, ``lidar2ego`` and
``ego2global``); :func:`submission` wraps them into the file ``test.py --out`` writes as ``<stem>_nusc.json``.

The yaw of a quaternion is the devkit's ``quaternion_yaw``: the heading of the
rotated x axis, ``atan2(R[1, 0], R[0, 0])`` of the normalised quaternion.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsmae.errors import DataError
from nsmae.structures import ATTRIBUTES, CLASSES, lidar_boxes_to_nusc

__all__ = [
    "TP_METRICS",
    "TP_SHORT_NAMES",
    "SUBMISSION_META",
    "BoxSet",
    "parse_boxes",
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


def _where(what: str, token: str, index: int, field: str | None = None) -> str:
    return f"{what}: sample {token!r}, box {index}" + (f", field {field!r}" if field else "")


def _check_box(box: Any, what: str, token: str, index: int, is_gt: bool) -> None:
    """Raise DataError naming the first problem of one box dict; return if it is valid."""
    if not isinstance(box, Mapping):
        raise DataError(f"{_where(what, token, index)}: a box must be a dict, got {type(box).__name__}")
    required = ["sample_token", "translation", "size", "rotation", "velocity", "detection_name", "attribute_name"]
    required.append("num_pts" if is_gt else "detection_score")
    for field in required:
        if field not in box:
            raise DataError(f"{_where(what, token, index, field)}: missing (the box has {sorted(box)})")
    if box["sample_token"] != token:
        raise DataError(f"{_where(what, token, index, 'sample_token')}: is {box['sample_token']!r}, but the box is "
                        f"listed under sample {token!r}")
    for field, n in _VECTOR_FIELDS:
        try:
            arr = np.asarray(box[field], dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != (n,):
            raise DataError(f"{_where(what, token, index, field)}: must be a list of {n} numbers, got {box[field]!r}")
        finite = np.isfinite(arr)
        if is_gt and field == "velocity":
            finite |= np.isnan(arr)  # the devkit's GT velocity is NaN where it is unknown
        if not finite.all():
            raise DataError(f"{_where(what, token, index, field)}: must be finite, got {box[field]!r}")
        if field == "size" and not (arr > 0).all():
            raise DataError(f"{_where(what, token, index, field)}: sizes must be > 0, got {box[field]!r}")
        if field == "rotation" and abs(float(np.linalg.norm(arr)) - 1.0) > _QUAT_TOL:
            raise DataError(f"{_where(what, token, index, field)}: not a unit quaternion (w, x, y, z): norm "
                            f"{np.linalg.norm(arr):.6g} (tolerance {_QUAT_TOL})")
    name = box["detection_name"]
    if not isinstance(name, str) or name not in _CLASS_INDEX:
        raise DataError(f"{_where(what, token, index, 'detection_name')}: unknown class {name!r}; "
                        f"expected one of {list(CLASSES)}")
    attr = box["attribute_name"]
    if not isinstance(attr, str) or attr not in _ATTR_INDEX:
        raise DataError(f"{_where(what, token, index, 'attribute_name')}: unknown attribute {attr!r}; "
                        f"expected '' or one of {sorted(ATTRIBUTES)}")
    field = "num_pts" if is_gt else "detection_score"
    try:
        value = float(box[field])
    except (TypeError, ValueError):
        value = math.nan
    if not math.isfinite(value) or (is_gt and value != int(value)):
        raise DataError(f"{_where(what, token, index, field)}: must be a finite "
                        f"{'integer' if is_gt else 'number'}, got {box[field]!r}")


def _fast_parse(flat: list, tokens_flat: list[str], is_gt: bool) -> dict[str, np.ndarray] | None:
    """Arrays of all boxes at once, or None when the boxes are malformed (missing keys, wrong lengths...)."""
    n = len(flat)
    extra = "num_pts" if is_gt else "detection_score"
    shapes = {**{f: (n, k) for f, k in _VECTOR_FIELDS}, extra: (n,)}
    try:
        if [b["sample_token"] for b in flat] != tokens_flat:
            return None
        out = {f: np.array([b[f] for b in flat], dtype=np.float64) if n else np.zeros(shape)
               for f, shape in shapes.items()}
        if any(out[f].shape != shape for f, shape in shapes.items()):
            return None
        out["cls"] = np.array([_CLASS_INDEX[b["detection_name"]] for b in flat], dtype=np.int64)
        out["attr"] = np.array([_ATTR_INDEX[b["attribute_name"]] for b in flat], dtype=np.int64)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return out


def _bad_rows(a: dict[str, np.ndarray], is_gt: bool) -> np.ndarray:
    """Rows of parsed boxes that ``_check_box`` would reject (the same rules, vectorised)."""
    bad = ~np.isfinite(a["translation"]).all(1)
    bad |= ~np.isfinite(a["size"]).all(1) | ~(a["size"] > 0).all(1)
    bad |= ~np.isfinite(a["rotation"]).all(1) | (np.abs(np.linalg.norm(a["rotation"], axis=1) - 1.0) > _QUAT_TOL)
    vel_ok = np.isfinite(a["velocity"]) | (np.isnan(a["velocity"]) if is_gt else False)
    bad |= ~vel_ok.all(1)
    if is_gt:
        n = a["num_pts"]
        bad |= ~np.isfinite(n) | (n != np.round(n))
    else:
        bad |= ~np.isfinite(a["detection_score"])
    return bad


def _quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of quaternions (N, 4) (w, x, y, z): heading of the rotated x axis, as the devkit computes it."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)


def parse_boxes(results: Any, what: str, sample_index: dict[str, int], ego_xy: np.ndarray, is_gt: bool,
           max_boxes: int | None) -> BoxSet:
    """Validate and flatten a ``{sample_token: [box, ...]}`` dict into arrays."""
    if not isinstance(results, Mapping):
        raise DataError(f"{what}: 'results' must be a dict of sample_token -> list of boxes, "
                        f"got {type(results).__name__}")
    tokens, counts, flat = [], [], []
    for token, boxes in results.items():
        if token not in sample_index:
            raise DataError(f"{what}: sample {token!r} is not in the ground truth's 'samples'")
        if not isinstance(boxes, list):
            raise DataError(f"{what}: sample {token!r}: the boxes must be a list, got {type(boxes).__name__}")
        if max_boxes is not None and len(boxes) > max_boxes:
            raise DataError(f"{what}: sample {token!r} has {len(boxes)} boxes; at most {max_boxes} are allowed "
                            f"per sample (max_boxes_per_sample)")
        tokens.append(token)
        counts.append(len(boxes))
        flat.extend(boxes)
    tokens_flat = [t for t, c in zip(tokens, counts) for _ in range(c)]
    parsed = _fast_parse(flat, tokens_flat, is_gt)
    bad = np.ones(len(flat), bool) if parsed is None else _bad_rows(parsed, is_gt)
    if bad.any():
        first = int(np.argmax(bad))
        starts = np.cumsum([0] + counts)
        for j in range(first, len(flat)):
            s = int(np.searchsorted(starts, j, side="right")) - 1
            _check_box(flat[j], what, tokens[s], j - int(starts[s]), is_gt)
        raise DataError(f"{what}: malformed boxes")  # _check_box raises first; kept as a safety net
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


def parse_gt_samples(gt: Any) -> tuple[dict[str, int], np.ndarray]:
    """Sample token -> index and the (S, 2) ego BEV positions of the GT's ``samples``."""
    if not isinstance(gt, Mapping) or "samples" not in gt or "results" not in gt:
        raise DataError("ground truth: must be a dict with keys 'samples' (sample_token -> {'ego_translation': "
                        "[x, y, z]}) and 'results' (sample_token -> list of boxes)")
    samples = gt["samples"]
    if not isinstance(samples, Mapping):
        raise DataError(f"ground truth: 'samples' must be a dict, got {type(samples).__name__}")
    index, ego = {}, []
    for token, rec in samples.items():
        try:
            e = np.asarray(rec["ego_translation"], dtype=np.float64)
        except (KeyError, TypeError, ValueError, IndexError):
            e = None
        if e is None or e.shape != (3,) or not np.isfinite(e).all():
            raise DataError(f"ground truth: sample {token!r}, field 'ego_translation': must be 3 finite numbers "
                            f"(the ego position in the global frame), got {rec!r}")
        index[token] = len(ego)
        ego.append(e[:2])
    return index, np.array(ego, dtype=np.float64).reshape(-1, 2)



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
