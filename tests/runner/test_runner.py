"""The training runner end to end on the example toy plugin: training, checkpoints, resume, DDP, errors."""

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch

from nsmae import fileio
from nsmae.config import Config
from nsmae.errors import CheckpointError, ConfigError, NonFiniteLossError
from nsmae.registry import HOOKS, MODELS
from nsmae.runner import Hook, Runner
from nsmae.runner import checkpoint as ckpt_mod

REPO = Path(__file__).resolve().parents[2]
TRAIN = REPO / "train.py"
TEST = REPO / "test.py"


def _load(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _cfg(path: Path, work_dir: Path, **options) -> Config:
    cfg = Config.fromfile(str(path))
    cfg.work_dir = str(work_dir)
    if options:
        cfg.merge_from_dict(options)
    return cfg


def test_training_learns_and_writes_the_mmdet_layout(tmp_path, write_toy_config):
    path = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=6, val_interval=1),
                            model=dict(type="ToyMLP", in_dim=8, hidden=64, depth=2, dropout=0.0),
                            optim_wrapper=dict(optimizer=dict(type="AdamW", lr=1e-2, weight_decay=0.01)),
                            train_dataloader=dict(batch_size=16, dataset=dict(type="ToyRegressionDataset",
                                                                              num_samples=512, seed=0)),
                            checkpoint=dict(interval=1, max_keep_ckpts=2, save_best="r2"))
    work = tmp_path / "work"
    metrics = Runner(_cfg(path, work)).train()
    # The toy function has R^2 well below 1 for a constant predictor (0) and a
    # linear one; a trained MLP must capture most of the variance.
    assert metrics["r2"] > 0.7, metrics
    names = sorted(p.name for p in work.glob("*.pth"))
    assert names == ["best_r2.pth", "epoch_5.pth", "epoch_6.pth", "latest.pth"]  # keep-last-2 pruned 1..4
    assert torch.equal(_load(work / "latest.pth")["state_dict"]["net.0.weight"],
                       _load(work / "epoch_6.pth")["state_dict"]["net.0.weight"])
    best = _load(work / "best_r2.pth")["meta"]["best"]
    assert best["metric"] == "r2" and best["value"] >= metrics["r2"] - 1e-9
    dumped = Config.fromfile(str(work / "toy_cfg.py"))  # the merged config, loadable
    assert dumped.model.to_dict() == Config.fromfile(str(path)).model.to_dict()
    lines = [json.loads(line) for f in work.glob("*.log.json") for line in f.read_text().splitlines()]
    assert {"train", "val"} <= {r["mode"] for r in lines}
    assert all("loss_mse" in r and "lr" in r for r in lines if r["mode"] == "train")
    assert [r["epoch"] for r in lines if r["mode"] == "val"] == [1, 2, 3, 4, 5, 6]


def test_iteration_based_training_and_cosine_schedule(tmp_path, write_toy_config):
    path = write_toy_config(train_cfg=dict(by_epoch=False, max_iters=20, val_interval=10),
                            param_scheduler=dict(type="CosineAnnealingLR", eta_min=0.0),
                            checkpoint=dict(interval=10, by_epoch=False, save_best=None))
    work = tmp_path / "work"
    runner = Runner(_cfg(path, work))
    runner.train()
    assert runner.iter == 20 and runner.epoch == 2  # 8 batches per epoch: 2 full epochs + 4 iterations
    assert sorted(p.name for p in work.glob("iter_*.pth")) == ["iter_10.pth", "iter_20.pth"]
    assert runner.optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)  # cosine reached eta_min


def test_gradient_accumulation_matches_the_large_batch(tmp_path, write_toy_config):
    """accumulative_counts=2 with batch 4 takes the same SGD steps as batch 8 (mean losses, no dropout)."""
    sgd = dict(optimizer=dict(type="SGD", lr=0.1))
    big = Runner(_cfg(write_toy_config("big.py", optim_wrapper=sgd, param_scheduler=None,
                                       train_cfg=dict(by_epoch=True, max_epochs=1)), tmp_path / "big"))
    big.train()
    small = Runner(_cfg(write_toy_config("small.py", param_scheduler=None,
                                         optim_wrapper=dict(accumulative_counts=2, **sgd),
                                         train_dataloader=dict(batch_size=4, dataset=dict(
                                             type="ToyRegressionDataset", num_samples=64, seed=0)),
                                         train_cfg=dict(by_epoch=True, max_epochs=1)), tmp_path / "small"))
    small.train()
    # Batches of 4 taken in order from the same permutation: each pair is one batch of 8.
    for k, v in big.model.state_dict().items():
        torch.testing.assert_close(small.model.state_dict()[k], v, rtol=1e-5, atol=1e-6)


def test_kill_and_resume_ends_with_the_same_weights(tmp_path, write_toy_config, run_cli):
    """SIGKILL mid-epoch, resume from the last iteration checkpoint: bit-identical final weights."""
    (tmp_path / "kill_hook.py").write_text(
        "import os, signal\n"
        "from nsmae.registry import HOOKS\n"
        "from nsmae.runner import Hook\n"
        "@HOOKS.register_module()\n"
        "class KillAtIter(Hook):\n"
        "    def __init__(self, at):\n"
        "        self.at = at\n"
        "    def after_train_iter(self, runner, batch_idx, batch, outputs):\n"
        "        if runner.iter == self.at:\n"
        "            os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    common = dict(model=dict(type="ToyMLP", in_dim=8, hidden=32, depth=2, dropout=0.2),  # dropout: RNG matters
                  checkpoint=dict(interval=3, by_epoch=False, save_best="r2"))
    ref = write_toy_config("ref.py", **common)
    killed = write_toy_config(
        "killed.py", **common,
        custom_imports=dict(imports=["toy_regression", "kill_hook"], allow_failed_imports=False),
        custom_hooks=[dict(type="KillAtIter", at=13)])
    r = run_cli([TRAIN, ref, "--work-dir", tmp_path / "ref"])
    assert r.returncode == 0, r.stderr
    r = run_cli([TRAIN, killed, "--work-dir", tmp_path / "killed"])
    assert r.returncode == -9, r.stderr  # really killed
    assert _load(tmp_path / "killed" / "latest.pth")["meta"]["iter"] == 12  # mid-epoch 2 (8 batches per epoch)
    r = run_cli([TRAIN, killed, "--work-dir", tmp_path / "killed", "--resume", "--cfg-options", "custom_hooks=[]"])
    assert r.returncode == 0, r.stderr
    a = _load(tmp_path / "ref" / "iter_24.pth")
    b = _load(tmp_path / "killed" / "iter_24.pth")
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    assert a["meta"]["best"]["value"] == b["meta"]["best"]["value"]


def test_ddp_two_process_gloo_equals_single_process(tmp_path, write_toy_config, run_cli):
    """2 ranks x batch 4 with DDP gradient averaging == 1 process x batch 8 (same global batch)."""
    single = write_toy_config("single.py", train_cfg=dict(by_epoch=True, max_epochs=2))
    ddp = write_toy_config("ddp.py", train_cfg=dict(by_epoch=True, max_epochs=2),
                           train_dataloader=dict(batch_size=4, num_workers=0,
                                                 dataset=dict(type="ToyRegressionDataset", num_samples=64, seed=0)))
    r = run_cli([TRAIN, single, "--work-dir", tmp_path / "single"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                 TRAIN, ddp, "--work-dir", tmp_path / "ddp", "--launcher", "pytorch"])
    assert r.returncode == 0, r.stderr + r.stdout
    a = _load(tmp_path / "single" / "latest.pth")
    b = _load(tmp_path / "ddp" / "latest.pth")
    assert b["meta"]["world_size"] == 2
    for k in a["state_dict"]:
        torch.testing.assert_close(b["state_dict"][k], a["state_dict"][k], rtol=1e-5, atol=1e-6)
    # Only rank 0 writes: one text log and one JSON log in the work dir.
    assert len(list((tmp_path / "ddp").glob("*.log.json"))) == 1
    # The val metric is computed over the whole split (gathered from both ranks).
    single_val = [json.loads(x) for f in (tmp_path / "single").glob("*.log.json") for x in f.read_text().splitlines()]
    ddp_val = [json.loads(x) for f in (tmp_path / "ddp").glob("*.log.json") for x in f.read_text().splitlines()]
    r2_a = [x["r2"] for x in single_val if x["mode"] == "val"]
    r2_b = [x["r2"] for x in ddp_val if x["mode"] == "val"]
    assert r2_b == pytest.approx(r2_a, abs=1e-5)


def test_crash_between_write_and_rename_keeps_previous_checkpoint(tmp_path, monkeypatch):
    target = tmp_path / "latest.pth"
    ckpt_mod.atomic_torch_save({"state_dict": {"w": torch.ones(3)}}, target)

    def crash(src, dst):
        raise OSError("power cut")

    monkeypatch.setattr(fileio, "_replace", crash)
    with pytest.raises(OSError, match="power cut"):
        ckpt_mod.atomic_torch_save({"state_dict": {"w": torch.zeros(3)}}, target)
    assert torch.equal(_load(target)["state_dict"]["w"], torch.ones(3))  # the old one, intact
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pth"]  # no temporary left behind


def test_truncated_and_pickled_checkpoints_are_refused(tmp_path):
    good = tmp_path / "good.pth"
    ckpt_mod.atomic_torch_save({"state_dict": {"w": torch.ones(3)}}, good)
    bad = tmp_path / "bad.pth"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"bad.pth .*truncated, corrupted or not a torch checkpoint"):
        ckpt_mod.load_checkpoint_file(bad)
    evil = tmp_path / "evil.pth"
    torch.save({"state_dict": {"w": torch.ones(1)}, "obj": Path("x")}, evil)  # an arbitrary pickled object
    with pytest.raises(CheckpointError, match=r"weights_only=True"):
        ckpt_mod.load_checkpoint_file(evil)
    with pytest.raises(CheckpointError, match="does not exist"):
        ckpt_mod.load_checkpoint_file(tmp_path / "missing.pth")


def test_load_from_with_prefix_map_reports_missing_and_unexpected(tmp_path, toy_plugin):
    src = toy_plugin.ToyMLP(hidden=16, depth=1)
    sd = {f"embedding.{k}": v for k, v in src.state_dict().items()}
    sd["heads.cls.weight"] = torch.zeros(2)
    path = tmp_path / "pre.pth"
    ckpt_mod.atomic_torch_save({"state_dict": sd}, path)
    dst = toy_plugin.ToyMLP(hidden=16, depth=2)  # one more layer than the source
    # By default every tensor of the model (no task heads here) must load: an error that lists what did not.
    with pytest.raises(CheckpointError, match=r"4 of the 6 tensors.*Not loaded: net.3.weight.*net.6.bias.*"
                                              r"Shape mismatches: net.3.bias: checkpoint \(1,\) vs model \(16,\)"):
        ckpt_mod.load_weights(dst, path, prefix_map={"embedding.": ""})
    report = ckpt_mod.load_weights(dst, path, prefix_map={"embedding.": ""}, min_loaded=0.3)  # 2 of 6 on purpose
    assert torch.equal(dst.net[0].weight, src.net[0].weight)
    assert report["dropped"] == ["heads.cls.weight"]
    assert "net.6.weight" in report["missing"]  # only in the deeper model
    assert any(s.startswith("net.3.weight") for s in report["shape_mismatch"])  # (1,16) vs (16,16)
    with pytest.raises(CheckpointError, match="strict"):
        ckpt_mod.load_weights(dst, path, prefix_map={"embedding.": ""}, strict=True)


def test_non_finite_loss_stops_with_step_terms_and_samples(tmp_path, write_toy_config):
    @MODELS.register_module(force=True)
    class ExplodingMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(1))

        def loss(self, batch):
            bad = self.w * float("nan") if self.training and batch["sample_idx"].min() >= 0 else self.w
            return {"loss_main": bad.sum(), "loss_aux": self.w.sum()}

        def predict(self, batch):
            return [{}] * len(batch["x"])

    path = write_toy_config(model=dict(type="ExplodingMLP"), val_evaluator=None)
    with pytest.raises(NonFiniteLossError, match=r"iteration 1 .*'loss_main': nan.*samples \[\d+, \d+"):
        Runner(_cfg(path, tmp_path / "w")).train()


def test_hooks_are_called_in_order(tmp_path, write_toy_config):
    calls = []

    @HOOKS.register_module(force=True)
    class Recorder(Hook):
        def __init__(self, tag, priority=50):
            self.tag, self.priority = tag, priority

        def before_train_epoch(self, runner):
            calls.append((self.tag, "epoch", runner.epoch))

        def after_val(self, runner, metrics):
            calls.append((self.tag, "val", round(metrics["r2"], 6)))

    path = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=1),
                            custom_hooks=[dict(type="Recorder", tag="late", priority=90),
                                          dict(type="Recorder", tag="early", priority=10)])
    Runner(_cfg(path, tmp_path / "w")).train()
    assert [c[:2] for c in calls] == [("early", "epoch"), ("late", "epoch"), ("early", "val"), ("late", "val")]


def test_early_stopping_stops_after_patience(tmp_path, write_toy_config):
    # lr 0 with no schedule: the metric never improves after the first evaluation.
    path = write_toy_config(optim_wrapper=dict(optimizer=dict(type="SGD", lr=0.0)), param_scheduler=None,
                            train_cfg=dict(by_epoch=True, max_epochs=10),
                            early_stopping=dict(monitor="r2", patience=2))
    runner = Runner(_cfg(path, tmp_path / "w"))
    runner.train()
    assert runner.epoch == 3  # first eval sets the best; two more without improvement stop it


def test_every_torch_load_in_the_code_uses_weights_only():
    import ast

    files = [*REPO.glob("plugin/**/*.py"), *REPO.glob("data_tools/**/*.py"), *REPO.glob("benchmarks/**/*.py"),
             REPO / "train.py", REPO / "test.py", *REPO.glob("examples/**/*.py")]
    offenders = []
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"):
                kw = {k.arg: k.value for k in node.keywords}
                if not (isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True):
                    offenders.append(f"{f.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders


# ------------------------------------------------------------------ bad input at the command line


def _assert_clean_error(r, *patterns):
    assert r.returncode != 0
    assert "Traceback" not in r.stderr, r.stderr
    for p in patterns:
        assert p in r.stderr, (p, r.stderr)


def test_cli_errors_are_one_paragraph(tmp_path, write_toy_config, run_cli):
    r = run_cli([TRAIN, tmp_path / "nope.py"])
    _assert_clean_error(r, "nope.py")

    broken = tmp_path / "broken.py"
    broken.write_text("model = dict(type='ToyMLP')\nx = 1\ny = (1,\n")
    r = run_cli([TRAIN, broken])
    _assert_clean_error(r, "broken.py", "line 3")

    unknown = write_toy_config("unknown.py", model=dict(type="ToyMLPP"))
    r = run_cli([TRAIN, unknown, "--work-dir", tmp_path / "w1"])
    _assert_clean_error(r, "ToyMLPP", "model", "Did you mean 'ToyMLP'", "custom_imports")

    badarg = write_toy_config("badarg.py", model=dict(type="ToyMLP", hiden=3))
    r = run_cli([TRAIN, badarg, "--work-dir", tmp_path / "w2"])
    _assert_clean_error(r, "ToyMLP", "'hiden'", "did you mean 'hidden'", "in_dim, hidden, depth, dropout")

    ok = write_toy_config("ok.py")
    r = run_cli([TRAIN, ok, "--cfg-options", "train_cfg.max_epoch=2"])
    _assert_clean_error(r, "train_cfg.max_epoch")
    r = run_cli([TRAIN, ok, "--cfg-options", "train_cfg.max_epochs=two"])
    _assert_clean_error(r, "train_cfg.max_epochs")

    (tmp_path / "afile").write_text("not a directory")
    r = run_cli([TRAIN, ok, "--work-dir", tmp_path / "afile" / "work"])
    _assert_clean_error(r, "afile/work", "not writable")


def test_cli_truncated_checkpoint_is_refused_and_nothing_overwritten(tmp_path, write_toy_config, run_cli):
    cfg = write_toy_config("ok.py", train_cfg=dict(by_epoch=True, max_epochs=1))
    work = tmp_path / "work"
    assert run_cli([TRAIN, cfg, "--work-dir", work]).returncode == 0
    latest = work / "latest.pth"
    data = latest.read_bytes()
    latest.unlink()  # latest.pth is a hard link to epoch_1.pth: break the link before damaging it
    latest.write_bytes(data[:1000])
    before = {p.name: p.read_bytes() for p in work.glob("*.pth")}
    # Named explicitly, the truncated file is an error and nothing is written ...
    r = run_cli([TRAIN, cfg, "--work-dir", work, "--resume", latest])
    _assert_clean_error(r, "latest.pth", "truncated")
    assert {p.name: p.read_bytes() for p in work.glob("*.pth")} == before
    r = run_cli([TEST, cfg, latest])
    _assert_clean_error(r, "latest.pth", "truncated")
    # ... while --resume without a file passes over it to the newest intact checkpoint and says so.
    r = run_cli([TRAIN, cfg, "--work-dir", work, "--resume"])
    assert r.returncode == 0, r.stderr
    assert "passed over 1 damaged checkpoint(s) and took epoch_1.pth" in r.stderr + r.stdout


def test_test_py_writes_metrics_and_predictions(tmp_path, write_toy_config, run_cli):
    cfg = write_toy_config("ok.py", train_cfg=dict(by_epoch=True, max_epochs=2))
    work = tmp_path / "work"
    assert run_cli([TRAIN, cfg, "--work-dir", work]).returncode == 0
    out = tmp_path / "results.json"
    r = run_cli([TEST, cfg, work / "latest.pth", "--out", out])
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert len(res["predictions"]) == 64 and "r2" in res["metrics"]
    assert "r2" in r.stdout
    # The same r2 as the last validation of the training run.
    val = [json.loads(x) for f in work.glob("*.log.json") for x in f.read_text().splitlines()]
    assert res["metrics"]["r2"] == pytest.approx([x for x in val if x["mode"] == "val"][-1]["r2"], abs=1e-6)


def test_default_work_dir_is_work_dirs_config_name(tmp_path, write_toy_config, run_cli):
    cfg = write_toy_config("my_experiment.py", train_cfg=dict(by_epoch=True, max_epochs=1))
    r = run_cli([TRAIN, cfg, "--seed", "3"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    work = tmp_path / "work_dirs" / "my_experiment"
    assert (work / "my_experiment.py").is_file() and (work / "epoch_1.pth").is_file()
    assert _load(work / "latest.pth")["meta"]["seed"] == 3
    shutil.rmtree(work)


def test_amp_bfloat16_on_cpu_trains(tmp_path, write_toy_config):
    path = write_toy_config(amp=dict(enabled=True, dtype="bfloat16"), train_cfg=dict(by_epoch=True, max_epochs=1))
    runner = Runner(_cfg(path, tmp_path / "w"))
    runner.train()
    assert all(torch.isfinite(p).all() for p in runner.model.parameters())
    bad = write_toy_config("fp16.py", amp=dict(enabled=True, dtype="float16"))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="float16.*needs CUDA"):
            Runner(_cfg(bad, tmp_path / "w2")).train()


def test_console_scripts_are_installed():
    bindir = Path(sys.executable).parent
    assert (bindir / "nsmae-train").exists() and (bindir / "nsmae-test").exists()
    assert os.access(bindir / "nsmae-train", os.X_OK)


def test_parameters_no_loss_reaches_are_named_once(tmp_path, write_toy_config):
    @MODELS.register_module(force=True)
    class HalfUsedMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.used = torch.nn.Linear(8, 1)
            self.unused = torch.nn.Sequential(torch.nn.Linear(1, 4), torch.nn.Linear(4, 1))

        def loss(self, batch):
            return {"loss_main": (self.used(batch["x"]) - batch["y"]).pow(2).mean()}

        def predict(self, batch):
            return [{}] * len(batch["x"])

    path = write_toy_config(model=dict(type="HalfUsedMLP"), val_evaluator=None,
                            train_cfg=dict(by_epoch=True, max_epochs=2))
    runner = Runner(_cfg(path, tmp_path / "w"))
    runner.train()
    log = runner.logger.log_file.read_text()
    assert log.count("got no gradient in the first step") == 1  # once per run, not per step
    assert "4 of 6 trainable parameter tensors got no gradient in the first step: unused.0 (2), unused.1 (2)" in log
    assert "used.weight" not in log.split("got no gradient")[1].split("\n")[0]
    # a model whose every parameter trains says nothing
    toy = Runner(_cfg(write_toy_config("all_used.py", val_evaluator=None, train_cfg=dict(by_epoch=True, max_epochs=1)),
                      tmp_path / "w2"))
    toy.train()
    assert "got no gradient" not in toy.logger.log_file.read_text()
