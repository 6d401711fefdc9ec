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


def test_a_finished_run_of_other_settings_is_refused_not_reused(tmp_path, synthetic_root):
    cfg = _study_cfg(tmp_path, synthetic_root)
    work = tmp_path / "study" / "pretrain_nsmae_s0"
    work.mkdir(parents=True)
    # a run finished with 8 epochs; the study now asks for 1: its metrics must not be reported as this study's
    (work / "done.json").write_text(json.dumps({
        "name": "pretrain_nsmae_s0", "config": "configs/nsmae/nsmae_centerpoint-tiny_pretrain_synthetic.py",
        "seed": 0, "load_from": None, "metrics": {"bev/RMSE": 0.1},
        "options": {"train_cfg.max_epochs": 8}}))
    r = _run(["--config", str(cfg)])
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "other settings" in r.stderr and "pretrain_nsmae_s0" in r.stderr and "max_epochs" in r.stderr
    assert not (tmp_path / "study" / "study.json").exists()


def _study_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("nsmae_study_tool", STUDY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_run_lock_waits_for_a_live_holder_and_takes_a_dead_ones(tmp_path):
    import os
    import threading
    import time

    study = _study_module()
    lock = tmp_path / ".running"
    lock.write_text("999999999")  # no such process: a lock left by a killed study is taken at once
    with study._RunLock(tmp_path, "run", poll_s=0.05):
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()
    lock.write_text(str(os.getpid()))  # a live holder: wait until it lets go
    released = []

    def release():
        time.sleep(0.3)
        released.append(time.monotonic())
        lock.unlink()

    threading.Thread(target=release).start()
    with study._RunLock(tmp_path, "run", poll_s=0.05):
        entered = time.monotonic()
    assert released and entered >= released[0]


def test_ablation_default_row_is_the_studys_own_pretraining(tmp_path):
    study = _study_module()
    base = "configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py"
    default_row = str(REPO / "configs/nsmae/ablation/default_mask_color-depth-per-bev.py")
    assert study._same_config(default_row, str(REPO / base))
    assert not study._same_config(str(REPO / "configs/nsmae/ablation/a1_nomask_color.py"), str(REPO / base))
    r = _run(["--config", "configs/study/bevfusion-tiny_synthetic.py", "--ablation", "configs/nsmae/ablation/",
              "--seeds", "0", "--work-dir", str(tmp_path / "never-written"), "--dry-run"])
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "never-written").exists()
    runs = [line.split("run ")[1] for line in r.stdout.splitlines() if line.startswith("study: run ")]
    assert runs[0] == "finetune_scratch_r0.1_s0" and runs[-2:] == ["pretrain_nsmae_s0", "finetune_nsmae_r0.1_s0"]
    assert len(runs) == 1 + 2 * 7 and not any("default" in r for r in runs)


def test_report_tabulates_finished_runs_and_trains_nothing(tmp_path, synthetic_root):
    cfg = _study_cfg(tmp_path, synthetic_root)
    r = _run(["--config", str(cfg), "--report"])
    assert r.returncode == 0, r.stderr
    assert "study: run" not in r.stdout and not list((tmp_path / "study").glob("*/"))
    md = (tmp_path / "study" / "study.md").read_text()
    assert "| 50 % | - | - | - |" in md
    # one finished run of the two seeds asked: its value, marked "1 of 2"
    work = tmp_path / "study" / "finetune_scratch_r0.5_s0"
    work.mkdir()
    options = {f"{k}.dataset.data_root": str(synthetic_root) for k in ("train_dataloader", "val_dataloader",
                                                                        "test_dataloader")}
    options.update({"train_dataloader.dataset.label_ratio": 0.5, "train_dataloader.dataset.label_seed": 0,
                    "train_cfg": {"_delete_": True, "by_epoch": False, "max_iters": 2, "val_interval": 1},
                    "checkpoint": {"_delete_": True, "interval": 1, "by_epoch": False, "max_keep_ckpts": 1},
                    "train_dataloader.num_workers": 0, "val_dataloader.num_workers": 0,
                    "model.heads.object.test_cfg.pre_max_size": 50})
    (work / "done.json").write_text(json.dumps({
        "name": work.name, "config": "configs/centerpoint/centerpoint-tiny_synthetic.py", "seed": 0,
        "load_from": None, "options": options, "metrics": {"mAP": 0.25, "NDS": 0.5}}))
    r = _run(["--config", str(cfg), "--report", "--seeds", "0", "1"])
    assert r.returncode == 0, r.stderr
    assert "| 50 % | 25.0 (1 of 2) | - | - | 50.0 (1 of 2) | - | - |" in (tmp_path / "study" / "study.md").read_text()


def test_inits_split_the_runs(tmp_path, synthetic_root):
    cfg = str(_study_cfg(tmp_path, synthetic_root))
    runs = lambda r: [x.split("run ")[1] for x in r.stdout.splitlines() if x.startswith("study: run ")]  # noqa: E731
    only_scratch = _run(["--config", cfg, "--inits", "scratch", "--dry-run"])
    assert only_scratch.returncode == 0, only_scratch.stderr
    assert runs(only_scratch) == ["finetune_scratch_r0.5_s0", "finetune_scratch_r1_s0"]  # no pre-training either
    only_nsmae = _run(["--config", cfg, "--inits", "nsmae", "--dry-run"])
    assert runs(only_nsmae) == ["pretrain_nsmae_s0", "finetune_nsmae_r0.5_s0", "finetune_nsmae_r1_s0"]


def test_ablation_rows_split_the_runs(tmp_path):
    base = ["--config", "configs/study/bevfusion-tiny_synthetic.py", "--ablation", "configs/nsmae/ablation/",
            "--seeds", "0", "--work-dir", str(tmp_path / "never-written"), "--dry-run"]
    runs = lambda r: [x.split("run ")[1] for x in r.stdout.splitlines() if x.startswith("study: run ")]  # noqa: E731
    r = _run([*base, "--rows", "a1", "B2"])  # either case
    assert r.returncode == 0, r.stderr
    assert runs(r) == ["pretrain_A1_s0", "finetune_nsmae-A1_r0.1_s0", "pretrain_B2_s0", "finetune_nsmae-B2_r0.1_s0"]
    r = _run([*base, "--rows", "baseline"])
    assert runs(r) == ["finetune_scratch_r0.1_s0"]
    bad = _run([*base, "--rows", "A1", "C7"])
    assert bad.returncode == 2 and "['c7']" in bad.stderr and "B4" in bad.stderr and "study: run" not in bad.stdout
    no_ablation = _run(["--config", "configs/study/bevfusion-tiny_synthetic.py", "--rows", "A1", "--dry-run"])
    assert no_ablation.returncode == 2 and "--ablation" in no_ablation.stderr
