"""A run on a ShardedDataset, killed mid-epoch (SIGKILL) and resumed with ``--resume``, trains on exactly the frames
of the run that was never killed, in the same order: none repeated, none skipped (two dataloader workers)."""

import json
from pathlib import Path

import torch

from nsmae.datasets.infos import load_infos

REPO = Path(__file__).resolve().parents[2]
TRAIN = REPO / "train.py"

# A model that learns a scale of the real point clouds and records, per iteration, the frames of its batch (written
# by the model itself, so the record is what training consumed, not what a sampler would give).
RECORDER = '''
import json, os, signal
import torch
from torch import nn
from nsmae.registry import HOOKS, MODELS
from nsmae.runner import Hook

@MODELS.register_module()
class FrameRecorder(nn.Module):
    def __init__(self, log):
        super().__init__()
        self.log = log
        self.w = nn.Parameter(torch.ones(()))

    def loss(self, batch):
        pts = torch.cat([torch.as_tensor(p[:, :3]) for p in batch["points"]])
        return {"loss_scale": (self.w * pts.abs().mean() - 1.0) ** 2}

    def predict(self, batch):
        return [{} for _ in batch["sample_token"]]

@HOOKS.register_module()
class RecordAndKill(Hook):
    def __init__(self, log, kill_at=None):
        self.log, self.kill_at = log, kill_at

    def after_train_iter(self, runner, batch_idx, batch, outputs):
        with open(self.log, "a") as f:
            f.write(json.dumps([runner.iter, list(batch["sample_token"])]) + "\\n")
        if runner.iter == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
'''


def _config(tmp: Path, manifest: Path, name: str, log: Path, kill_at: int | None) -> Path:
    cfg = dict(
        custom_imports=dict(imports=["frame_recorder"], allow_failed_imports=False),
        model=dict(type="FrameRecorder", log=str(log)),
        train_dataloader=dict(batch_size=2, num_workers=2, dataset=dict(
            type="ShardedDataset", manifest=str(manifest), max_open_shards=2,
            pipeline=[dict(type="LoadPoints", use_dims=4)])),
        train_cfg=dict(by_epoch=True, max_epochs=2),
        optim_wrapper=dict(optimizer=dict(type="SGD", lr=0.01)),
        checkpoint=dict(interval=2, by_epoch=False, max_keep_ckpts=1),
        log_config=dict(interval=4),
        randomness=dict(seed=5),
        custom_hooks=[dict(type="RecordAndKill", log=str(log), kill_at=kill_at)],
    )
    path = tmp / f"{name}.py"
    path.write_text("\n".join(f"{k} = {v!r}" for k, v in cfg.items()) + "\n")
    return path


def _records(log: Path) -> list[tuple[int, list[str]]]:
    return [tuple(json.loads(line)) for line in log.read_text().splitlines()]


def test_killed_mid_epoch_and_resumed_trains_on_the_same_frames(tmp_path, scene_copy_shards, run_cli):
    # 8 copies of the fixture's train scene (2 frames each, new tokens): 16 frames in 8 shards of 2.
    manifest = scene_copy_shards(tmp_path, scenes=8, frames_per_shard=2)
    data = load_infos(tmp_path / "infos_all.json")["data_list"]
    (tmp_path / "frame_recorder.py").write_text(RECORDER)

    ref_log, killed_log = tmp_path / "ref.jsonl", tmp_path / "killed.jsonl"
    ref = _config(tmp_path, manifest, "ref", ref_log, None)
    killed = _config(tmp_path, manifest, "killed", killed_log, kill_at=11)  # iteration 11: epoch 2, batch 3 of 8
    r = run_cli([TRAIN, ref, "--work-dir", tmp_path / "ref"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli([TRAIN, killed, "--work-dir", tmp_path / "killed"], cwd=tmp_path)
    assert r.returncode == -9, r.stderr  # really killed
    done = torch.load(tmp_path / "killed" / "latest.pth", weights_only=True)["meta"]["iter"]
    assert done == 10  # the last checkpoint: iteration 10, mid-epoch 2 (batch 2 of 8)
    before = [rec for rec in _records(killed_log) if rec[0] <= done]  # what the checkpoint holds the result of
    killed_log.unlink()
    r = run_cli([TRAIN, killed, "--work-dir", tmp_path / "killed", "--resume", "--cfg-options",
                 "custom_hooks.0.kill_at=None"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    after = _records(killed_log)
    expected = _records(ref_log)
    assert [rec[0] for rec in expected] == list(range(1, 17))
    assert before + after == expected  # same frames, same order, same iteration numbers
    epoch2 = [t for it, batch in expected if it > 8 for t in batch]
    assert sorted(epoch2) == sorted(s["token"] for s in data)  # and each epoch reads every frame once
