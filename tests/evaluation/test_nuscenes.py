"""Tests of nsmae.evaluation.nuscenes: hand-worked cases, devkit rules, bad input, CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from nsmae.errors import DataError
from nsmae.evaluation.nuscenes import (
    DETECTION_CVPR_2019,
    NuScenesMetric,
    evaluate_nuscenes,
    flatten_nuscenes_metrics,
    main,
    submission_boxes,
)
from nsmae.registry import METRICS
from nsmae.structures import ATTRIBUTES, CLASSES, lidar_boxes_to_nusc

ATTR = {"car": "vehicle.parked", "truck": "vehicle.moving", "bus": "vehicle.stopped", "trailer": "vehicle.parked",
        "construction_vehicle": "vehicle.parked", "pedestrian": "pedestrian.moving", "motorcycle": "cycle.with_rider",
        "bicycle": "cycle.without_rider", "barrier": "", "traffic_cone": ""}


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def box(token, x, y, name="car", score=None, yaw=0.0, size=(2.0, 4.0, 1.5), vel=(0.0, 0.0), attr=None,
        num_pts=10):
    """A box dict: a prediction when ``score`` is given, else a GT box."""
    b = {"sample_token": token, "translation": [float(x), float(y), 1.0], "size": list(size),
         "rotation": yaw_quat(yaw), "velocity": list(vel), "detection_name": name,
         "attribute_name": ATTR[name] if attr is None else attr}
    if score is None:
        b["num_pts"] = num_pts
    else:
        b["detection_score"] = float(score)
    return b


def make_gt(boxes_by_sample, ego=None):
    ego = ego or {}
    return {"samples": {t: {"ego_translation": list(ego.get(t, (0.0, 0.0, 0.0)))} for t in boxes_by_sample},
            "results": {t: list(b) for t, b in boxes_by_sample.items()}}


def make_pred(boxes_by_sample):
    return {"meta": {"use_lidar": True}, "results": {t: list(b) for t, b in boxes_by_sample.items()}}


# ------------------------------------------------------------------ hand-worked
def test_hand_worked_ap_and_tp_errors():
    # Two GT cars; predictions by score: 0.9 false positive (10 m away), 0.8 on GT a (0.1 m off),
    # 0.7 on GT b (0.3 m off). tp = [0, 1, 2], fp = [1, 1, 1]: precision [0, 1/2, 2/3] at recall [0, 1/2, 1],
    # so on the 101 recall points r: precision r on [0, 0.5] and 0.5 + (r - 0.5) / 3 on [0.5, 1].
    # calc_ap over r = 0.11 .. 1.00 of (p - 0.1): sum_{i=11..50} (i - 10) / 100 = 8.2 and
    # sum_{i=51..100} (0.4 + (i - 50) / 300) = 24.25; AP = 32.45 / 90 / 0.9 = 32.45 / 81.
    gt = make_gt({"s": [box("s", 0, 5), box("s", 20, 5)]})
    pred = make_pred({"s": [box("s", 10, -5, score=0.9), box("s", 0.1, 5, score=0.8),
                            box("s", 20.3, 5, score=0.7)]})
    m = evaluate_nuscenes(gt, pred)
    for th in ("0.5", "1.0", "2.0", "4.0"):
        assert m["ap"]["car"][th] == pytest.approx(32.45 / 81, abs=1e-12)
    # Confidence interpolates to 0.9 - 0.2 r. The cumulative mean translation error of the matches is a = 0.1
    # at conf 0.8 and (a + b) / 2 at conf 0.7 (b = 0.3): e(r) = a on r <= 0.5, (a + b) / 2 + (1 - r)(a - b) on
    # [0.5, 1]. calc_tp averages r = 0.11 .. 1.00: (40 a + 50 (a + b) / 2 + 12.25 (a - b)) / 90.
    assert m["per_class_tp"]["car"]["trans_err"] == pytest.approx((77.25 * 0.1 + 12.75 * 0.3) / 90, abs=1e-9)
    for name in CLASSES[1:]:
        assert m["ap"][name] == {"0.5": 0.0, "1.0": 0.0, "2.0": 0.0, "4.0": 0.0}
    assert m["mAP"] == pytest.approx(32.45 / 81 / 10, abs=1e-12)
    assert m["num_gt"]["car"] == 2 and m["num_pred"]["car"] == 3


def test_threshold_dependent_matches():
    # One GT, one prediction 1.5 m away: a match at 2 and 4 m only. At 0.5 and 1 m it is a false positive: AP 0.
    gt = make_gt({"s": [box("s", 0, 5)]})
    pred = make_pred({"s": [box("s", 1.5, 5, score=0.5)]})
    ap = evaluate_nuscenes(gt, pred)["ap"]["car"]
    assert ap == pytest.approx({"0.5": 0.0, "1.0": 0.0, "2.0": 1.0, "4.0": 1.0})


def test_greedy_matching_takes_closest_free_gt():
    # GT a at x=0 and b at x=1.2; the top prediction at x=0.7 takes b (0.5 m, closer than a at 0.7 m);
    # the second at x=-0.4 then takes a. At 0.5 m, the top prediction misses (0.5 is not < 0.5), the second
    # hits a; so precision [0, 1/2], recall [0, 1/2]: AP = sum_{i=11..50} max(0, i/100 - 0.1) / 90 / 0.9.
    gt = make_gt({"s": [box("s", 0, 0), box("s", 1.2, 0)]})
    pred = make_pred({"s": [box("s", 0.7, 0, score=0.9), box("s", -0.4, 0, score=0.8)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["ap"]["car"]["1.0"] == pytest.approx(1.0)
    expected = sum(max(0.0, i / 100 - 0.1) for i in range(11, 51)) / 90 / 0.9
    assert m["ap"]["car"]["0.5"] == pytest.approx(expected, abs=1e-12)
    # At 1 m both match: translation errors 0.5 then 0.4; conf is constant on recall > 0.5.
    assert 0.4 < m["per_class_tp"]["car"]["trans_err"] < 0.5


def test_identical_predictions_score_one():
    boxes = {}
    for k, name in enumerate(CLASSES):
        t = f"s{k}"
        boxes[t] = [box(t, 5 + j, 3 * j, name=name, yaw=0.3 * j, vel=(j, -j)) for j in range(3)]
    gt = make_gt(boxes)
    pred = make_pred({t: [dict({k: v for k, v in b.items() if k != "num_pts"}, detection_score=0.9 - 0.1 * j)
                          for j, b in enumerate(bs)] for t, bs in boxes.items()})
    m = evaluate_nuscenes(gt, pred)
    assert m["mAP"] == pytest.approx(1.0)
    assert m["NDS"] == pytest.approx(1.0)
    for name in CLASSES:
        assert all(v == pytest.approx(1.0) for v in m["ap"][name].values())
        for metric, err in m["per_class_tp"][name].items():
            undefined = (name == "traffic_cone" and metric in ("orient_err", "vel_err", "attr_err")) or (
                name == "barrier" and metric in ("vel_err", "attr_err"))
            assert math.isnan(err) if undefined else err == pytest.approx(0.0, abs=1e-12), (name, metric)
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in m["tp_errors"].values())


@pytest.mark.parametrize("name, expected", [("barrier", 0.0), ("car", math.pi)])
def test_orientation_period(name, expected):
    gt = make_gt({"s": [box("s", 5, 5, name=name, yaw=0.2)]})
    pred = make_pred({"s": [box("s", 5, 5, name=name, yaw=0.2 + math.pi, score=0.5)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["per_class_tp"][name]["orient_err"] == pytest.approx(expected, abs=1e-9)
    # beside it, the error with period pi: a reversed box is right there (a front / back flip, not a bad head)
    assert m["orient_err_pi"][name] == pytest.approx(0.0, abs=1e-9)
    flat = flatten_nuscenes_metrics(m)
    assert flat[f"{name}_orient_err_pi"] == pytest.approx(0.0, abs=1e-9) and "mAOE_pi" in flat


def test_orientation_error_with_period_pi_by_hand():
    # yaw off by pi + 0.3: 2 pi period error pi - 0.3, pi period error 0.3; NDS uses the first only
    gt = make_gt({"s": [box("s", 5, 5, name="car", yaw=0.1)]})
    pred = make_pred({"s": [box("s", 5, 5, name="car", yaw=0.1 + math.pi + 0.3, score=0.5)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["per_class_tp"]["car"]["orient_err"] == pytest.approx(math.pi - 0.3, abs=1e-9)
    assert m["orient_err_pi"]["car"] == pytest.approx(0.3, abs=1e-9)
    assert math.isnan(m["orient_err_pi"]["traffic_cone"])  # undefined, as the devkit's orient_err


def test_scale_velocity_attribute_errors():
    gt = make_gt({"s": [box("s", 5, 5, size=(2, 4, 1), vel=(1, 0), attr="vehicle.moving")]})
    pred = make_pred({"s": [box("s", 5, 5, size=(1, 4, 2), vel=(4, 4), attr="vehicle.parked", score=0.5)]})
    tp = evaluate_nuscenes(gt, pred)["per_class_tp"]["car"]
    # Intersection 1 * 4 * 1 = 4, union 8 + 8 - 4 = 12.
    assert tp["scale_err"] == pytest.approx(1 - 4 / 12)
    assert tp["vel_err"] == pytest.approx(5.0)
    assert tp["attr_err"] == pytest.approx(1.0)
    assert tp["trans_err"] == pytest.approx(0.0)


def test_gt_without_attribute_or_velocity_is_ignored():
    gt = make_gt({"s": [box("s", 5, 5, attr=""), box("s", 9, 5, vel=(math.nan, math.nan))]})
    gt["results"]["s"][1]["velocity"] = [None, None]  # JSON null: unknown, as NaN
    pred = make_pred({"s": [box("s", 5, 5, score=0.9, vel=(3, 4)), box("s", 9, 5, score=0.8)]})
    tp = evaluate_nuscenes(gt, pred)["per_class_tp"]["car"]
    assert tp["attr_err"] == pytest.approx(0.0)  # only the second GT has an attribute, and it is right
    assert tp["vel_err"] == pytest.approx(5.0)  # only the first GT has a velocity


def test_class_range_filter_uses_ego_distance():
    # Ego at (100, 0): the car at x=110 is 10 m away (kept), at x=155 it is 55 m away (> 50: removed, both the
    # unmatched GT there and the high-scoring false positive). A pedestrian 45 m away (> 40) is removed too.
    ego = {"s": (100.0, 0.0, 0.0)}
    gt = make_gt({"s": [box("s", 110, 0), box("s", 155, 0), box("s", 100, 45, name="pedestrian")]}, ego)
    pred = make_pred({"s": [box("s", 110, 0, score=0.5), box("s", 100, 54.9, score=0.9),
                            box("s", 100, 45, name="pedestrian", score=0.9)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["num_gt"]["car"] == 1 and m["num_pred"]["car"] == 1
    assert m["num_gt"]["pedestrian"] == 0 and m["num_pred"]["pedestrian"] == 0
    assert m["ap"]["car"]["0.5"] == pytest.approx(1.0)
    # Without the ego offset, the kept car would be 110 m away.
    m0 = evaluate_nuscenes(make_gt({"s": gt["results"]["s"]}), pred)
    assert m0["num_gt"]["car"] == 0


def test_gt_without_points_is_removed():
    # GT b has num_pts == 0: it is removed, so the prediction on it is a false positive (the devkit's rule);
    # with the lower score it comes after the true positive, so AP stays 1.
    gt = make_gt({"s": [box("s", 5, 5), box("s", 15, 5, num_pts=0)]})
    pred = make_pred({"s": [box("s", 5, 5, score=0.9)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["num_gt"]["car"] == 1
    assert m["ap"]["car"]["2.0"] == pytest.approx(1.0)


def test_empty_predictions_give_zeros():
    gt = make_gt({"a": [box("a", 5, 5)], "b": []})
    m = evaluate_nuscenes(gt, make_pred({"a": [], "b": []}))
    assert m["mAP"] == 0.0 and m["NDS"] == 0.0
    assert m["tp_errors"] == {k: 1.0 for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")}
    # Every sample must be in the submission, as the devkit requires (an empty list where nothing was detected).
    with pytest.raises(DataError, match=r"'results' lacks 1 of the 2 samples of the ground truth \('b'\)"):
        evaluate_nuscenes(gt, make_pred({"a": []}))


def test_nds_formula():
    gt = make_gt({"s": [box("s", 5, 5, vel=(0, 0))]})
    pred = make_pred({"s": [box("s", 5.3, 5, vel=(3, 0), score=0.5)]})
    m = evaluate_nuscenes(gt, pred)
    te = m["tp_errors"]
    assert m["mAP"] == pytest.approx(0.1)
    # vel_err 3 > 1 is capped at a score of 0; the other classes have TP errors 1 (no predictions).
    assert te["vel_err"] == pytest.approx((3.0 + 1.0 * 7) / 8)
    expected = (5 * m["mAP"] + sum(max(0.0, 1 - e) for e in te.values())) / 10
    assert m["NDS"] == pytest.approx(expected)


def test_score_ties_follow_devkit_order():
    # Equal scores: the devkit processes the later box first. The second box (x=0.6) then takes the only GT at
    # 1 m, the first (x=0.2) is a false positive: precision 1 then 1/2 at recall 1: AP 1, trans_err 0.6.
    gt = make_gt({"s": [box("s", 0, 5)]})
    pred = make_pred({"s": [box("s", 0.2, 5, score=0.5), box("s", 0.6, 5, score=0.5)]})
    m = evaluate_nuscenes(gt, pred)
    assert m["per_class_tp"]["car"]["trans_err"] == pytest.approx(0.6)


def test_config_override():
    gt = make_gt({"s": [box("s", 45, 0)]})
    pred = make_pred({"s": [box("s", 45, 0, score=0.5)]})
    ranges = dict(DETECTION_CVPR_2019["class_range"], car=40)
    assert evaluate_nuscenes(gt, pred, {"class_range": ranges})["num_gt"]["car"] == 0
    assert evaluate_nuscenes(gt, pred)["num_gt"]["car"] == 1


# ------------------------------------------------------------------ bad input
def _valid():
    return make_gt({"s": [box("s", 5, 5)]}), make_pred({"s": [box("s", 5, 5, score=0.5)]})


@pytest.mark.parametrize("mutate, match", [
    (lambda p: p["results"].update(x=[]), r"sample 'x' is not in the ground truth"),
    (lambda p: p["results"]["s"][0].update(detection_name="lorry"),
     r"sample 's', box 0, field 'detection_name'.*lorry"),
    (lambda p: p["results"]["s"][0].update(rotation=[1.0, 0.0, 0.0, 0.1]), r"box 0, field 'rotation'.*unit quaternion"),
    (lambda p: p["results"]["s"][0].update(translation=[1.0, math.nan, 0.0]), r"box 0, field 'translation'.*finite"),
    (lambda p: p["results"]["s"][0].update(velocity=[math.inf, 0.0]), r"box 0, field 'velocity'.*finite"),
    (lambda p: p["results"]["s"][0].update(detection_score=math.nan), r"box 0, field 'detection_score'"),
    (lambda p: p["results"]["s"][0].pop("size"), r"sample 's', box 0, field 'size': missing"),
    (lambda p: p["results"]["s"][0].update(size=[1.0, 2.0]),
     r"field 'size': got \[1.0, 2.0\] \(2 elements\); expected a list of 3 numbers"),
    (lambda p: p["results"]["s"][0].update(size=[1.0, 0.0, 2.0]),
     r"field 'size': got \[1.0, 0.0, 2.0\]; expected 3 sizes > 0"),
    (lambda p: p["results"]["s"][0].update(attribute_name="flying"), r"field 'attribute_name'.*flying"),
    (lambda p: p["results"]["s"][0].update(sample_token="t"), r"field 'sample_token'"),
    (lambda p: p["results"]["s"].extend([box("s", 9, 9, score=0.1)] * 499), r"has 501 boxes; expected at most 500"),
])
def test_bad_predictions_raise(mutate, match):
    gt, pred = _valid()
    pred["results"]["s"].append(box("s", 7, 7, score=0.4))
    mutate(pred)
    with pytest.raises(DataError, match=match):
        evaluate_nuscenes(gt, pred)


def test_bad_box_index_is_reported():
    gt, pred = _valid()
    pred["results"]["s"] += [box("s", 7, 7, score=0.4), box("s", 8, 8, score=0.3, name="plane", attr="")]
    with pytest.raises(DataError, match=r"predictions: sample 's', box 2, field 'detection_name'"):
        evaluate_nuscenes(gt, pred)


def test_bad_ground_truth_raises():
    gt, pred = _valid()
    gt["results"]["s"][0].pop("num_pts")
    with pytest.raises(DataError, match=r"ground truth: sample 's', box 0, field 'num_pts': missing"):
        evaluate_nuscenes(gt, pred)
    gt, pred = _valid()
    del gt["samples"]["s"]["ego_translation"]
    with pytest.raises(DataError, match=r"'ego_translation'"):
        evaluate_nuscenes(gt, pred)
    gt, pred = _valid()
    with pytest.raises(DataError, match=r"'results'"):
        evaluate_nuscenes(gt, {"meta": {}})


# ------------------------------------------------------------------ metric and CLI
def _detector_batch():
    """Two samples, one GT box each, a detector's lidar-frame predictions of them and the batch they came in.

    Lidar = ego = global (identity poses, as tensors like a collated batch), so a lidar box at (5, 5, 1)
    with ``(dx, dy, dz) = (4, 2, 1.5)`` is the global box ``box(token, 5, 5)`` (size w, l, h = 2, 4, 1.5).
    """
    gt = [[box("a", 5, 5)], [box("b", 5, 5, name="pedestrian")]]
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    batch = {"sample_token": ["a", "b"], "ego_translation": np.zeros((2, 3)), "gt_nusc_boxes": gt,
             "lidar2ego": eye, "ego2global": eye}
    lidar_box = torch.tensor([[5.0, 5.0, 1.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    preds = [{"boxes_3d": lidar_box, "scores_3d": torch.tensor([0.9]), "labels_3d": torch.tensor([c])}
             for c in (CLASSES.index("car"), CLASSES.index("pedestrian"))]
    return batch, preds, gt


def test_metric_class_flat_output():
    metric = METRICS.build({"type": "NuScenesMetric", "prefix": "val/"})
    assert isinstance(metric, NuScenesMetric)
    batch, preds, gt = _detector_batch()
    metric.process(batch, preds)
    metric.process({k: v[:1] for k, v in batch.items()}, preds[:1])  # a DDP-padding repeat, counted once
    out = metric.evaluate()
    assert out["val/mAP"] == pytest.approx(0.2)
    assert out["val/car_AP_2.0"] == pytest.approx(1.0)
    assert out["val/pedestrian_trans_err"] == pytest.approx(0.0)
    assert "val/traffic_cone_orient_err" not in out
    assert {"val/NDS", "val/mATE", "val/mASE", "val/mAOE", "val/mAVE", "val/mAAE"} <= set(out)
    # the metric's submission boxes are the structures' conversion of the lidar-frame boxes
    subs = [lidar_boxes_to_nusc(p["boxes_3d"], p["scores_3d"], p["labels_3d"], t, np.eye(4), np.eye(4))
            for p, t in zip(preds, "ab")]
    assert submission_boxes(batch, preds) == subs
    np.testing.assert_allclose(subs[0][0]["translation"], gt[0][0]["translation"])
    np.testing.assert_allclose(subs[0][0]["size"], gt[0][0]["size"])
    direct = evaluate_nuscenes(make_gt({"a": gt[0], "b": gt[1]}), make_pred({"a": subs[0], "b": subs[1]}))
    assert flatten_nuscenes_metrics(direct)["NDS"] == pytest.approx(out["val/NDS"])


def test_metric_labels_index_its_classes_and_writes_the_submission(tmp_path):
    batch, preds, gt = _detector_batch()
    reordered = ("pedestrian",) + tuple(c for c in CLASSES if c != "pedestrian")  # a config's own class order
    preds = [{**p, "labels_3d": torch.tensor([reordered.index(CLASSES[int(p["labels_3d"][0])])])} for p in preds]
    metric = NuScenesMetric(classes=reordered)
    metric.process(batch, preds)
    metric.process({k: v[1:] for k, v in batch.items()}, preds[1:])  # a repeat: written once
    assert metric.evaluate()["car_AP_2.0"] == pytest.approx(1.0)
    note = metric.format_results(metric.results, tmp_path / "results.json")
    sub = json.loads((tmp_path / "results_nusc.json").read_text())
    assert "2 samples" in note and set(sub) == {"meta", "results"} and list(sub["results"]) == ["a", "b"]
    assert [b["detection_name"] for b in sub["results"]["b"]] == ["pedestrian"]
    assert evaluate_nuscenes(make_gt({"a": gt[0], "b": gt[1]}), sub)["mean_dist_aps"]["pedestrian"] == pytest.approx(1)


def test_format_only_writes_the_submission_of_an_unlabelled_split(tmp_path):
    batch, preds, gt = _detector_batch()
    unlabelled = {k: v for k, v in batch.items() if k != "gt_nusc_boxes"}
    with pytest.raises(DataError, match="no 'gt_nusc_boxes'.*format_only=True"):
        NuScenesMetric().process(unlabelled, preds)
    metric = NuScenesMetric(format_only=True)
    metric.process(unlabelled, preds)
    assert metric.evaluate() == {}
    metric.format_results(metric.results, tmp_path / "results.json")
    sub = json.loads((tmp_path / "results_nusc.json").read_text())
    assert sub["results"] == {"a": submission_boxes(batch, preds)[0], "b": submission_boxes(batch, preds)[1]}
    assert evaluate_nuscenes(make_gt({"a": gt[0], "b": gt[1]}), sub)["mean_dist_aps"]["car"] == pytest.approx(1)


def test_metric_needs_poses_and_detector_boxes():
    batch, preds, _ = _detector_batch()
    metric = NuScenesMetric()
    with pytest.raises(DataError, match="'lidar2ego'"):
        metric.process({k: v for k, v in batch.items() if k != "lidar2ego"}, preds)
    with pytest.raises(DataError, match=r"prediction 1 \(sample b\) needs \['boxes_3d'"):
        metric.process(batch, [preds[0], {"masks_bev": torch.zeros(1)}])


def test_cli_writes_metrics(tmp_path, capsys):
    gt, pred = _valid()
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    out = tmp_path / "out" / "metrics.json"
    assert main(["--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "pred.json"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "NDS:" in printed and "car" in printed
    written = json.loads(out.read_text())
    assert written["ap"]["car"]["2.0"] == pytest.approx(1.0)
    assert written["per_class_tp"]["traffic_cone"]["orient_err"] is None
    assert set(written["tp_errors"]) == {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"}
    assert [p.name for p in out.parent.iterdir()] == ["metrics.json"]


def test_cli_bad_input_exits_2(tmp_path):
    gt, pred = _valid()
    pred["results"]["s"][0]["rotation"] = [2.0, 0.0, 0.0, 0.0]
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    r = subprocess.run([sys.executable, "-m", "nsmae.evaluation.nuscenes", "--gt", str(tmp_path / "gt.json"),
                        "--pred", str(tmp_path / "pred.json")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "box 0, field 'rotation'" in r.stderr
    assert main(["--gt", str(tmp_path / "missing.json"), "--pred", str(tmp_path / "pred.json")]) == 2


# ------------------------------------------------------------------ against the devkit
def random_box_sets(seed: int, n_samples: int = 30, noise: float = 1.2):
    """Random GT and noisy predictions over all classes, with ties, NaN GT velocities, empty attributes,
    zero-point GT, tilted boxes and boxes beyond the class ranges."""
    rng = np.random.default_rng(seed)
    family = {"motorcycle": "cycle.", "bicycle": "cycle.", "pedestrian": "pedestrian.", "barrier": "-",
              "traffic_cone": "-"}
    valid = {n: [""] + [a for a in ATTRIBUTES if a.startswith(family.get(n, "vehicle."))] for n in CLASSES}
    gt, pred, ego = {}, {}, {}
    for s in range(n_samples):
        t = f"sample{s}"
        e = rng.uniform(-500, 500, 3)
        ego[t] = e.tolist()
        g_list, p_list = [], []
        for _ in range(int(rng.integers(0, 25))):
            name = str(rng.choice(CLASSES))
            q = rng.normal(size=4) * [1, 0.05, 0.05, 1]
            b = {"sample_token": t, "translation": (e + [*rng.uniform(-60, 60, 2), rng.normal()]).tolist(),
                 "size": rng.uniform(0.3, 5, 3).tolist(), "rotation": (q / np.linalg.norm(q)).tolist(),
                 "velocity": rng.normal(0, 3, 2).tolist() if rng.random() > 0.1 else [math.nan, math.nan],
                 "detection_name": name, "attribute_name": str(rng.choice(valid[name])),
                 "num_pts": int(rng.integers(0, 4))}
            g_list.append(b)
            for _ in range(int(rng.integers(0, 3))):  # detections of this object, some duplicated
                q2 = np.asarray(b["rotation"]) + rng.normal(0, 0.3, 4)
                p_list.append({
                    "sample_token": t,
                    "translation": (np.asarray(b["translation"]) + rng.normal(0, noise, 3)).tolist(),
                    "size": (np.asarray(b["size"]) * rng.uniform(0.7, 1.3, 3)).tolist(),
                    "rotation": (q2 / np.linalg.norm(q2)).tolist(),
                    "velocity": rng.normal(0, 3, 2).tolist(),
                    "detection_name": (p_name := name if rng.random() > 0.1 else str(rng.choice(CLASSES))),
                    "detection_score": float(np.round(rng.random(), 1)),  # many ties
                    "attribute_name": str(rng.choice(valid[p_name]))})
        for _ in range(int(rng.integers(0, 10))):  # false positives
            q = rng.normal(size=4)
            p_list.append({"sample_token": t, "translation": (e + rng.uniform(-55, 55, 3)).tolist(),
                           "size": rng.uniform(0.3, 5, 3).tolist(), "rotation": (q / np.linalg.norm(q)).tolist(),
                           "velocity": rng.normal(0, 3, 2).tolist(), "detection_name": (fp := str(rng.choice(CLASSES))),
                           "detection_score": float(rng.random()), "attribute_name": str(rng.choice(valid[fp]))})
        gt[t], pred[t] = g_list, p_list
    return ({"samples": {t: {"ego_translation": ego[t]} for t in gt}, "results": gt},
            {"meta": {}, "results": pred})


def devkit_metrics(gt: dict, pred: dict) -> dict:
    """The devkit's DetectionEval.evaluate on the same boxes, with a stand-in for the database."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetrics

    class FakeNusc:  # what add_center_dist and filter_eval_boxes read: the ego pose, no bike racks
        def get(self, table, token):
            return {"sample": {"data": {"LIDAR_TOP": token}, "anns": []}, "sample_data": {"ego_pose_token": token},
                    "ego_pose": {"translation": gt["samples"][token]["ego_translation"]}}[table]

    cfg = config_factory("detection_cvpr_2019")
    nusc = FakeNusc()
    gt_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, EvalBoxes.deserialize(gt["results"], DetectionBox)),
                                 cfg.class_range)
    pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, EvalBoxes.deserialize(pred["results"], DetectionBox)),
                                   cfg.class_range)
    metrics = DetectionMetrics(cfg)
    for name in cfg.class_names:
        mds = {th: accumulate(gt_boxes, pred_boxes, name, cfg.dist_fcn_callable, th) for th in cfg.dist_ths}
        for th, md in mds.items():
            metrics.add_label_ap(name, th, calc_ap(md, cfg.min_recall, cfg.min_precision))
        for m in TP_METRICS:
            undefined = (name == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")) or (
                name == "barrier" and m in ("attr_err", "vel_err"))
            metrics.add_label_tp(name, m, np.nan if undefined else calc_tp(mds[cfg.dist_th_tp], cfg.min_recall, m))
    return metrics.serialize()


def max_abs_difference(ours: dict, theirs: dict) -> float:
    pairs = [(ours["mAP"], theirs["mean_ap"]), (ours["NDS"], theirs["nd_score"])]
    pairs += [(ours["tp_errors"][m], theirs["tp_errors"][m]) for m in theirs["tp_errors"]]
    for name in CLASSES:
        pairs += [(ours["ap"][name][str(th)], ap) for th, ap in theirs["label_aps"][name].items()]
        pairs += [(ours["per_class_tp"][name][m], v) for m, v in theirs["label_tp_errors"][name].items()]
    diff = 0.0
    for a, b in pairs:
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b)
        else:
            diff = max(diff, abs(a - b))
    return diff


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_devkit_if_installed(seed):
    pytest.importorskip("nuscenes")
    gt, pred = random_box_sets(seed)
    assert max_abs_difference(evaluate_nuscenes(gt, pred), devkit_metrics(gt, pred)) < 1e-6
