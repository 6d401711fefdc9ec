"""nuScenes detection metrics (mAP, TP errors, NDS) with the official devkit's semantics.

A NumPy re-implementation of ``nuscenes-devkit``'s detection evaluation
(``nuscenes.eval.detection``) under its ``detection_cvpr_2019`` config, without
its database: the ground truth comes as a JSON-able dict that already holds the
boxes and each sample's ego position (the formats: :mod:`nsmae.evaluation.nuscenes.format`).
It agrees with the devkit to floating point rounding (see ``tests/evaluation/test_nuscenes.py``).

What is evaluated, after the validation of :mod:`nsmae.evaluation.nuscenes.format` (the devkit's rules, in
this order):

1. Filtering (``filter_eval_boxes``): boxes (GT and predicted) whose ego
   distance, ``||(box.translation - ego_translation)[:2]||``, is not below the
   class range are dropped, then boxes with ``num_pts == 0`` (predictions have
   no ``num_pts`` and are never dropped by it). The bike-rack filter of the
   devkit needs the map database and is not applied.
2. Matching (``accumulate``), per class and distance threshold (0.5, 1, 2, 4 m):
   predictions in descending score (ties: the later box first, as the devkit's
   sort does) are matched greedily to the closest not yet matched GT box of the
   same sample and class by BEV centre distance; a match needs distance <
   threshold. Precision, confidence and the cumulative means of the TP errors
   of the matches are interpolated on 101 recall points.
3. ``calc_ap``: mean of ``max(0, precision - min_precision)`` over recall >
   min_recall, divided by ``1 - min_precision``. ``calc_tp``: mean TP error over
   recall > min_recall up to the highest recall reached, at the 2 m threshold;
   1 when that range is empty. A class without GT boxes, or without a single
   match, gets AP 0 and TP errors 1 (``DetectionMetricData.no_predictions``).
4. TP errors: ``trans_err`` (BEV centre distance, m), ``scale_err`` (1 - IoU of
   the boxes aligned on centre and heading), ``orient_err`` (absolute yaw
   difference in rad, period pi for barrier and 2 pi otherwise), ``vel_err``
   (L2 of the BEV velocity difference, m/s), ``attr_err`` (1 - attribute
   accuracy; GT boxes without attribute are ignored). NaN by definition for
   traffic_cone (orient, vel, attr) and barrier (vel, attr).
5. ``mAP`` = mean over classes of the mean AP over thresholds; the mean TP
   errors skip NaN classes; ``NDS = (5 mAP + sum_m max(0, 1 - mTP_m)) / 10``.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.base import BaseMetric
from nsmae.evaluation.nuscenes.format import (
    TP_METRICS,
    TP_SHORT_NAMES,
    BoxSet,
    parse_evaluation_input,
    submission,
    submission_boxes,
)
from nsmae.fileio import atomic_write_json
from nsmae.registry import METRICS
from nsmae.structures import CLASSES

__all__ = ["DETECTION_CVPR_2019", "evaluate_nuscenes", "flatten_nuscenes_metrics", "NuScenesMetric"]

#: The orientation error with period pi (a box pointing backwards counts as right): reported beside the
#: devkit's ``orient_err`` so that a front / back ambiguity is told from a head that never learned the heading.
_ORIENT_PI = "orient_err_pi"
#: TP metrics the devkit sets to NaN for a class (undefined for it).
_UNDEFINED_TP = {"traffic_cone": ("attr_err", "vel_err", "orient_err"), "barrier": ("attr_err", "vel_err")}

#: The devkit's ``detection_cvpr_2019`` config (class ranges in metres of ego distance).
DETECTION_CVPR_2019: dict[str, Any] = {
    "class_range": {
        "car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
        "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30,
    },
    "dist_fcn": "center_distance",
    "dist_ths": [0.5, 1.0, 2.0, 4.0],
    "dist_th_tp": 2.0,
    "min_recall": 0.1,
    "min_precision": 0.1,
    "max_boxes_per_sample": 500,
    "mean_ap_weight": 5,
}

_N_RECALL = 101  # the devkit's DetectionMetricData.nelem


# --------------------------------------------------------------------------- config
def _resolve_config(config: Mapping | None) -> dict[str, Any]:
    """``DETECTION_CVPR_2019`` updated with ``config``, checked as the devkit's DetectionConfig does."""
    cfg = copy.deepcopy(DETECTION_CVPR_2019)
    if config is None:
        return cfg
    if not isinstance(config, Mapping):
        raise ConfigError(f"nuScenes detection config must be a dict, got {type(config).__name__}")
    unknown = sorted(set(config) - set(cfg))
    if unknown:
        raise ConfigError(f"nuScenes detection config: unknown keys {unknown}; known keys: {sorted(cfg)}")
    cfg.update(config)
    cr = cfg["class_range"]
    if not isinstance(cr, Mapping) or set(cr) != set(CLASSES):
        raise ConfigError(f"nuScenes detection config: class_range must give a range for each of {list(CLASSES)}")
    if cfg["dist_fcn"] != "center_distance":
        raise ConfigError(f"nuScenes detection config: dist_fcn must be 'center_distance', got {cfg['dist_fcn']!r}")
    ths = [float(t) for t in cfg["dist_ths"]]
    if not ths or any(t <= 0 for t in ths):
        raise ConfigError(f"nuScenes detection config: dist_ths must be positive distances, got {cfg['dist_ths']}")
    if float(cfg["dist_th_tp"]) not in ths:
        raise ConfigError(f"nuScenes detection config: dist_th_tp {cfg['dist_th_tp']} must be one of dist_ths {ths}")
    if not 0 <= cfg["min_precision"] < 1 or not 0 <= cfg["min_recall"] <= 1:
        raise ConfigError("nuScenes detection config: need 0 <= min_precision < 1 and 0 <= min_recall <= 1")
    if not isinstance(cfg["max_boxes_per_sample"], int) or cfg["max_boxes_per_sample"] < 1:
        raise ConfigError("nuScenes detection config: max_boxes_per_sample must be a positive int")
    if not isinstance(cfg["mean_ap_weight"], (int, float)) or cfg["mean_ap_weight"] <= 0:
        raise ConfigError("nuScenes detection config: mean_ap_weight must be a positive number")
    cfg["class_range"] = {n: float(cr[n]) for n in CLASSES}
    cfg["dist_ths"] = ths
    cfg["dist_th_tp"] = float(cfg["dist_th_tp"])
    return cfg



# --------------------------------------------------------------------------- matching
def _candidate_pairs(gt: BoxSet, pred: BoxSet, max_dist: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (pred row, gt row, BEV centre distance) of the same sample and class with distance < max_dist."""
    g_order = np.argsort(gt.sample, kind="stable")
    p_order = np.argsort(pred.sample, kind="stable")
    g_s, p_s = gt.sample[g_order], pred.sample[p_order]
    samples = np.intersect1d(g_s, p_s)
    g_lo, g_hi = np.searchsorted(g_s, samples), np.searchsorted(g_s, samples, side="right")
    p_lo, p_hi = np.searchsorted(p_s, samples), np.searchsorted(p_s, samples, side="right")
    out_p, out_g, out_d = [], [], []
    for gl, gh, pl, ph in zip(g_lo.tolist(), g_hi.tolist(), p_lo.tolist(), p_hi.tolist()):
        gi, pi = g_order[gl:gh], p_order[pl:ph]
        diff = pred.xy[pi, None, :] - gt.xy[None, gi, :]
        dist = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        r, c = np.nonzero((dist < max_dist) & (pred.cls[pi, None] == gt.cls[None, gi]))
        out_p.append(pi[r])
        out_g.append(gi[c])
        out_d.append(dist[r, c])
    if not out_p:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(out_p), np.concatenate(out_g), np.concatenate(out_d)


def _greedy_match(pair_pred: np.ndarray, pair_gt: np.ndarray, pair_dist: np.ndarray, rank: np.ndarray,
                  pred_sample: np.ndarray, n_gt: int) -> np.ndarray:
    """The devkit's greedy matching of one class at one threshold.

    Predictions are taken in ``rank`` order (0 first); each takes the closest
    free GT among its candidate pairs (ties: the lower GT row, i.e. the earlier
    box of the sample). Only predictions of the same sample compete, so the
    k-th candidate-holding prediction of every sample is resolved at once.

    Args:
        pair_pred, pair_gt, pair_dist: candidate pairs (distance < threshold),
            rows local to this class.
        rank: (P,) processing order of each prediction.
        pred_sample: (P,) sample of each prediction.
        n_gt: number of GT boxes of this class.
    Returns:
        (P,) matched GT row of each prediction, -1 for none.
    """
    match = np.full(len(rank), -1, np.int64)
    if len(pair_pred) == 0:
        return match
    order = np.lexsort((pair_gt, pair_dist, rank[pair_pred]))
    pp, pg = pair_pred[order], pair_gt[order]
    seg_start = np.flatnonzero(np.r_[True, pp[1:] != pp[:-1]])
    seg_len = np.diff(np.r_[seg_start, len(pp)])
    seg_sample = pred_sample[pp[seg_start]]
    # Position of each segment among its sample's segments (segments are in rank order).
    by_sample = np.argsort(seg_sample, kind="stable")
    s_sorted = seg_sample[by_sample]
    first = np.r_[True, s_sorted[1:] != s_sorted[:-1]]
    pos = np.arange(len(s_sorted))
    rounds = np.empty(len(s_sorted), np.int64)
    rounds[by_sample] = pos - np.maximum.accumulate(np.where(first, pos, 0))
    by_round = np.argsort(rounds, kind="stable")
    bounds = np.searchsorted(rounds[by_round], np.arange(int(rounds.max()) + 2))
    taken = np.zeros(n_gt, bool)
    for r in range(len(bounds) - 1):
        segs = by_round[bounds[r]:bounds[r + 1]]
        lens = seg_len[segs]
        idx = np.repeat(seg_start[segs] - (np.cumsum(lens) - lens), lens) + np.arange(int(lens.sum()))
        free = np.flatnonzero(~taken[pg[idx]])
        seg_of = np.repeat(np.arange(len(segs)), lens)[free]
        chosen = idx[free[np.r_[True, seg_of[1:] != seg_of[:-1]]]] if len(free) else idx[:0]
        match[pp[chosen]] = pg[chosen]
        taken[pg[chosen]] = True
    return match


def _angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """The devkit's ``angle_diff``: signed smallest difference x - y for the given period."""
    diff = np.mod(x - y + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def _cummean(x: np.ndarray) -> np.ndarray:
    """The devkit's ``cummean``: NaN-ignoring cumulative mean; all NaN gives ones."""
    if np.isnan(x).sum() == len(x):
        return np.ones(len(x))
    sums = np.nancumsum(x.astype(float))
    counts = np.cumsum(~np.isnan(x))
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def _no_predictions() -> dict[str, np.ndarray]:
    """The devkit's ``DetectionMetricData.no_predictions()``."""
    md = {"recall": np.linspace(0, 1, _N_RECALL), "precision": np.zeros(_N_RECALL),
          "confidence": np.zeros(_N_RECALL)}
    md.update({m: np.ones(_N_RECALL) for m in TP_METRICS + (_ORIENT_PI,)})
    return md


def _accumulate(gt: BoxSet, pred: BoxSet, pairs: tuple[np.ndarray, np.ndarray, np.ndarray], order: np.ndarray,
                dist_th: float, period: float) -> dict[str, np.ndarray]:
    """The devkit's ``accumulate`` for one class (``gt``/``pred`` hold only that class) and threshold.

    Args:
        pairs: candidate (pred row, gt row, distance) of this class.
        order: prediction rows in the devkit's processing order.
    Returns:
        The metric data: 101 values each of recall, precision, confidence and the TP errors.
    """
    npos = len(gt.cls)
    if npos == 0:
        return _no_predictions()
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    sel = pairs[2] < dist_th
    match = _greedy_match(pairs[0][sel], pairs[1][sel], pairs[2][sel], rank, pred.sample, npos)[order]
    is_tp = match >= 0
    if not is_tp.any():
        return _no_predictions()
    p, g = order[is_tp], match[is_tp]

    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    conf = pred.score[order]
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, _N_RECALL)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf = np.interp(rec_interp, rec, conf, right=0)

    d = pred.xy[p] - gt.xy[g]
    dv = pred.vel[p] - gt.vel[g]
    inter = np.prod(np.minimum(gt.size[g], pred.size[p]), axis=1)
    union = np.prod(gt.size[g], axis=1) + np.prod(pred.size[p], axis=1) - inter
    attr_acc = np.where(gt.attr[g] == -1, np.nan, (gt.attr[g] == pred.attr[p]).astype(float))
    errors = {
        "trans_err": np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2),
        "vel_err": np.sqrt(dv[:, 0] ** 2 + dv[:, 1] ** 2),
        "scale_err": 1 - inter / union,
        "orient_err": np.abs(_angle_diff(gt.yaw[g], pred.yaw[p], period)),
        "attr_err": 1 - attr_acc,
        _ORIENT_PI: np.abs(_angle_diff(gt.yaw[g], pred.yaw[p], np.pi)),  # not in NDS: front / back ignored
    }
    match_conf = pred.score[p]
    md = {"recall": rec_interp, "precision": prec, "confidence": conf}
    for name, err in errors.items():
        md[name] = np.interp(conf[::-1], match_conf[::-1], _cummean(err)[::-1])[::-1]
    return md


def _calc_ap(md: dict[str, np.ndarray], min_recall: float, min_precision: float) -> float:
    """The devkit's ``calc_ap``."""
    prec = np.copy(md["precision"])[round(100 * min_recall) + 1:] - min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def _calc_tp(md: dict[str, np.ndarray], min_recall: float, metric: str) -> float:
    """The devkit's ``calc_tp``: mean error from just above min_recall to the highest recall reached."""
    first = round(100 * min_recall) + 1
    nonzero = np.nonzero(md["confidence"])[0]
    last = int(nonzero[-1]) if len(nonzero) else 0
    if last < first:
        return 1.0
    return float(np.mean(md[metric][first:last + 1]))



# --------------------------------------------------------------------------- evaluation
def evaluate_nuscenes(gt: Mapping, pred: Mapping, config: Mapping | None = None, *, gt_source: str = "ground truth",
                      pred_source: str = "predictions", require_meta: bool = False) -> dict[str, Any]:
    """nuScenes detection metrics of a submission (see the module docstring for formats and rules).

    Args:
        gt: ground truth ``{"samples": {token: {"ego_translation": [x, y, z]}}, "results": {token: [box]}}``.
        pred: submission ``{"meta": ..., "results": {token: [box]}}``, with every sample of ``gt``.
        config: keys of :data:`DETECTION_CVPR_2019` to override (None: the official config).
        gt_source, pred_source: how the error messages name the two inputs (the command line: their files).
        require_meta: the submission must have its ``meta`` block (the command line: a file for the devkit).
    Returns:
        A JSON-able dict (NaN where the devkit defines none; write it as null)::

            {"mAP": float, "NDS": float,
             "tp_errors": {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"},  # class means
             "tp_scores": {same keys: max(0, 1 - error)},
             "ap": {class: {"0.5": AP, "1.0": AP, "2.0": AP, "4.0": AP}},
             "mean_dist_aps": {class: mean AP over thresholds},
             "per_class_tp": {class: {tp metric: error}},
             "orient_err_pi": {"mean": mAOE with period pi, class: error},  # not part of NDS
             "num_gt": {class: GT boxes after filtering}, "num_pred": {class: predictions after filtering},
             "config": the config used}

        Errors are in metres (trans), 1 - IoU (scale), radians (orient), m/s
        (vel) and 1 - accuracy (attr); APs are fractions in [0, 1].
    Raises:
        DataError: malformed input: an :class:`~nsmae.evaluation.validate.InputDataError` listing every problem
            of both inputs (each names the input, the sample, box, field, value and what was expected).
        ConfigError: a bad ``config``.
    """
    cfg = _resolve_config(config)
    gt_boxes, pred_boxes = parse_evaluation_input(gt, pred, cfg["max_boxes_per_sample"], gt_source, pred_source,
                                                  require_meta)

    class_range = np.array([cfg["class_range"][n] for n in CLASSES])
    gt_boxes = gt_boxes.subset((gt_boxes.ego_dist < class_range[gt_boxes.cls]) & (gt_boxes.num_pts != 0))
    pred_boxes = pred_boxes.subset(pred_boxes.ego_dist < class_range[pred_boxes.cls])

    pair_p, pair_g, pair_d = _candidate_pairs(gt_boxes, pred_boxes, max(cfg["dist_ths"]))
    pair_cls = pred_boxes.cls[pair_p]

    ap: dict[str, dict[str, float]] = {}
    per_class_tp: dict[str, dict[str, float]] = {}
    orient_pi: dict[str, float] = {}
    num_gt, num_pred = {}, {}
    for c, name in enumerate(CLASSES):
        g_rows, p_rows = np.flatnonzero(gt_boxes.cls == c), np.flatnonzero(pred_boxes.cls == c)
        g_local = np.full(len(gt_boxes.cls), -1, np.int64)
        g_local[g_rows] = np.arange(len(g_rows))
        p_local = np.full(len(pred_boxes.cls), -1, np.int64)
        p_local[p_rows] = np.arange(len(p_rows))
        in_c = pair_cls == c
        pairs = (p_local[pair_p[in_c]], g_local[pair_g[in_c]], pair_d[in_c])
        gt_c, pred_c = gt_boxes.subset(g_rows), pred_boxes.subset(p_rows)
        num_gt[name], num_pred[name] = len(g_rows), len(p_rows)
        # The devkit sorts (score, index) ascending and reverses: descending score, later box first.
        order = np.lexsort((np.arange(len(p_rows)), pred_c.score))[::-1]
        period = np.pi if name == "barrier" else 2 * np.pi
        mds = {th: _accumulate(gt_c, pred_c, pairs, order, th, period) for th in cfg["dist_ths"]}
        ap[name] = {str(th): _calc_ap(md, cfg["min_recall"], cfg["min_precision"]) for th, md in mds.items()}
        per_class_tp[name] = {
            m: math.nan if m in _UNDEFINED_TP.get(name, ()) else _calc_tp(mds[cfg["dist_th_tp"]], cfg["min_recall"], m)
            for m in TP_METRICS
        }
        orient_pi[name] = (math.nan if "orient_err" in _UNDEFINED_TP.get(name, ())
                           else _calc_tp(mds[cfg["dist_th_tp"]], cfg["min_recall"], _ORIENT_PI))

    mean_dist_aps = {n: float(np.mean(list(ap[n].values()))) for n in CLASSES}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {}
    for m in TP_METRICS:
        vals = [per_class_tp[n][m] for n in CLASSES if not math.isnan(per_class_tp[n][m])]
        tp_errors[m] = float(np.mean(vals)) if vals else math.nan
    tp_scores = {m: max(0.0, 1.0 - e) for m, e in tp_errors.items()}
    pi_vals = [v for v in orient_pi.values() if not math.isnan(v)]
    weight = float(cfg["mean_ap_weight"])
    nds = (weight * mean_ap + sum(tp_scores.values())) / (weight + len(tp_scores))
    return {
        "mAP": mean_ap,
        "NDS": float(nds),
        "tp_errors": tp_errors,
        "tp_scores": tp_scores,
        "ap": ap,
        "mean_dist_aps": mean_dist_aps,
        "per_class_tp": per_class_tp,
        "orient_err_pi": {"mean": float(np.mean(pi_vals)) if pi_vals else math.nan, **orient_pi},
        "num_gt": num_gt,
        "num_pred": num_pred,
        "config": cfg,
    }


def flatten_nuscenes_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """A flat ``{name: float}`` view of :func:`evaluate_nuscenes`'s result.

    Keys: ``mAP``, ``NDS``, ``mATE``, ``mASE``, ``mAOE``, ``mAVE``, ``mAAE``,
    ``<class>_AP`` (mean over thresholds), ``<class>_AP_<th>`` (e.g.
    ``car_AP_2.0``) and ``<class>_<tp metric>`` (e.g. ``car_trans_err``; left
    out where the devkit defines it as NaN).
    """
    flat = {"mAP": float(metrics["mAP"]), "NDS": float(metrics["NDS"])}
    flat.update({TP_SHORT_NAMES[m]: float(v) for m, v in metrics["tp_errors"].items()})
    for name, aps in metrics["ap"].items():
        flat[f"{name}_AP"] = float(metrics["mean_dist_aps"][name])
        flat.update({f"{name}_AP_{th}": float(v) for th, v in aps.items()})
        flat.update({f"{name}_{m}": float(v) for m, v in metrics["per_class_tp"][name].items() if not math.isnan(v)})
    pi = metrics.get("orient_err_pi") or {}
    flat.update({("mAOE_pi" if k == "mean" else f"{k}_orient_err_pi"): float(v) for k, v in pi.items()
                 if not math.isnan(v)})
    return flat



# --------------------------------------------------------------------------- metric
def _to_list(x: Any) -> Any:
    """Plain Python numbers/lists from tensors or arrays (``tolist``), anything else unchanged."""
    return x.tolist() if hasattr(x, "tolist") else x


@METRICS.register_module()
class NuScenesMetric(BaseMetric):
    """nuScenes detection metrics (mAP, TP errors, NDS) over an evaluation run.

    Expects, per batch of B samples:

    * ``batch['sample_token']``: B sample tokens (str);
    * ``batch['lidar2ego']``, ``batch['ego2global']``: the B samples' 4x4 poses (B, 4, 4);
    * ``batch['ego_translation']``: B ego positions ``[x, y, z]`` in the global
      frame (a list, an array or a tensor of shape (B, 3));
    * ``batch['gt_nusc_boxes']``: B lists of GT box dicts in the ground-truth
      form of :func:`evaluate_nuscenes` (global frame, with ``num_pts``);
    * ``predictions[i]``: the detector's dict of sample i: ``boxes_3d`` (K, 7 or 9) in the sample's lidar
      frame, ``scores_3d`` (K,), ``labels_3d`` (K,) indices into ``classes``. The submission boxes are made
      here (:func:`~nsmae.evaluation.nuscenes.format.submission_boxes`).

    A sample seen twice (DDP samplers pad the last batch with repeats) is
    counted once. ``compute_metrics`` returns :func:`flatten_nuscenes_metrics`;
    ``format_results`` writes the submission JSON.

    Args:
        config: keys of :data:`DETECTION_CVPR_2019` to override (None: the official config).
        prefix: prefix of every returned name.
        classes: the class names the predicted labels index (the config's class list; nuScenes
            detection names).
        format_only: only collect the submission (a test split without labels, as mmdet3d's
            ``format_only``): no ``gt_nusc_boxes`` are needed and ``compute_metrics`` returns nothing;
            ``test.py --out`` writes the submission JSON.
    """

    def __init__(self, config: dict | None = None, prefix: str | None = None, classes: Sequence[str] = CLASSES,
                 format_only: bool = False):
        super().__init__(prefix=prefix)
        self.config = _resolve_config(config)
        self.classes = tuple(classes)
        self.format_only = bool(format_only)

    def process(self, batch: dict, predictions: list) -> None:
        needed = ("sample_token", "ego_translation") + (() if self.format_only else ("gt_nusc_boxes",))
        for key in needed:
            if key not in batch:
                hint = ("; for a split without labels set format_only=True" if key == "gt_nusc_boxes" else "")
                raise DataError(f"NuScenesMetric: the batch has no {key!r} (it has {sorted(batch)}){hint}")
        tokens, egos = batch["sample_token"], _to_list(batch["ego_translation"])
        gts = batch["gt_nusc_boxes"] if not self.format_only else [[] for _ in tokens]
        if not len(tokens) == len(egos) == len(gts) == len(predictions):
            raise DataError(f"NuScenesMetric: batch sizes differ: {len(tokens)} sample_token, {len(egos)} "
                            f"ego_translation, {len(gts)} gt_nusc_boxes, {len(predictions)} predictions")
        preds = submission_boxes(batch, predictions, self.classes)
        for token, ego, gt_boxes, pred_boxes in zip(tokens, egos, gts, preds):
            self.results.append({"sample_token": token, "ego_translation": ego,
                                 "gt": list(gt_boxes), "pred": pred_boxes})

    @staticmethod
    def _unique(results: list) -> list:
        """The results of each sample once (the first copy), in order."""
        seen, out = set(), []
        for r in results:
            if r["sample_token"] not in seen:
                seen.add(r["sample_token"])
                out.append(r)
        return out

    def compute_metrics(self, results: list) -> dict[str, float]:
        if self.format_only:
            return {}
        if not results:
            raise DataError("NuScenesMetric: no samples were evaluated (is the evaluation split empty?); the nuScenes "
                            "metrics of zero samples are undefined")
        gt: dict[str, dict] = {"samples": {}, "results": {}}
        pred: dict[str, dict] = {"results": {}}
        for r in self._unique(results):
            token = r["sample_token"]
            gt["samples"][token] = {"ego_translation": r["ego_translation"]}
            gt["results"][token] = r["gt"]
            pred["results"][token] = r["pred"]
        metrics = evaluate_nuscenes(gt, pred, self.config, gt_source="NuScenesMetric: batch['gt_nusc_boxes']",
                                    pred_source="NuScenesMetric: the detector's submission boxes")
        return flatten_nuscenes_metrics(metrics)

    def format_results(self, results: list, out: str | os.PathLike) -> str:
        """Write the submission JSON of ``results`` as ``<stem>_nusc.json`` beside ``out``; returns a note."""
        out = Path(out)
        path = out.with_name(out.stem + "_nusc.json")
        sub = submission({r["sample_token"]: r["pred"] for r in self._unique(results)})
        try:
            atomic_write_json(path, sub)
        except OSError as e:
            raise DataError(f"cannot write the nuScenes submission {str(path)!r}: {e.strerror or e}") from e
        return f"nuScenes submission ({len(sub['results'])} samples) written to {path}"
