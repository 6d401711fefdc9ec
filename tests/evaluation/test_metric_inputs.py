"""Bad input to the metric command lines and their Python entry points: one clear error per case, all at once.

Each case writes a small file in tmp_path, runs the command line's ``main`` and asserts the exit status 2 and a
message naming the file, the sample token / frame, the field, the bad value and what was expected; the same
checks guard ``evaluate_nuscenes`` / ``evaluate_kitti``. A valid input still scores as before.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nsmae.errors import DataError
from nsmae.evaluation.kitti import evaluate_kitti
from nsmae.evaluation.kitti import main as kitti_main
from nsmae.evaluation.nuscenes import NuScenesMetric, evaluate_nuscenes
from nsmae.evaluation.nuscenes import main as nusc_main
from nsmae.evaluation.validate import MAX_LISTED, InputDataError
from nsmae.structures import ATTRIBUTES, CLASSES, read_kitti_label, write_kitti_label

META = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


# ------------------------------------------------------------------------------------ nuScenes
def nbox(token: str, x: float = 5.0, score: float | None = 0.5, **fields) -> dict:
    """A car box; a prediction with ``score``, a GT box (``num_pts`` 10) with ``score=None``."""
    b = {"sample_token": token, "translation": [x, 5.0, 1.0], "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0, 0, 0],
         "velocity": [0.0, 0.0], "detection_name": "car", "attribute_name": "vehicle.parked"}
    b.update({"detection_score": score} if score is not None else {"num_pts": 10})
    b.update(fields)
    return b


def nusc_files(tmp_path: Path, pred_box: dict | None = None, gt_box: dict | None = None,
               pred: dict | None = None, gt: dict | None = None) -> tuple[Path, Path]:
    """gt.json with samples 's' and 't' (a car in 's') and pred.json (``pred_box`` in 's', nothing in 't')."""
    gt = gt if gt is not None else {
        "samples": {"s": {"ego_translation": [0.0, 0.0, 0.0]}, "t": {"ego_translation": [1.0, 0.0, 0.0]}},
        "results": {"s": [gt_box or nbox("s", score=None)], "t": []}}
    pred = pred if pred is not None else {"meta": META, "results": {"s": [pred_box or nbox("s")], "t": []}}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    return tmp_path / "gt.json", tmp_path / "pred.json"


def nusc_error(tmp_path: Path, capsys, **kw) -> str:
    """Run the nuScenes command line on the files of :func:`nusc_files`; assert exit 2 and return stderr."""
    gt, pred = nusc_files(tmp_path, **kw)
    assert nusc_main(["--gt", str(gt), "--pred", str(pred)]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    return captured.err


@pytest.mark.parametrize("field, value, shown", [
    ("detection_score", "0.9", '"0.9" (a string)'),
    ("translation", ["1", 5.0, 1.0], 'whose element 0 is "1" (a string)'),
    ("velocity", [0.0, "0"], 'whose element 1 is "0" (a string)'),
])
def test_nuscenes_string_numbers(tmp_path, capsys, field, value, shown):
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", **{field: value}))
    assert f"{tmp_path / 'pred.json'}: sample 's', box 0, field '{field}': got " in err
    assert shown in err and "expected a" in err and "number" in err


@pytest.mark.parametrize("field, value, shown", [
    ("detection_score", True, "true (a boolean)"),
    ("size", [True, 4.0, 1.5], "whose element 0 is true (a boolean)"),
])
def test_nuscenes_boolean_numbers(tmp_path, capsys, field, value, shown):
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", **{field: value}))
    assert f"box 0, field '{field}': got " in err and shown in err


def test_nuscenes_boolean_num_pts_in_ground_truth(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, gt_box=nbox("s", score=None, num_pts=True))
    assert (f"{tmp_path / 'gt.json'}: sample 's', box 0, field 'num_pts': got true (a boolean); expected an "
            f"integer >= 0") in err


def test_nuscenes_score_outside_unit_interval(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", score=5.0))
    assert "sample 's', box 0, field 'detection_score': got 5.0; expected a finite number in [0, 1]" in err


def test_nuscenes_negative_num_pts(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, gt_box=nbox("s", score=None, num_pts=-3))
    assert "gt.json: sample 's', box 0, field 'num_pts': got -3; expected an integer >= 0" in err


def test_nuscenes_zero_samples(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, pred={"meta": META, "results": {}})
    assert "pred.json: 'results' holds no samples; expected a list of boxes" in err and "each of the 2 samples" in err
    empty_gt = {"samples": {}, "results": {}}
    err = nusc_error(tmp_path, capsys, gt=empty_gt, pred={"meta": META, "results": {}})
    assert "gt.json: 'samples' is empty" in err
    with pytest.raises(DataError, match="NuScenesMetric: no samples were evaluated"):
        NuScenesMetric().evaluate()


def test_nuscenes_every_sample_must_have_a_result(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, pred={"meta": META, "results": {"s": [nbox("s")]}})
    assert "pred.json: 'results' lacks 1 of the 2 samples of the ground truth ('t')" in err
    assert "with an empty list where there are no detections" in err
    err = nusc_error(tmp_path, capsys, pred={"meta": META, "results": {"s": [], "t": [], "u": []}})
    assert "pred.json: sample 'u' is not in the ground truth's 'samples'" in err


@pytest.mark.parametrize("size", [[2.0, -4.0, 1.5], [0.0, 4.0, 1.5]])
def test_nuscenes_non_positive_size(tmp_path, capsys, size):
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", size=size))
    assert f"box 0, field 'size': got {json.dumps(size)}; expected 3 sizes > 0 (w, l, h in metres)" in err
    err = nusc_error(tmp_path, capsys, gt_box=nbox("s", score=None, size=size))
    assert f"gt.json: sample 's', box 0, field 'size': got {json.dumps(size)}" in err


def test_nuscenes_unknown_class_and_attribute(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", detection_name="lorry"))
    assert "box 0, field 'detection_name': got \"lorry\", an unknown class; expected one of ['car', 'truck'" in err
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", attribute_name="pedestrian.moving"))
    assert ("field 'attribute_name': got \"pedestrian.moving\", which is not an attribute of a car; expected '' or "
            "one of ['vehicle.moving', 'vehicle.parked', 'vehicle.stopped']") in err
    err = nusc_error(tmp_path, capsys, pred_box=nbox("s", detection_name="barrier"))  # attribute vehicle.parked
    assert "not an attribute of a barrier; expected '' (a barrier has no attribute)" in err


def test_nuscenes_meta_block(tmp_path, capsys):
    err = nusc_error(tmp_path, capsys, pred={"results": {"s": [nbox("s")], "t": []}})
    assert "pred.json: no 'meta'; expected a block like {\"use_camera\": true" in err
    err = nusc_error(tmp_path, capsys, pred={"meta": dict(META, use_lidar="yes"), "results": {"s": [], "t": []}})
    assert "pred.json: 'meta', field 'use_lidar': got \"yes\" (a string); expected true or false" in err
    # the in-process evaluation has no meta: evaluate_nuscenes does not require it
    gt, _ = nusc_files(tmp_path)
    assert evaluate_nuscenes(json.loads(gt.read_text()), {"results": {"s": [nbox("s")], "t": []}})["mAP"] > 0


def test_nuscenes_all_problems_in_one_error(tmp_path, capsys):
    """Every problem of both files, the first MAX_LISTED listed and all counted; each on its own line."""
    boxes = [nbox("s", score=5.0 + k) for k in range(25)] + [nbox("s", size=[1, 1, "1"])]
    gt_box = nbox("s", score=None, num_pts=-1)
    err = nusc_error(tmp_path, capsys, gt_box=gt_box, pred={"meta": META, "results": {"s": boxes}})
    lines = err.splitlines()
    assert lines[0] == (f"error: 28 problems in {tmp_path / 'gt.json'} and {tmp_path / 'pred.json'} "
                        f"(the first {MAX_LISTED} are listed):")
    assert len(lines) == 1 + MAX_LISTED + 1 and lines[-1] == "  ... and 8 more"
    assert "gt.json: sample 's', box 0, field 'num_pts': got -1" in lines[1]
    assert "pred.json: 'results' lacks 1 of the 2 samples" in lines[2]
    assert "pred.json: sample 's', box 0, field 'detection_score': got 5.0" in lines[3]
    with pytest.raises(InputDataError) as info:  # the same through the Python API, problems as a list
        evaluate_nuscenes(json.loads((tmp_path / "gt.json").read_text()),
                          json.loads((tmp_path / "pred.json").read_text()))
    assert info.value.total == 28 and len(info.value.problems) == MAX_LISTED
    assert info.value.problems[0].startswith("ground truth: sample 's', box 0, field 'num_pts'")


def test_nuscenes_cli_as_a_module_exits_2_without_traceback(tmp_path):
    gt, pred = nusc_files(tmp_path, pred_box=nbox("s", score="high", detection_name="lorry"))
    r = subprocess.run([sys.executable, "-m", "nsmae.evaluation.nuscenes", "--gt", str(gt), "--pred", str(pred)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == ""
    assert r.stderr.startswith("error: 2 problems in") and r.stderr.count("\n") == 3


def random_nusc(seed: int, n_samples: int = 30) -> tuple[dict, dict]:
    """Random GT and noisy predictions (valid input) over all classes."""
    rng = np.random.default_rng(seed)
    family = {"motorcycle": "cycle.", "bicycle": "cycle.", "pedestrian": "pedestrian.", "barrier": "-",
              "traffic_cone": "-"}
    attrs = {n: [""] + [a for a in ATTRIBUTES if a.startswith(family.get(n, "vehicle."))] for n in CLASSES}
    gt, pred = {"samples": {}, "results": {}}, {"meta": META, "results": {}}
    for s in range(n_samples):
        t = f"sample{s}"
        ego = rng.uniform(-100, 100, 3)
        gt["samples"][t] = {"ego_translation": ego.tolist()}
        gt["results"][t], pred["results"][t] = [], []
        for _ in range(int(rng.integers(0, 12))):
            name = str(rng.choice(CLASSES))
            yaw = rng.uniform(-math.pi, math.pi)
            b = {"sample_token": t, "translation": (ego + [*rng.uniform(-40, 40, 2), 0.0]).tolist(),
                 "size": rng.uniform(0.3, 5, 3).tolist(), "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
                 "velocity": rng.normal(0, 3, 2).tolist(), "detection_name": name,
                 "attribute_name": str(rng.choice(attrs[name]))}
            gt["results"][t].append(dict(b, num_pts=int(rng.integers(0, 4))))
            if rng.random() < 0.8:
                moved = (np.asarray(b["translation"]) + rng.normal(0, 0.8, 3)).tolist()
                pred["results"][t].append(dict(b, translation=moved, detection_score=float(rng.random())))
    return gt, pred


def test_nuscenes_valid_submission_scores_as_before(tmp_path, capsys):
    """Pinned: the metrics of this valid submission with the evaluator before the validation was added."""
    gt, pred = random_nusc(0)
    m = evaluate_nuscenes(gt, pred)
    gt_path, pred_path = nusc_files(tmp_path, gt=gt, pred=pred)
    out = tmp_path / "m.json"
    assert nusc_main(["--gt", str(gt_path), "--pred", str(pred_path), "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["mAP"] == m["mAP"] and written["NDS"] == m["NDS"]
    assert m["mAP"] == pytest.approx(BEFORE_NUSC["mAP"], abs=1e-12)
    assert m["NDS"] == pytest.approx(BEFORE_NUSC["NDS"], abs=1e-12)
    assert m["tp_errors"] == pytest.approx(BEFORE_NUSC["tp_errors"], abs=1e-12)


#: evaluate_nuscenes(*random_nusc(0)) with the evaluator as it was before the validation of hand-written files.
BEFORE_NUSC = {"mAP": 0.34935648148148146, "NDS": 0.5746782407407407,
               "tp_errors": {"trans_err": 1.091628197641937, "scale_err": 0.0, "orient_err": 0.0, "vel_err": 0.0,
                             "attr_err": 0.0}}


# --------------------------------------------------------------------------------------- KITTI
GT_LINE = "Car 0.00 0 -1.57 100.00 100.00 160.00 150.00 1.50 1.60 3.90 -5.00 1.50 20.00 0.00"
DONTCARE = "DontCare -1 -1 -10 400.00 100.00 460.00 150.00 -1 -1 -1 -1000 -1000 -1000 -10"


def kitti_dirs(tmp_path: Path, gt: dict[str, str], pred: dict[str, str]) -> tuple[Path, Path]:
    """label_2/ and pred_2/ with the given file texts (frame id -> lines)."""
    for name, files in (("label_2", gt), ("pred_2", pred)):
        (tmp_path / name).mkdir(exist_ok=True)
        for frame, text in files.items():
            (tmp_path / name / f"{frame}.txt").write_text(text)
    return tmp_path / "label_2", tmp_path / "pred_2"


def kitti_error(tmp_path: Path, capsys, gt: dict[str, str], pred: dict[str, str], *extra: str) -> str:
    """Run the KITTI command line; assert exit 2, no traceback, nothing on stdout; return stderr."""
    gt_dir, pred_dir = kitti_dirs(tmp_path, gt, pred)
    assert kitti_main(["--gt-dir", str(gt_dir), "--pred-dir", str(pred_dir), *extra]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    return captured.err


def test_kitti_prediction_for_a_frame_without_labels(tmp_path, capsys):
    gt = {"000000": GT_LINE + "\n"}
    pred = {"000000": GT_LINE + " 0.9\n", "000001": GT_LINE + " 0.8\n"}
    err = kitti_error(tmp_path, capsys, gt, pred)
    assert (f"{tmp_path / 'pred_2' / '000001.txt'}: a prediction for frame '000001', which has no label file "
            f"{tmp_path / 'label_2' / '000001.txt'}; expected predictions of labelled frames only (or pass "
            f"--split FILE") in err
    # --split says which frames are evaluated: the other prediction files are left out, and counted
    (tmp_path / "val.txt").write_text("000000\n")
    args = ["--gt-dir", str(tmp_path / "label_2"), "--pred-dir", str(tmp_path / "pred_2"),
            "--split", str(tmp_path / "val.txt")]
    assert kitti_main(args) == 0
    assert "on 1 frames (0 without a prediction file, 1 prediction files of frames outside --split left out)" in (
        capsys.readouterr().out)


def test_kitti_unknown_class(tmp_path, capsys):
    gt = {"000000": GT_LINE + "\n" + GT_LINE.replace("Car", "Bus") + "\n"}
    pred = {"000000": "\n" + GT_LINE.replace("Car", "car_") + " 0.9\n" + DONTCARE + " 0.5\n"}
    err = kitti_error(tmp_path, capsys, gt, pred)
    assert (f"{tmp_path / 'label_2' / '000000.txt'}:2: field 'name' (the type, column 1) is \"Bus\", not a KITTI "
            f"object type; expected one of ['Car', 'Van', 'Truck', 'Pedestrian', 'Person_sitting', 'Cyclist', "
            f"'Tram', 'Misc', 'DontCare'] (any case)") in err
    assert f"{tmp_path / 'pred_2' / '000000.txt'}:2: field 'name' (the type, column 1) is \"car_\"" in err
    assert ("pred_2/000000.txt:3: field 'name' (the type, column 1) is \"DontCare\", an unlabelled region of the "
            "ground truth, not a detection") in err


@pytest.mark.parametrize("dims", ["1.50 0.00 3.90", "-1.50 1.60 3.90"])
def test_kitti_non_positive_box_size(tmp_path, capsys, dims):
    line = GT_LINE.replace("1.50 1.60 3.90", dims)
    err = kitti_error(tmp_path, capsys, {"000000": DONTCARE + "\n" + line + "\n"}, {"000000": line + " 0.9\n"})
    shown = json.dumps([float(v) for v in dims.split()])
    assert (f"label_2/000000.txt:2: field 'dimensions' (height, width, length: columns 9-11) is {shown}; "
            f"expected sizes > 0 in metres") in err
    assert f"pred_2/000000.txt:1: field 'dimensions' (height, width, length: columns 9-11) is {shown}" in err
    assert "label_2/000000.txt:1" not in err  # DontCare's -1 sizes are the format's


def test_kitti_non_numbers_every_line_and_file_at_once(tmp_path, capsys):
    gt = {"000000": GT_LINE + "\n", "000001": GT_LINE.replace("1.60", "wide") + "\n"}
    pred = {"000000": GT_LINE + " true\n" + GT_LINE + " 1\n" + GT_LINE + " nan\n", "000001": GT_LINE + "\n"}
    err = kitti_error(tmp_path, capsys, gt, pred)
    lines = err.splitlines()
    assert lines[0] == f"error: 4 problems in {tmp_path / 'label_2'} and {tmp_path / 'pred_2'}:"
    assert "label_2/000001.txt:1: field 'width' (column 10) is not a number: 'wide'; expected a number" in err
    assert "pred_2/000000.txt:1: field 'score' (column 16) is not a number: 'true'" in err
    assert "pred_2/000000.txt:3: field 'score' (column 16) is 'nan'; expected a finite number" in err
    assert "pred_2/000001.txt:1: expected 16 (with score) columns, got 15" in err


def test_kitti_api_rejects_strings_and_booleans():
    anno = {"name": ["Car"], "truncated": [0.0], "occluded": [0], "alpha": [-1.57], "bbox": [[100, 100, 160, 150]],
            "dimensions": [[1.5, 1.6, 3.9]], "location": [[-5.0, 1.5, 20.0]], "rotation_y": [0.0]}
    pred = dict(anno, score=["0.9"], dimensions=np.array([[True, True, True]]))
    with pytest.raises(DataError) as info:
        evaluate_kitti([anno], [pred])
    msg = str(info.value)
    assert msg.startswith("2 problems in gt_annos and dt_annos:")
    assert "dt_annos[0]: field 'dimensions': got [true, true, true] of dtype bool; expected numbers" in msg
    assert ("dt_annos[0]: field 'score': got [\"0.9\"], whose element \"0.9\" (a string) is not a number; expected "
            "numbers") in msg


def test_kitti_scores_are_ranked_not_range_checked(tmp_path, capsys):
    """The KITTI devkit only sorts scores: 5.0 is a valid score there (unlike nuScenes' [0, 1])."""
    gt_dir, pred_dir = kitti_dirs(tmp_path, {"000000": GT_LINE + "\n"}, {"000000": GT_LINE + " 5.0\n"})
    assert kitti_main(["--gt-dir", str(gt_dir), "--pred-dir", str(pred_dir)]) == 0
    assert "KITTI AP_R40" in capsys.readouterr().out
    err = kitti_error(tmp_path, capsys, {"000000": GT_LINE + "\n"}, {"000000": GT_LINE + " -2e7\n"})
    assert "pred_2/000000.txt:1: field 'score' (column 16) is -2e+07; expected a score above -1e+07" in err


def _kitti_frames(seed: int, n: int) -> tuple[list[dict], list[dict]]:
    """Random valid GT and detections (Car, Pedestrian, Cyclist, Van, DontCare)."""
    rng = np.random.default_rng(seed)
    names = ["Car", "Car", "Van", "Pedestrian", "Cyclist"]
    gts, dts = [], []
    for _ in range(n):
        k = int(rng.integers(1, 5))
        name = np.array([str(rng.choice(names)) for _ in range(k)] + ["DontCare"])
        u, z = rng.uniform(0, 1000, k), rng.uniform(8, 30, k)
        h2d = rng.choice([30.0, 45.0, 60.0], k)
        gt = {"name": name, "truncated": np.r_[rng.choice([0.0, 0.2], k), -1], "occluded": np.r_[np.zeros(k), -1],
              "alpha": np.full(k + 1, -10.0),
              "bbox": np.c_[np.r_[u, 500], np.full(k + 1, 100.0), np.r_[u + 50, 560], np.r_[100 + h2d, 150]],
              "dimensions": np.r_[np.c_[np.full(k, 1.5), np.full(k, 1.6), np.full(k, 3.9)], [[-1, -1, -1]]],
              "location": np.r_[np.c_[rng.uniform(-8, 8, k), np.full(k, 1.5), z], [[-1000, -1000, -1000]]],
              "rotation_y": np.r_[rng.uniform(-3, 3, k), -10]}
        dt = {key: v[:k].copy() for key, v in gt.items()}
        dt["location"][:, 0] += rng.normal(0, 0.2, k)
        dt["score"] = rng.random(k)
        gts.append(gt)
        dts.append(dt)
    return gts, dts


def test_kitti_valid_labels_score_as_before(tmp_path, capsys):
    """Pinned: the AP of these valid labels with the evaluator before the validation was added; the command line
    gives what the API gives on the files it reads."""
    gts, dts = _kitti_frames(5, 50)
    ap = evaluate_kitti(gts, dts)
    assert ap["Car"]["3d"] == pytest.approx(BEFORE_KITTI["Car_3d"], abs=1e-9)
    assert ap["Pedestrian"]["bev"] == pytest.approx(BEFORE_KITTI["Pedestrian_bev"], abs=1e-9)
    for name, annos in (("label_2", gts), ("pred_2", dts)):
        (tmp_path / name).mkdir()
        for i, a in enumerate(annos):
            write_kitti_label(tmp_path / name / f"{i:06d}.txt", a)
    out = tmp_path / "m.json"
    assert kitti_main(["--gt-dir", str(tmp_path / "label_2"), "--pred-dir", str(tmp_path / "pred_2"),
                       "--out", str(out)]) == 0
    back_gt = [read_kitti_label(tmp_path / "label_2" / f"{i:06d}.txt") for i in range(50)]
    back_dt = [read_kitti_label(tmp_path / "pred_2" / f"{i:06d}.txt", with_score=True) for i in range(50)]
    assert json.loads(out.read_text()) == evaluate_kitti(back_gt, back_dt)


#: evaluate_kitti(*_kitti_frames(5, 50)) with the evaluator as it was before the validation of hand-written files.
BEFORE_KITTI = {"Car_3d": [35.4375, 80.75397265336291, 80.75397265336291], "Pedestrian_bev": [10.0, 60.0, 60.0]}
