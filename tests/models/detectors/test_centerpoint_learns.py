"""A detector trained from scratch on the synthetic data really detects (slow: minutes on 2 CPU cores).

The pillar CenterPoint tiny config, trained for 400 iterations (batch 4) on a freshly generated 10-scene
dataset and scored with the nuScenes definition on its two held-out scenes. The full run
(``configs/centerpoint/centerpoint-pillar-tiny_synthetic.py`` on 240 frames, 18 epochs, about 20 minutes)
reaches a car AP of 0.83; this shorter run measured 0.61 (AP@0.5/1/2/4 m 0.24/0.59/0.78/0.83, 6 min 16 s
for the whole test on 2 cores) and must clear 0.35.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]


@pytest.mark.slow
def test_pillar_centerpoint_learns_cars(tmp_path):
    data = tmp_path / "data"
    gen = subprocess.run([sys.executable, str(REPO / "data_tools" / "create_synthetic.py"), "--out", str(data),
                          "--scenes", "10", "--frames-per-scene", "8", "--sweeps", "0", "--seed", "3",
                          "--cameras", "1", "--workers", "2", "--no-progress"], capture_output=True, text=True)
    assert gen.returncode == 0, gen.stderr
    work = tmp_path / "work"
    opts = [f"{s}.dataset.data_root={data}" for s in ("train_dataloader", "val_dataloader", "test_dataloader")]
    opts += ["train_cfg={'_delete_': True, 'by_epoch': False, 'max_iters': 400, 'val_interval': 400}",
             "checkpoint={'_delete_': True, 'interval': 400, 'by_epoch': False, 'max_keep_ckpts': 1}",
             "custom_hooks=[]"]
    r = subprocess.run([sys.executable, str(REPO / "train.py"),
                        str(REPO / "configs" / "centerpoint" / "centerpoint-pillar-tiny_synthetic.py"),
                        "--work-dir", str(work), "--cfg-options", *opts], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for f in work.glob("*.log.json") for x in f.read_text().splitlines()]
    val = [x for x in rows if x.get("mode") == "val"][-1]
    assert val["car_AP"] > 0.35, val
