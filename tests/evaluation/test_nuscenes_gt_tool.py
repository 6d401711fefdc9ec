"""data_tools/nuscenes_gt.py writes the --gt file of the offline nuScenes evaluator: the GT scored as a
submission is a perfect detector (mAP 1), through the command line as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_gt_file_scores_the_ground_truth_as_perfect(tmp_path, synthetic_root):
    gt = tmp_path / "gt.json"
    r = subprocess.run([sys.executable, str(REPO / "data_tools" / "nuscenes_gt.py"), "--data-root",
                        str(synthetic_root), "--ann-file", "infos_train.json", "--out", str(gt)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    data = json.loads(gt.read_text())
    boxes = [b for v in data["results"].values() for b in v]
    assert data["samples"] and len(boxes) > 10
    pred = {"meta": {"use_lidar": True}, "results": {t: [dict(b, detection_score=1.0,
                                                             velocity=[0.0, 0.0] if b["velocity"][0] is None
                                                             else b["velocity"]) for b in v
                                                        if b["num_pts"] > 0]  # the devkit drops GT without points
                                                     for t, v in data["results"].items()}}
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    r = subprocess.run([sys.executable, "-m", "nsmae.evaluation.nuscenes", "--gt", str(gt), "--pred",
                        str(tmp_path / "pred.json"), "--out", str(tmp_path / "m.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m.json").read_text())
    present = [c for c, n in m["num_gt"].items() if n > 0]
    assert len(present) >= 3
    assert all(abs(m["mean_dist_aps"][c] - 1.0) < 1e-9 for c in present), (m["mean_dist_aps"], m["num_gt"])
    assert all(m["per_class_tp"][c]["trans_err"] < 1e-9 for c in present), m["per_class_tp"]
    r = subprocess.run([sys.executable, str(REPO / "data_tools" / "nuscenes_gt.py"), "--data-root",
                        str(synthetic_root), "--ann-file", "missing.json", "--out", str(gt)], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "missing.json" in r.stderr and "Traceback" not in r.stderr
