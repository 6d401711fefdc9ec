"""KITTI AP_R40 evaluation: label files, box conversion, the devkit's rules, the CLI, real labels."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae.errors import DataError
from nsmae.evaluation.kitti import MIN_OVERLAPS, KittiMetric, evaluate_kitti, kitti_annos, main
from nsmae.evaluation.kitti import metric as kitti_metric
from nsmae.ops import box_iou_3d, box_iou_rotated_bev
from nsmae.registry import METRICS
from nsmae.structures import (
    KITTI_CLASSES,
    kitti_to_nsmae_boxes,
    lidar_boxes_to_kitti_anno,
    nsmae_to_kitti_boxes,
    read_kitti_label,
    write_kitti_label,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti_object_3frames"
LABELS = DATA / "training" / "label_2"


# ------------------------------------------------------------------------------------- helpers
def _obj(name="Car", x=0.0, z=20.0, ry=0.0, h2d=50.0, u=100.0, occ=0, trunc=0.0, score=None, dims=None):
    """One object: a 3D box at camera (x, 1.5, z) and a 2D box of height ``h2d`` px at column ``u``."""
    dims = dims or {"Car": (1.5, 1.6, 3.9), "Van": (2.0, 1.9, 5.0)}.get(name, (1.7, 0.6, 0.8))
    return dict(
        name=name,
        bbox=(u, 100.0, u + 60.0, 100.0 + h2d),
        loc=(x, 1.5, z),
        dims=dims,
        ry=ry,
        occ=occ,
        trunc=trunc,
        score=score,
    )


def _anno(objs, with_score=None):
    with_score = any(o["score"] is not None for o in objs) if with_score is None else with_score
    anno = {
        "name": np.array([o["name"] for o in objs], dtype=str),
        "truncated": np.array([o["trunc"] for o in objs], dtype=np.float64),
        "occluded": np.array([o["occ"] for o in objs], dtype=np.int64),
        "alpha": np.full(len(objs), -10.0),
        "bbox": np.array([o["bbox"] for o in objs], dtype=np.float64).reshape(-1, 4),
        "dimensions": np.array([o["dims"] for o in objs], dtype=np.float64).reshape(-1, 3),
        "location": np.array([o["loc"] for o in objs], dtype=np.float64).reshape(-1, 3),
        "rotation_y": np.array([o["ry"] for o in objs], dtype=np.float64),
    }
    if with_score:
        anno["score"] = np.array([1.0 if o["score"] is None else o["score"] for o in objs], dtype=np.float64)
    return anno


def _as_prediction(anno, score=1.0):
    out = {k: v.copy() for k, v in anno.items() if k != "score"}
    keep = out["name"] != "DontCare"
    out = {k: v[keep] for k, v in out.items()}
    out["score"] = np.full(int(keep.sum()), score)
    return out


GT_15 = "Car 0.00 0 1.85 387.63 181.54 423.81 223.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n"


# --------------------------------------------------------------------------------- label files
def test_read_kitti_label_layout(tmp_path):
    p = tmp_path / "000001.txt"
    p.write_text(
        GT_15 + "\n" + "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n"
    )
    anno = read_kitti_label(p)
    assert list(anno["name"]) == ["Car", "DontCare"]
    assert "score" not in anno
    assert anno["bbox"].shape == (2, 4) and anno["bbox"].dtype == np.float64
    np.testing.assert_allclose(anno["dimensions"][0], [1.67, 1.87, 3.69])  # h, w, l: file order
    np.testing.assert_allclose(anno["location"][0], [-16.53, 2.39, 58.49])
    assert anno["occluded"].tolist() == [0, -1] and anno["rotation_y"][0] == pytest.approx(1.57)
    p.write_text(GT_15.strip() + " 0.75\n")
    assert read_kitti_label(p, with_score=True)["score"].tolist() == [0.75]
    p.write_text("")
    assert read_kitti_label(p, with_score=True)["score"].shape == (0,)


@pytest.mark.parametrize(
    "text,with_score,pattern",
    [
        ("Car 0.0 0 1.0 1 2 3\n", False, r":1: expected 15 \(or 16 with a score\) columns, got 7"),
        (GT_15, True, r":1: expected 16 \(with score\) columns, got 15"),
        (GT_15 + GT_15.strip() + " 0.5\n", False, r":2: expected 15, like line 1 columns, got 16"),
        (
            GT_15 + GT_15.replace(" 1.67 ", " tall "),
            False,
            r":2: field 'height' \(column 9\) is not a number: 'tall'",
        ),
        (GT_15.replace(" 58.49 ", " nan "), False, r":1: field 'z' \(column 14\) is 'nan'"),
        (GT_15.strip() + " inf\n", True, r":1: field 'score' \(column 16\) is 'inf'"),
        (
            GT_15.replace(" 0 1.85 ", " 0.5 1.85 "),
            False,
            r":1: field 'occluded' \(column 3\) must be an integer",
        ),
    ],
)
def test_read_kitti_label_errors_name_file_line_and_field(tmp_path, text, with_score, pattern):
    p = tmp_path / "000042.txt"
    p.write_text(text)
    with pytest.raises(DataError, match=pattern) as info:
        read_kitti_label(p, with_score=with_score)
    assert str(info.value).startswith(f"{p}:")


def test_write_then_read_round_trip(tmp_path):
    anno = _anno([_obj(score=0.25), _obj("Pedestrian", x=3.0, ry=-1.2, score=0.5)])
    write_kitti_label(tmp_path / "a.txt", anno)
    back = read_kitti_label(tmp_path / "a.txt", with_score=True)
    for k, v in anno.items():
        if k == "name":
            assert list(back[k]) == list(v)
        else:
            np.testing.assert_allclose(back[k], v, atol=1e-4)


# -------------------------------------------------------------------------------- conversion
def test_conversion_hand_worked():
    # A: 4 m long along +x_cam (ry = 0), 2 m wide along z, 1.5 m tall, bottom at y = 1.5.
    loc = np.array([[0.0, 1.5, 10.0], [2.0, 1.5, 10.0], [0.0, 2.25, 10.0]])
    dims = np.array([[1.5, 2.0, 4.0]] * 3)
    boxes = kitti_to_nsmae_boxes(loc, dims, np.zeros(3))
    np.testing.assert_allclose(boxes[0], [10.0, 0.0, -0.75, 4.0, 2.0, 1.5, -math.pi / 2])
    boxes = torch.from_numpy(boxes)
    # B: shifted 2 m along the length: 2 x 2 overlap -> 4 / 12 in BEV and 3D.
    assert box_iou_rotated_bev(boxes[:1], boxes[1:2]).item() == pytest.approx(1 / 3)
    assert box_iou_3d(boxes[:1], boxes[1:2]).item() == pytest.approx(1 / 3)
    # C: 0.75 m lower (y down): same footprint, half the height shared -> 6 / (12 + 12 - 6).
    assert box_iou_rotated_bev(boxes[:1], boxes[2:3]).item() == pytest.approx(1.0)
    assert box_iou_3d(boxes[:1], boxes[2:3]).item() == pytest.approx(6 / 18)
    # Heading: ry = -pi/2 points along +z_cam, i.e. forward (+X, yaw 0).
    assert kitti_to_nsmae_boxes(loc[:1], dims[:1], np.array([-math.pi / 2]))[0, 6] == pytest.approx(0.0)


def test_conversion_matches_camera_plane_overlap_and_round_trips():
    """BEV IoU of converted boxes equals the devkit's x-z-plane IoU of the camera boxes."""
    shapely_geometry = pytest.importorskip("shapely.geometry")
    rng = np.random.default_rng(0)
    n = 40
    loc = np.c_[rng.uniform(-3, 3, n), rng.uniform(1, 2, n), rng.uniform(8, 14, n)]
    dims = np.c_[rng.uniform(1, 2, n), rng.uniform(0.5, 2, n), rng.uniform(1, 5, n)]
    ry = rng.uniform(-math.pi, math.pi, n)

    def camera_polygon(i):
        # The devkit's rotated rectangle in the (x, z) plane: corners (+-l/2, +-w/2) turned by -ry.
        c, s = math.cos(ry[i]), math.sin(ry[i])
        hl, hw = dims[i, 2] / 2, dims[i, 1] / 2
        local = [(-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw)]
        pts = [(lx * c + lz * s + loc[i, 0], -lx * s + lz * c + loc[i, 2]) for lx, lz in local]
        return shapely_geometry.Polygon(pts)

    polys = [camera_polygon(i) for i in range(n)]
    ref = np.array([[p.intersection(q).area / p.union(q).area for q in polys] for p in polys])
    boxes = torch.from_numpy(kitti_to_nsmae_boxes(loc, dims, ry))
    np.testing.assert_allclose(box_iou_rotated_bev(boxes, boxes).numpy(), ref, atol=1e-9)
    assert (ref[~np.eye(n, dtype=bool)] > 0).sum() > 50

    loc2, dims2, ry2 = nsmae_to_kitti_boxes(boxes.numpy())
    np.testing.assert_allclose(loc2, loc, atol=1e-12)
    np.testing.assert_allclose(dims2, dims, atol=1e-12)
    np.testing.assert_allclose(np.cos(ry2 - ry), 1.0, atol=1e-12)


# ------------------------------------------------------------------------- the devkit's rules
def _repeat(frame_gt, frame_dt, times=41):
    return [frame_gt] * times, [frame_dt] * times


@pytest.mark.parametrize(
    "case,counted_in",
    [
        (dict(h2d=50.0), (True, True, True)),
        (dict(h2d=30.0, occ=1), (False, True, True)),  # 30 px, partly occluded: moderate and hard
        (dict(h2d=50.0, occ=2), (False, False, True)),
        (dict(h2d=50.0, occ=3), (False, False, False)),
        (dict(h2d=50.0, trunc=0.2), (False, True, True)),
        (dict(h2d=50.0, trunc=0.4), (False, False, True)),
        (dict(h2d=50.0, trunc=0.6), (False, False, False)),
        (dict(h2d=40.0), (False, True, True)),  # height must be above 40 px for easy
        (dict(h2d=25.0), (False, False, False)),
    ],
)
def test_difficulty_filtering(case, counted_in):
    """Each frame: an easy Car that is detected and a Car of ``case`` that is not.

    Where the missed Car counts it halves the recall; where it is ignored AP stays 100.
    """
    easy = _obj(x=-5.0, u=100.0)
    other = _obj(x=5.0, u=400.0, **case)
    gts, dts = _repeat(_anno([easy, other]), _anno([easy], with_score=True))
    ap = evaluate_kitti(gts, dts, classes=("Car",))["Car"]
    for metric in ("bbox", "bev", "3d"):
        for d, counted in enumerate(counted_in):
            if counted:
                assert ap[metric][d] < 60.0, (metric, d)
            else:
                assert ap[metric][d] == pytest.approx(100.0), (metric, d)


def test_neighbour_classes_dontcare_and_low_detections():
    car = _obj(x=-5.0, u=100.0)
    cases = {
        # A missed Van is ignored for Car; a Car detection on it is absorbed, not a false positive.
        "van_missed": ([car, _obj("Van", x=5.0, u=400.0)], [car], {"Car": 100.0}),
        "van_as_car": (
            [car, _obj("Van", x=5.0, u=400.0)],
            [car, _obj("Car", x=5.0, u=400.0, dims=(2.0, 1.9, 5.0))],
            {"Car": 100.0},
        ),
        # Person_sitting is the Pedestrian's neighbour; a Truck is nobody's.
        "sitting_missed": (
            [_obj("Pedestrian"), _obj("Person_sitting", x=4.0, u=400.0)],
            [_obj("Pedestrian")],
            {"Pedestrian": 100.0},
        ),
        "truck_as_car": (
            [car, _obj("Truck", x=5.0, u=400.0, dims=(1.5, 1.6, 3.9))],
            [_obj(x=-5.0, u=100.0, score=0.5), _obj("Car", x=5.0, u=400.0, score=0.9)],
            {"Car": "<100"},
        ),
    }
    for label, (gt_objs, dt_objs, expected) in cases.items():
        gts, dts = _repeat(_anno(gt_objs), _anno(dt_objs, with_score=True))
        cls, want = next(iter(expected.items()))
        ap = evaluate_kitti(gts, dts, classes=(cls,))[cls]
        for metric in ("bbox", "bev", "3d"):
            if want == "<100":
                assert ap[metric][0] < 90.0, (label, metric)
            else:
                assert ap[metric] == pytest.approx([want] * 3), (label, metric)

    # A false positive inside a DontCare region is forgiven for 'bbox' only.
    dontcare = _obj("DontCare", x=-1000.0, z=-1000.0, u=400.0, dims=(-1.0, -1.0, -1.0))
    stray = _obj("Car", x=8.0, u=405.0, score=0.9)  # above the true detection's score 0.5
    gts, dts = _repeat(_anno([car, dontcare]), _anno([_obj(x=-5.0, u=100.0, score=0.5), stray]))
    ap = evaluate_kitti(gts, dts, classes=("Car",))["Car"]
    assert ap["bbox"] == pytest.approx([100.0] * 3)
    assert ap["bev"][0] < 60.0 and ap["3d"][0] < 60.0

    # A detection below the minimum 2D height is ignored: no false positive, whatever its class.
    low = _obj("Car", x=8.0, u=405.0, h2d=20.0, score=0.9)
    gts, dts = _repeat(_anno([car]), _anno([_obj(x=-5.0, u=100.0, score=0.5), low]))
    assert evaluate_kitti(gts, dts, classes=("Car",))["Car"]["3d"] == pytest.approx([100.0] * 3)


@pytest.mark.parametrize("num_gt,expected", [(1, 0.0), (2, 2.5), (40, 97.5), (41, 100.0), (100, 100.0)])
def test_perfect_predictions_and_the_official_sampling(num_gt, expected):
    """AP_R40 skips the first of 41 score positions, as the devkit: few GT cannot reach 100."""
    frames = [_anno([_obj(x=-5.0 + (i % 3), u=100.0 + i)]) for i in range(num_gt)]
    ap = evaluate_kitti(frames, [_as_prediction(f) for f in frames], classes=("Car",))["Car"]
    for metric in ("bbox", "bev", "3d"):
        assert ap[metric] == pytest.approx([expected] * 3)


def test_perfect_predictions_give_100_for_every_class():
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(45):
        objs = [
            _obj(
                cls,
                x=float(x),
                z=float(rng.uniform(10, 40)),
                ry=float(rng.uniform(-3, 3)),
                u=float(100 + 200 * k),
            )
            for k, (cls, x) in enumerate(zip(MIN_OVERLAPS, (-12, -4, 4, 12)))
        ]
        objs.append(_obj("DontCare", x=-1000.0, z=-1000.0, u=900.0, dims=(-1.0, -1.0, -1.0)))
        frames.append(_anno(objs))
    preds = [_as_prediction(f, score=0.3 + 0.01 * i) for i, f in enumerate(frames)]
    ap = evaluate_kitti(frames, preds)
    assert ap == {c: {m: pytest.approx([100.0] * 3) for m in ("bbox", "bev", "3d")} for c in ap}
    assert list(ap) == ["Car", "Pedestrian", "Cyclist"]


def test_hand_worked_ap_with_interleaved_false_positives():
    """40 GT, each detected, each true positive followed in score by one false positive.

    The 40 thresholds are the true positives' scores; at the j-th there are j + 1 true
    and j false positives: precision (j + 1) / (2j + 1), AP_R40 = 100/40 * sum_{j=1}^{39}.
    """
    gts, dts = [], []
    for i in range(40):
        gts.append(_anno([_obj(x=-5.0, u=100.0)]))
        tp_score, fp_score = 1.0 - i / 40, 1.0 - (i + 0.5) / 40
        dts.append(_anno([_obj(x=-5.0, u=100.0, score=tp_score), _obj(x=8.0, u=600.0, score=fp_score)]))
    expected = 100 / 40 * sum((j + 1) / (2 * j + 1) for j in range(1, 40))
    ap = evaluate_kitti(gts, dts, classes=("Car",))["Car"]
    for metric in ("bbox", "bev", "3d"):
        assert ap[metric] == pytest.approx([expected] * 3, abs=1e-9)
    # Missing half the GT (80 GT, 40 found, no false positives): precision 1 up to recall 0.5.
    found = [_as_prediction(g) for g in gts] + [_anno([], with_score=True)] * 40
    ap = evaluate_kitti(gts + gts, found, classes=("Car",))["Car"]
    assert ap["3d"] == pytest.approx([50.0] * 3)


# ---------------------------------------------------- the vectorised matching vs scalar loops
def _reference_ap(gts, dts, overlaps, cls, difficulty, metric):
    """The devkit's algorithm written as plain scalar loops (one threshold, one pair at a time)."""
    min_ov = MIN_OVERLAPS[cls]
    c = cls.lower()
    neighbour = {"car": "van", "pedestrian": "person_sitting"}.get(c)
    frames, num_valid = [], 0
    for gt, dt, ov in zip(gts, dts, overlaps):
        ig = []
        for i, name in enumerate(gt["name"]):
            height = gt["bbox"][i, 3] - gt["bbox"][i, 1]
            hard = (
                gt["occluded"][i] > (0, 1, 2)[difficulty]
                or gt["truncated"][i] > (0.15, 0.3, 0.5)[difficulty]
                or height <= (40, 25, 25)[difficulty]
            )
            if name.lower() == c and not hard:
                ig.append(0)
                num_valid += 1
            elif name.lower() == neighbour or name.lower() == c:
                ig.append(1)
            else:
                ig.append(-1)
        idt = []
        for j, name in enumerate(dt["name"]):
            height = abs(dt["bbox"][j, 3] - dt["bbox"][j, 1])
            idt.append(1 if height < (40, 25, 25)[difficulty] else (0 if name.lower() == c else -1))
        dc = [gt["bbox"][i] for i, name in enumerate(gt["name"]) if name == "DontCare"]
        frames.append((ov, ig, idt, dt["score"], dt["bbox"], dc))

    def match(ov, ig, idt, score, dbox, dc, thresh, count_fp):
        used = [False] * len(idt)
        skip = [count_fp and s < thresh for s in score]
        tp = fp = fn = 0
        tps = []
        for i in range(len(ig)):
            if ig[i] == -1:
                continue
            best, best_val, best_is_low = -1, None, False
            for j in range(len(idt)):
                if idt[j] == -1 or used[j] or skip[j] or not ov[j, i] > min_ov:
                    continue
                if not count_fp:
                    if best_val is None or score[j] > best_val:
                        best, best_val = j, score[j]
                elif idt[j] == 0 and (best_val is None or best_is_low or ov[j, i] > best_val):
                    best, best_val, best_is_low = j, ov[j, i], False
                elif idt[j] == 1 and best_val is None:
                    best, best_val, best_is_low = j, 0.0, True
            if best < 0:
                fn += ig[i] == 0
                continue
            used[best] = True
            if ig[i] == 0 and idt[best] == 0:
                tp += 1
                tps.append(score[best])
        for j in range(len(idt)):
            if count_fp and idt[j] == 0 and not used[j] and not skip[j]:
                x1, y1, x2, y2 = dbox[j]
                in_dc = metric == "bbox" and any(
                    max(0.0, min(x2, d[2]) - max(x1, d[0]))
                    * max(0.0, min(y2, d[3]) - max(y1, d[1]))
                    / ((x2 - x1) * (y2 - y1))
                    > min_ov
                    for d in dc
                )
                fp += not in_dc
        return tp, fp, fn, tps

    scores = sorted((s for f in frames for s in match(*f, 0.0, False)[3]), reverse=True)
    thresholds, recall = [], 0.0
    for i, s in enumerate(scores):
        left = (i + 1) / num_valid
        right = (i + 2) / num_valid if i + 1 < len(scores) else left
        if i + 1 < len(scores) and (right - recall) < (recall - left):
            continue
        thresholds.append(s)
        recall += 1 / 40
    precision = [0.0] * 41
    for t, thresh in enumerate(thresholds):
        tp = fp = 0
        for f in frames:
            a, b, _, _ = match(*f, thresh, True)
            tp, fp = tp + a, fp + b
        precision[t] = tp / (tp + fp) if tp + fp else 0.0
    return 100 / 40 * sum(max(precision[i:]) for i in range(1, 41))


def _random_frames(rng, n_frames):
    gts, dts = [], []
    names = ["Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person_sitting", "Cyclist", "Cyclist", "Truck"]
    for _ in range(n_frames):
        objs = []
        for _ in range(rng.integers(0, 6)):
            objs.append(
                _obj(
                    str(rng.choice(names)),
                    x=float(rng.uniform(-8, 8)),
                    z=float(rng.uniform(8, 30)),
                    ry=float(rng.uniform(-3, 3)),
                    h2d=float(rng.choice([20, 26, 35, 45, 60, 80])),
                    u=float(rng.uniform(0, 1000)),
                    occ=int(rng.choice([0, 0, 1, 2, 3])),
                    trunc=float(rng.choice([0.0, 0.0, 0.2, 0.4, 0.7])),
                )
            )
        if rng.random() < 0.5:
            objs.append(
                _obj("DontCare", x=-1000.0, z=-1000.0, u=float(rng.uniform(0, 1000)), dims=(-1.0, -1.0, -1.0))
            )
        dets = []
        for o in objs:
            if o["name"] == "DontCare" or rng.random() < 0.2:
                continue
            sigma = float(rng.choice([0.02, 0.1, 0.4]))  # good, fair and poor localisation
            name = o["name"] if rng.random() < 0.85 else str(rng.choice(names))
            dets.append(
                dict(
                    o,
                    name=name,
                    loc=tuple(np.add(o["loc"], rng.normal(0, sigma, 3))),
                    ry=o["ry"] + rng.normal(0, sigma / 2),
                    bbox=tuple(np.add(o["bbox"], rng.normal(0, 25 * sigma, 4))),
                    score=float(rng.choice([0.3, 0.5, rng.random()])),
                )
            )
        for _ in range(rng.integers(0, 3)):
            dets.append(
                _obj(
                    str(rng.choice(names[:7])),
                    x=float(rng.uniform(-8, 8)),
                    z=float(rng.uniform(8, 30)),
                    h2d=float(rng.choice([20, 45])),
                    u=float(rng.uniform(0, 1000)),
                    score=float(rng.random()),
                )
            )
        gts.append(_anno(objs, with_score=False))
        dts.append(_anno(dets, with_score=True))
    return gts, dts


def test_vectorised_matching_equals_scalar_loops():
    rng = np.random.default_rng(7)
    gts, dts = _random_frames(rng, 150)
    result = evaluate_kitti(gts, dts, classes=("Car", "Pedestrian", "Cyclist"))
    relevant = {"car", "van", "pedestrian", "person_sitting", "cyclist"}
    nonzero = 0
    for metric in ("bbox", "bev", "3d"):
        overlaps = kitti_metric._frame_overlaps(gts, dts, metric, relevant)
        for cls in ("Car", "Pedestrian", "Cyclist"):
            for d in range(3):
                ref = _reference_ap(gts, dts, overlaps, cls, d, metric)
                assert result[cls][metric][d] == pytest.approx(ref, abs=1e-9), (cls, metric, d)
                nonzero += ref > 0
    assert nonzero >= 20


# ----------------------------------------------------------------------------------- metric
# A KITTI-like camera: lidar x forward, y left, z up -> camera x right, y down, z forward, 1.7 m below the
# lidar; P2 with a 700 px focal length (and a stereo offset column) for a 1242 x 375 image.
_LIDAR2RECT = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0, 0, 0, 1]])
_P2 = np.array([[700.0, 0.0, 620.0, 45.0], [0.0, 700.0, 180.0, 0.2], [0.0, 0.0, 1.0, 0.003], [0, 0, 0, 1]])


def _lidar_frames(n=41):
    """n frames of a Car and a Pedestrian in the lidar frame, their detector outputs and their GT labels."""
    preds, gts = [], []
    for i in range(n):
        boxes = np.array([[20.0 + 0.1 * i, 4.0, -0.9, 3.9, 1.6, 1.5, 0.1, 0.0, 0.0],
                          [15.0, -3.0, -0.85, 0.8, 0.6, 1.7, 1.2, 0.0, 0.0]])
        labels = np.array([KITTI_CLASSES.index("Car"), KITTI_CLASSES.index("Pedestrian")])
        preds.append({"boxes_3d": torch.as_tensor(boxes, dtype=torch.float32), "scores_3d": torch.tensor([0.9, 0.8]),
                      "labels_3d": torch.as_tensor(labels)})
        gt = lidar_boxes_to_kitti_anno(boxes.astype(np.float32), [1.0, 1.0], labels, KITTI_CLASSES, _LIDAR2RECT,
                                       _P2, (375, 1242))
        gts.append({k: v for k, v in gt.items() if k != "score"})
    return preds, gts


def _kitti_batch(preds, gts, start, stop):
    b = stop - start
    return {"gt_kitti_anno": gts[start:stop], "sample_token": [f"{i:06d}" for i in range(start, stop)],
            "kitti_lidar2rect": torch.as_tensor(_LIDAR2RECT).expand(b, 4, 4),
            "kitti_P2": torch.as_tensor(_P2).expand(b, 4, 4), "img_sizes": torch.tensor([[[375, 1242]]] * b)}


def test_kitti_metric_flat_names(tmp_path):
    preds, gts = _lidar_frames()
    assert all((g["bbox"][:, 3] - g["bbox"][:, 1] > 40).all() and len(g["name"]) == 2 for g in gts)  # both easy
    metric = METRICS.build(dict(type="KittiMetric", prefix="val/"))
    assert isinstance(metric, KittiMetric)
    for start in range(0, 41, 8):
        stop = min(start + 8, 41)
        metric.process(_kitti_batch(preds, gts, start, stop), preds[start:stop])
    out = metric.evaluate()
    assert len(out) == 27
    assert out["val/Car_3d_moderate"] == pytest.approx(100.0)
    assert out["val/Pedestrian_bev_easy"] == pytest.approx(100.0)
    assert out["val/Cyclist_bbox_hard"] == 0.0  # no Cyclist GT
    # the labels written at test time read back as the metric's predictions (to the file's 4 decimals)
    note = metric.format_results(metric.results, tmp_path / "results.json")
    assert note == f"KITTI labels written to {tmp_path / 'results_kitti'}/"
    back = read_kitti_label(tmp_path / "results_kitti" / "000040.txt", with_score=True)
    assert back["name"].tolist() == ["Car", "Pedestrian"]
    np.testing.assert_allclose(back["location"], metric.results[40]["dt"]["location"], atol=1e-4)
    with pytest.raises(DataError, match="gt_kitti_anno"):
        metric.process({}, [])
    with pytest.raises(DataError, match=r"predictions\[0\] needs \['boxes_3d'"):
        metric.process(_kitti_batch(preds, gts, 0, 1), [{}])
    with pytest.raises(DataError, match="kitti_lidar2rect / kitti_P2 or the camera matrices"):
        metric.process({"gt_kitti_anno": gts[:1]}, preds[:1])


def test_kitti_annos_from_camera_0_without_kitti_calibration():
    """A non-KITTI batch: camera 0's lidar2cam and intrinsics give the same labels as the KITTI matrices."""
    preds, gts = _lidar_frames(2)
    kitti = kitti_annos(_kitti_batch(preds, gts, 0, 2), preds)
    cams = {"lidar2cam": torch.as_tensor(_LIDAR2RECT).expand(2, 3, 4, 4), "lidar2img": torch.zeros(2, 3, 4, 4),
            "cam_intrinsic": torch.as_tensor(_P2).expand(2, 3, 4, 4),
            "img_sizes": torch.tensor([[[375, 1242]] * 3] * 2)}
    for a, b in zip(kitti, kitti_annos(cams, preds)):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    np.testing.assert_allclose(kitti[0]["location"], gts[0]["location"])


# -------------------------------------------------------------------------------------- CLI
def _write_dir(folder: Path, annos):
    folder.mkdir()
    for frame, anno in annos.items():
        write_kitti_label(folder / f"{frame}.txt", anno)


def test_cli_missing_prediction_file_means_no_detections(tmp_path, capsys):
    gts = {f"{i:06d}": _anno([_obj(x=-5.0, u=100.0 + i)]) for i in range(82)}
    preds = {k: _as_prediction(v) for k, v in list(gts.items())[:41]}  # the other 41 have no file
    _write_dir(tmp_path / "label_2", gts)
    _write_dir(tmp_path / "pred_2", preds)
    out = tmp_path / "res" / "metrics.json"
    rc = main(
        ["--gt-dir", str(tmp_path / "label_2"), "--pred-dir", str(tmp_path / "pred_2"), "--out", str(out)]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "82 frames (41 without a prediction file)" in printed and "moderate" in printed
    result = json.loads(out.read_text())
    assert list(result) == ["Car", "Pedestrian", "Cyclist"]
    assert list(result["Car"]) == ["bbox", "bev", "3d"]
    assert result["Car"]["3d"] == pytest.approx([50.0] * 3)  # half recall
    assert not list(out.parent.glob("*.tmp"))

    split = tmp_path / "val.txt"
    split.write_text("\n".join(sorted(preds)) + "\n\n")
    rc = main(
        [
            "--gt-dir",
            str(tmp_path / "label_2"),
            "--pred-dir",
            str(tmp_path / "pred_2"),
            "--split",
            str(split),
            "--out",
            str(out),
        ]
    )
    assert rc == 0 and json.loads(out.read_text())["Car"]["bev"] == pytest.approx([100.0] * 3)


def test_cli_bad_input_is_one_line_on_stderr_and_exit_2(tmp_path, capsys):
    (tmp_path / "label_2").mkdir()
    (tmp_path / "pred_2").mkdir()
    (tmp_path / "label_2" / "000000.txt").write_text(GT_15)
    (tmp_path / "pred_2" / "000000.txt").write_text(GT_15.strip() + " high\n")
    rc = main(["--gt-dir", str(tmp_path / "label_2"), "--pred-dir", str(tmp_path / "pred_2")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "000000.txt:1: field 'score' (column 16)" in err
    split = tmp_path / "val.txt"
    split.write_text("000000\n000007\n")
    rc = main(
        ["--gt-dir", str(tmp_path / "label_2"), "--pred-dir", str(tmp_path / "pred_2"), "--split", str(split)]
    )
    assert rc == 2 and "val.txt:2: frame '000007' has no label file" in capsys.readouterr().err


def test_cli_runs_as_a_module(tmp_path):
    _write_dir(tmp_path / "label_2", {"000000": _anno([_obj()])})
    (tmp_path / "pred_2").mkdir()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nsmae.evaluation.kitti",
            "--gt-dir",
            str(tmp_path / "label_2"),
            "--pred-dir",
            str(tmp_path / "pred_2"),
            "--out",
            str(tmp_path / "m.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "m.json").read_text())["Car"]["3d"] == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------------- real data
@pytest.mark.skipif(not LABELS.is_dir(), reason=f"shared KITTI sample not found at {LABELS}")
def test_real_labels_against_themselves_and_shifted():
    """The three shared frames, repeated 41 times so that each class reaches the 41 GT AP_R40 needs.

    Counted boxes: the Pedestrian (000000) in every difficulty; the Car of 000002 (33 px
    tall) in moderate and hard only; the Car of 000001 (22 px) and the Cyclist (occluded 3)
    nowhere, so those stay 0.
    """
    gts = [read_kitti_label(LABELS / f"{i:06d}.txt") for i in range(3)]
    preds = [_as_prediction(g) for g in gts]
    ap = evaluate_kitti(gts * 41, preds * 41)
    for metric in ("bbox", "bev", "3d"):
        assert ap["Pedestrian"][metric] == pytest.approx([100.0] * 3)
        assert ap["Car"][metric] == pytest.approx([0.0, 100.0, 100.0])
        assert ap["Cyclist"][metric] == [0.0, 0.0, 0.0]

    shifted = []
    for p in preds:
        p = {k: v.copy() for k, v in p.items()}
        p["location"][:, 0] += 0.5  # 0.5 m sideways in the camera frame
        shifted.append(p)
    ap_shifted = evaluate_kitti(gts * 41, shifted * 41)
    for cls, d in (("Pedestrian", 0), ("Car", 1)):
        assert ap_shifted[cls]["bbox"] == ap[cls]["bbox"]  # image boxes unchanged
        assert ap_shifted[cls]["bev"][d] < ap[cls]["bev"][d]
        assert ap_shifted[cls]["3d"][d] < ap[cls]["3d"][d]
