"""data_tools/study.py: the label-efficient study runs pre-training once per seed and both fine-tunes per ratio
with the same iterations, writes its table, and a second call repeats nothing (each run is a finished work
dir)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "data_tools" / "study.py"


def _study_cfg(tmp_path: Path, data_root: Path) -> Path:
    text = f'''
pretrain_config = "configs/nsmae/nsmae_centerpoint-tiny_pretrain_synthetic.py"
finetune_config = "configs/centerpoint/centerpoint-tiny_synthetic.py"
data_root = {str(data_root)!r}
work_dir = {str(tmp_path / "study")!r}
ratios = [0.5, 1.0]
seeds = [0]
pretrain_options = {{"train_cfg.max_epochs": 1, "train_dataloader.num_workers": 0, "val_dataloader.num_workers": 0}}
finetune_iters = 2
finetune_options = {{"train_dataloader.num_workers": 0, "val_dataloader.num_workers": 0,
                     "model.heads.object.test_cfg.pre_max_size": 50}}
metrics = ["mAP", "NDS"]
pretrain_metrics = ["bev/RMSE"]
'''
    path = tmp_path / "study_cfg.py"
    path.write_text(text)
    return path


def _run(args):
    return subprocess.run([sys.executable, str(STUDY), *args], cwd=REPO, capture_output=True, text=True)


def test_dry_run_lists_every_run(tmp_path, synthetic_root):
    r = _run(["--config", str(_study_cfg(tmp_path, synthetic_root)), "--dry-run"])
    assert r.returncode == 0, r.stderr
    runs = [line.split("run ")[1] for line in r.stdout.splitlines() if line.startswith("study: run ")]
    assert runs == ["pretrain_nsmae_s0", "finetune_scratch_r0.5_s0", "finetune_nsmae_r0.5_s0",
                    "finetune_scratch_r1_s0", "finetune_nsmae_r1_s0"]
    assert r.stdout.count("--load-from") == 2 and r.stdout.count("max_iters': 2") == 4


@pytest.mark.slow
def test_study_runs_writes_table_and_resumes_without_repeating(tmp_path, synthetic_root):
    cfg = _study_cfg(tmp_path, synthetic_root)
    r = _run(["--config", str(cfg)])
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads((tmp_path / "study" / "study.json").read_text())
    assert set(out["summary"]) == {"0.5", "1"} and set(out["summary"]["0.5"]) == {"scratch", "nsmae"}
    assert (tmp_path / "study" / "study.md").read_text().count("|") > 10
    assert (tmp_path / "study" / "study.png").stat().st_size > 5000
    done = sorted((tmp_path / "study").glob("*/done.json"))
    assert len(done) == 5
    # the NS-MAE fine-tunes really started from the exported embedding
    nsmae = json.loads((tmp_path / "study" / "finetune_nsmae_r0.5_s0" / "done.json").read_text())
    assert nsmae["load_from"].endswith("pretrain_nsmae_s0/embedding.pth")
    stamps = [p.stat().st_mtime_ns for p in done]
    again = _run(["--config", str(cfg)])
    assert again.returncode == 0 and "study: run" not in again.stdout
    assert [p.stat().st_mtime_ns for p in done] == stamps


def test_bad_study_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("pretrain_config = 'x.py'\n")
    r = _run(["--config", str(bad)])
    assert r.returncode == 2 and "missing" in r.stderr and "finetune_config" in r.stderr
