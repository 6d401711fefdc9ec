"""Faults a run must survive or stop on with a clear message: divergence, damaged checkpoints, a shared work dir,
weights that do not fit, and bad config values (issue "nothing silent, nothing lost")."""

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from nsmae.config import Config
from nsmae.errors import CheckpointError, ConfigError, DivergenceError, NonFiniteLossError
from nsmae.fileio import atomic_torch_save, payload_digest
from nsmae.registry import MODELS
from nsmae.runner import Runner
from nsmae.runner import checkpoint as ckpt_mod
from nsmae.runner.lock import LOCK_NAME, WorkDirLock

REPO = Path(__file__).resolve().parents[2]


def _cfg(path: Path, work_dir: Path, **options) -> Config:
    cfg = Config.fromfile(str(path))
    cfg.work_dir = str(work_dir)
    if options:
        cfg.merge_from_dict(options, allow_new_keys=True)
    return cfg


def _log_text(work_dir: Path) -> str:
    return "".join(p.read_text() for p in sorted(work_dir.glob("*.log")))


def _all_finite(path: Path) -> bool:
    sd = torch.load(path, weights_only=True)["state_dict"]
    return all(torch.isfinite(v).all() for v in sd.values() if v.is_floating_point())


# ----------------------------------------------------------------------------------------------- divergence
@MODELS.register_module(force=True)
class _FaultMLP(nn.Module):
    """A tiny regression MLP with BatchNorm whose faults are switched on at a given training iteration."""

    def __init__(self, fault: str = "none", at: int = 10**9, hidden: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(8, hidden), nn.BatchNorm1d(hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64))
        self.register_buffer("stat", torch.zeros(1))
        self.fault, self.at = fault, at

    def loss(self, batch):
        self.calls += 1
        err = self.net(batch["x"]) - batch["y"]
        loss = (err ** 2).mean()
        hit = int(self.calls) >= self.at
        if hit and self.fault == "grad":  # finite value (0), infinite gradient: d sqrt(u) / du at u = 0
            w = self.net[0].weight
            loss = loss + torch.sqrt((w - w.detach()).abs().sum())
        elif hit and self.fault == "buffer":  # the loss stays finite; a buffer does not
            self.stat.fill_(float("inf"))
        elif hit and self.fault == "explode":
            loss = loss * 1e4
        return {"loss_mse": loss}

    def predict(self, batch):
        return [{"y_hat": float(v)} for v in self.net(batch["x"])[:, 0]]


def test_sgd_at_lr_1000_stops_with_the_reason_in_the_log_and_only_finite_checkpoints(tmp_path, write_toy_config):
    # The fault campaign's case: lr=1000 took the loss to 7e18, wrote BatchNorm running_var = inf into the last
    # checkpoints and latest.pth, and exited 0.
    path = write_toy_config(model=dict(type="_FaultMLP"), optim_wrapper=dict(optimizer=dict(type="SGD", lr=1000.0)),
                            param_scheduler=None, train_cfg=dict(by_epoch=True, max_epochs=20), val_evaluator=None)
    work = tmp_path / "w"
    with pytest.raises(DivergenceError) as info:
        Runner(_cfg(path, work)).train()
    log = _log_text(work)
    assert type(info.value).__name__ in log and "stopped in epoch" in log
    assert "finished at" not in log
    ckpts = sorted(work.glob("*.pth"))
    assert all(_all_finite(p) for p in ckpts)  # never a checkpoint with a non-finite tensor


def test_non_finite_gradient_stops_before_the_step(tmp_path, write_toy_config):
    path = write_toy_config(model=dict(type="_FaultMLP", fault="grad", at=3), param_scheduler=None,
                            val_evaluator=None)
    runner = Runner(_cfg(path, tmp_path / "w"))
    with pytest.raises(DivergenceError, match=r"iteration 3 .*non-finite gradients in 1 parameter tensors "
                                              r"\(net\.0\.weight\); the step was not taken"):
        runner.train()
    assert all(torch.isfinite(p).all() for p in runner.model.parameters())  # the bad step was not applied


def test_non_finite_buffer_stops_and_latest_stays_the_last_good_checkpoint(tmp_path, write_toy_config):
    # 64 samples / batch 8: 8 iterations an epoch; the buffer turns inf in the second epoch.
    path = write_toy_config(model=dict(type="_FaultMLP", fault="buffer", at=12), val_evaluator=None)
    work = tmp_path / "w"
    with pytest.raises(DivergenceError, match=r"epoch 2, iteration 12 .*non-finite values in stat"):
        Runner(_cfg(path, work)).train()
    assert sorted(p.name for p in work.glob("*.pth")) == ["epoch_1.pth", "latest.pth"]
    assert os.path.samefile(work / "latest.pth", work / "epoch_1.pth") and _all_finite(work / "latest.pth")
    assert "non-finite values in stat" in _log_text(work)


def test_checkpoint_is_never_written_with_non_finite_state(tmp_path, write_toy_config):
    path = write_toy_config(model=dict(type="_FaultMLP"), val_evaluator=None, train_cfg=dict(max_epochs=1))
    runner = Runner(_cfg(path, tmp_path / "w"))
    runner.train()
    runner.model.stat.fill_(float("nan"))
    with pytest.raises(DivergenceError, match="refusing to write a checkpoint.*stat"):
        runner.save_checkpoint("epoch_9.pth")
    assert not (tmp_path / "w" / "epoch_9.pth").exists()


def test_loss_explosion_past_the_factor_of_its_running_median_stops(tmp_path, write_toy_config):
    over = dict(model=dict(type="_FaultMLP", fault="explode", at=30), val_evaluator=None,
                train_cfg=dict(by_epoch=True, max_epochs=5))
    path = write_toy_config(**over)
    with pytest.raises(NonFiniteLossError, match=r"the loss exploded: .* more than divergence_guard.loss_factor=100 "
                                                 r"times its running median .*iteration 30 "):
        Runner(_cfg(path, tmp_path / "a")).train()
    # Off, the same run goes to its end (the guard's factor is the user's to choose).
    path = write_toy_config(name="off.py", divergence_guard=dict(loss_factor=None), **over)
    Runner(_cfg(path, tmp_path / "b")).train()
    with pytest.raises(ConfigError, match=r"divergence_guard.loss_factor must be a number > 1"):
        Runner(_cfg(write_toy_config(name="bad.py", divergence_guard=dict(loss_factor=0.5), **over),
                    tmp_path / "c")).train()


# ---------------------------------------------------------------------------------------------- checksums
def _flip_tensor_bytes(path: Path, pattern: bytes, n: int = 8) -> None:
    data = bytearray(path.read_bytes())
    at = data.find(pattern)
    assert at >= 0, "the tensor's bytes are stored uncompressed in torch's zip"
    data[at:at + n] = bytes(b ^ 0xFF for b in data[at:at + n])
    path.write_bytes(bytes(data))


def test_checksum_is_sha256_of_the_canonical_payload_and_a_flipped_byte_is_caught(tmp_path):
    t = torch.full((64,), 1.2345, dtype=torch.float32)
    obj = {"state_dict": {"w": t}, "meta": {"epoch": 1}}
    # Independent reference: the canonical stream written out by hand.
    h = hashlib.sha256()
    h.update(b"{2;")
    h.update(b"str:'meta';")
    h.update(b"{1;" + b"str:'epoch';" + b"int:1;" + b"}")
    h.update(b"str:'state_dict';")
    h.update(b"{1;" + b"str:'w';" + b"Ttorch.float32(64,);" + t.numpy().tobytes() + b"}")
    h.update(b"}")
    assert payload_digest(obj) == h.hexdigest()

    path = tmp_path / "c.pth"
    atomic_torch_save(obj, path)
    assert ckpt_mod.load_checkpoint_file(path)["meta"]["checksum"]["sha256"] == h.hexdigest()
    _flip_tensor_bytes(path, t[:4].numpy().tobytes())
    # torch itself does not notice: its zip reader skips the CRC and the values are simply wrong ...
    assert not torch.equal(torch.load(path, weights_only=True)["state_dict"]["w"], t)
    # ... the checksum does, and the error names the file.
    with pytest.raises(CheckpointError, match=rf"checkpoint {path} is corrupted: the SHA-256"):
        ckpt_mod.load_checkpoint_file(path)
    with pytest.raises(CheckpointError, match="corrupted"):
        ckpt_mod.load_weights(nn.Linear(1, 1), path)


def test_files_without_a_checksum_still_load(tmp_path):
    path = tmp_path / "third_party.pth"
    torch.save({"state_dict": {"weight": torch.ones(1, 1), "bias": torch.zeros(1)}}, path)
    m = nn.Linear(1, 1)
    ckpt_mod.load_weights(m, path)
    assert float(m.weight.detach()) == 1.0


def _train_toy(write_toy_config, work: Path, epochs: int = 3, resume=None):
    path = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=epochs), checkpoint=dict(interval=1))
    runner = Runner(_cfg(path, work))
    runner.train(resume=resume)
    return runner


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_resume_falls_back_to_the_newest_intact_checkpoint_and_says_which(tmp_path, write_toy_config, damage):
    ref = _train_toy(write_toy_config, tmp_path / "ref", epochs=3)
    work = tmp_path / "w"
    _train_toy(write_toy_config, work, epochs=3)
    latest = work / "latest.pth"  # the same inode as epoch_3.pth: both are damaged
    if damage == "truncate":
        latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])
    else:
        sd = torch.load(latest, weights_only=True)["state_dict"]
        _flip_tensor_bytes(latest, sd["net.0.weight"].flatten()[:2].numpy().tobytes())
    runner = _train_toy(write_toy_config, work, epochs=3, resume="auto")
    log = _log_text(work)
    assert "passed over 1 damaged checkpoint(s) and took epoch_2.pth (the newest intact one): latest.pth:" in log
    # Epoch 3 was trained again from epoch 2; resuming is exact, so the weights equal the undamaged run's.
    for k, v in ref.model.state_dict().items():
        assert torch.equal(v, runner.model.state_dict()[k]), k
    assert ckpt_mod.load_checkpoint_file(work / "latest.pth")["meta"]["epoch"] == 3


def test_resume_with_every_checkpoint_damaged_lists_them_all(tmp_path, write_toy_config):
    work = tmp_path / "w"
    _train_toy(write_toy_config, work, epochs=2)
    for p in work.glob("epoch_*.pth"):
        p.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=r"no intact checkpoint in .*latest.pth: .* \| epoch_1.pth: "):
        _train_toy(write_toy_config, work, epochs=2, resume="auto")


# ------------------------------------------------------------------------------------------- work-dir lock
_HOLDER = """
import sys, time
sys.path.insert(0, {plugin!r})
from nsmae.runner.lock import WorkDirLock
WorkDirLock({work!r}).acquire()
print("locked", flush=True)
time.sleep(120)
"""


def test_a_second_run_in_a_locked_work_dir_is_refused_and_a_dead_holder_is_reported(tmp_path, write_toy_config):
    work = tmp_path / "w"
    work.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER.format(plugin=str(REPO / "plugin"), work=str(work))],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        path = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=1))
        with pytest.raises(ConfigError, match=rf"work dir {work} is in use by another run \(pid {holder.pid} on "
                                              rf"host {socket.gethostname()}, started .*"):
            Runner(_cfg(path, work)).train()
        assert not list(work.glob("*.pth"))
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # The holder was killed: its entry stays in the file, its flock went with it.
    Runner(_cfg(path, work)).train()
    assert f"taking over the stale entry of pid {holder.pid}" in _log_text(work)
    assert not (work / LOCK_NAME).exists()  # released at the end of the run


def test_lock_entry_from_another_host_is_refused_while_its_heartbeat_is_fresh(tmp_path):
    lock = tmp_path / LOCK_NAME
    lock.write_text(json.dumps({"pid": 1, "host": "other-node", "started": "2026-01-01 00:00:00", "command": "x"}))
    with pytest.raises(ConfigError, match=r"locked by a run on another host \(pid 1 on host other-node.*delete"):
        WorkDirLock(tmp_path).acquire()
    old = time.time() - 3600
    os.utime(lock, (old, old))  # no heartbeat for an hour: that run is gone
    wl = WorkDirLock(tmp_path)
    assert "taking over the stale entry of pid 1 on host other-node" in wl.acquire()
    wl.release()


def test_two_train_py_runs_in_one_work_dir(tmp_path, write_toy_config, run_cli):
    path = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=200))
    work = tmp_path / "w"
    first = subprocess.Popen([sys.executable, str(REPO / "train.py"), str(path), "--work-dir", str(work)],
                             env={**os.environ, "PYTHONPATH": str(REPO / "examples" / "toy_regression")},
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            if (work / LOCK_NAME).is_file() and (work / LOCK_NAME).read_text().strip():
                break
            time.sleep(0.05)
        second = run_cli([REPO / "train.py", path, "--work-dir", work])
        assert second.returncode == 2
        assert f"is in use by another run (pid {first.pid}" in second.stderr
    finally:
        first.kill()
        first.wait()


# ---------------------------------------------------------------------------------------------- load_from
def test_load_from_that_matches_nothing_is_an_error_listing_the_keys(tmp_path, toy_plugin):
    model = toy_plugin.ToyMLP(hidden=16, depth=1)
    path = tmp_path / "other.pth"
    atomic_torch_save({"state_dict": {f"module.{k}": v for k, v in model.state_dict().items()}}, path)
    with pytest.raises(CheckpointError, match=r"none of the model's 4 tensors loaded.*Not loaded: .*In the file but "
                                              r"not in the model: module.net.0.weight.*prefix_map, e.g. \{'module.'"):
        ckpt_mod.load_weights(toy_plugin.ToyMLP(hidden=16, depth=1), path)
    ckpt_mod.load_weights(toy_plugin.ToyMLP(hidden=16, depth=1), path, prefix_map={"module.": ""})


class _Det(nn.Module):
    TASK_HEADS = ("heads.",)

    def __init__(self, n_cls: int):
        super().__init__()
        self.embedding = nn.ModuleDict({"enc": nn.Linear(4, 4), "fuser": nn.Linear(4, 4)})
        self.decoder = nn.Linear(4, 4)
        self.heads = nn.ModuleDict({"object": nn.Linear(4, n_cls)})


def test_load_from_covers_what_the_file_provides_except_task_heads_and_not_pretrained_parts(tmp_path):
    src = _Det(3)
    # A whole detector with other classes: the heads' shapes differ, everything else loads.
    whole = tmp_path / "whole.pth"
    atomic_torch_save({"state_dict": src.state_dict()}, whole)
    report = ckpt_mod.load_weights(_Det(5), whole)
    assert [s.split(":")[0] for s in report["shape_mismatch"]] == ["heads.object.bias", "heads.object.weight"]
    # An embedding export that leaves out the fuser (recorded in its meta): the decoder and fuser need not load.
    emb = tmp_path / "emb.pth"
    sd = {k: v for k, v in src.state_dict().items() if k.startswith("embedding.enc.")}
    atomic_torch_save({"state_dict": sd, "meta": {"not_pretrained": ["embedding.fuser."]}}, emb)
    ckpt_mod.load_weights(_Det(3), emb)
    # Without that record the missing fuser is named.
    bare = tmp_path / "bare.pth"
    atomic_torch_save({"state_dict": sd}, bare)
    with pytest.raises(CheckpointError, match=r"2 of the 4 tensors it should provide did not load. Not loaded: "
                                              r"embedding.fuser.weight, embedding.fuser.bias"):
        ckpt_mod.load_weights(_Det(3), bare)
    # A share that must load, instead.
    ckpt_mod.load_weights(_Det(3), bare, min_loaded=0.25)
    with pytest.raises(CheckpointError, match=r"2 of the model's 8 tensors loaded \(25%\), below load_cfg.min_loaded"):
        ckpt_mod.load_weights(_Det(3), bare, min_loaded=0.5)


# ------------------------------------------------------------------------------------- clear config errors
def test_custom_import_that_raises_or_does_not_parse_is_a_config_error(tmp_path, write_toy_config):
    (tmp_path / "raising_mod.py").write_text("x = 1\nraise RuntimeError('boom at import')\n")
    (tmp_path / "broken_mod.py").write_text("def f(:\n    pass\n")
    path = write_toy_config(name="a.py", custom_imports=dict(imports=["toy_regression", "raising_mod"]))
    with pytest.raises(ConfigError, match=r"custom_imports module 'raising_mod' failed while importing at "
                                          r".*raising_mod.py:2 \(RuntimeError: boom at import\)"):
        Config.fromfile(str(path))
    path = write_toy_config(name="b.py", custom_imports=dict(imports=["broken_mod"], allow_failed_imports=True))
    with pytest.raises(ConfigError, match=r"'broken_mod' failed while importing at .*broken_mod.py:1 \(SyntaxError"):
        Config.fromfile(str(path))


@pytest.mark.parametrize("over, message", [
    (dict(train_dataloader=dict(batch_size=0, dataset=dict(type="ToyRegressionDataset"))),
     r"train_dataloader.batch_size must be an integer >= 1 \(samples per process\), got 0"),
    (dict(optim_wrapper=dict(optimizer=dict(type="AdamW", lr=-1))),
     r"optim_wrapper.optimizer.lr must be a finite number >= 0, got -1"),
    (dict(optim_wrapper=dict(optimizer=dict(type="AdamW", lr=1e-3, betas=(2.0, 0.9)))),
     r"optim_wrapper.optimizer: AdamW\(.*\) failed: Invalid beta parameter"),
])
def test_bad_numbers_in_the_config_are_config_errors(tmp_path, write_toy_config, over, message):
    with pytest.raises(ConfigError, match=message):
        Runner(_cfg(write_toy_config(**over), tmp_path / "w")).train()


def test_test_py_refuses_a_checkpoint_with_non_finite_buffers(tmp_path, write_toy_config):
    # A file written before the guard existed (the campaign's: BatchNorm running_var = inf gave mAP 0, no warning).
    path = write_toy_config(model=dict(type="_FaultMLP"), train_cfg=dict(max_epochs=1))
    Runner(_cfg(path, tmp_path / "w")).train()
    ckpt = torch.load(tmp_path / "w" / "latest.pth", weights_only=True)
    ckpt["state_dict"]["net.1.running_var"][0] = float("inf")
    del ckpt["meta"]["checksum"]
    torch.save(ckpt, tmp_path / "old.pth")
    with pytest.raises(CheckpointError, match=r"old.pth holds non-finite weights or buffers \(net.1.running_var\)"):
        Runner(_cfg(path, tmp_path / "t")).test(tmp_path / "old.pth")
