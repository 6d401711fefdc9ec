"""`--cfg-options train_cfg.max_iters=N`: a short run with the config's schedule compressed into N iterations,
validated at its end; the logged lr is the one each step used; train_cfg errors say what conflicts."""

import json

import pytest
import torch

from nsmae.config import Config, parse_cfg_options
from nsmae.errors import ConfigError
from nsmae.runner import Runner


def _train_logs(work_dir):
    (log,) = work_dir.glob("*.log.json")
    return [r for r in map(json.loads, log.read_text().splitlines()) if r.get("mode") == "train"]


def test_max_iters_caps_an_epoch_run_and_compresses_its_schedule(tmp_path, write_toy_config):
    path = write_toy_config("toy.py", log_config=dict(interval=1),
                            param_scheduler=dict(type="OneCycleLR", pct_start=0.3))
    cfg = Config.fromfile(str(path))
    cfg.work_dir = str(tmp_path / "w")
    cfg.merge_from_dict(parse_cfg_options(["train_cfg.max_iters=5"]))  # no --allow-new-keys needed
    runner = Runner(cfg)
    metrics = runner.train()
    assert runner.iter == 5 and runner.epoch == 0  # 8 iterations per epoch, stopped inside the first
    assert metrics and "r2" in metrics  # validated at the end of the capped run
    # the lr logged at step k is the lr step k used: torch's OneCycleLR over the 5 steps, by hand
    opt = torch.optim.AdamW([torch.zeros(1, requires_grad=True)], lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=5, pct_start=0.3)
    want = []
    for _ in range(5):
        want.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    got = [r["lr"] for r in _train_logs(tmp_path / "w")]
    assert got == pytest.approx(want, rel=1e-9)
    assert (tmp_path / "w" / "iter_5.pth").exists()


def test_train_cfg_errors_name_the_conflict(tmp_path, write_toy_config):
    cfg = Config.fromfile(str(write_toy_config("toy.py", train_cfg=dict(by_epoch=False, max_iters=4, max_epochs=3))))
    cfg.work_dir = str(tmp_path / "w")
    with pytest.raises(ConfigError, match=r"by_epoch=False counts iterations.*max_epochs=3 would be ignored"):
        Runner(cfg).train()
    cfg = Config.fromfile(str(write_toy_config("toy2.py", train_cfg=dict(max_iters=4, val_interval=2))))
    cfg.work_dir = str(tmp_path / "w2")
    runner = Runner(cfg)
    runner.train()  # max_iters alone: an iteration-based run
    assert runner.iter == 4 and not runner.by_epoch
    # epochs are counted alike everywhere: the validations inside epoch 1 say epoch 1, as its train lines do
    (log,) = (tmp_path / "w2").glob("*.log.json")
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    assert {r["epoch"] for r in recs if r["mode"] == "val"} == {r["epoch"] for r in recs if r["mode"] == "train"} == {1}


def test_a_config_inside_its_work_dir_is_never_overwritten(tmp_path, write_toy_config):
    work = tmp_path / "w"
    work.mkdir()
    path = write_toy_config("toy.py", directory=work, train_cfg=dict(by_epoch=True, max_epochs=1))
    before = path.read_text()
    cfg = Config.fromfile(str(path))
    cfg.work_dir = str(work)
    Runner(cfg).train()
    assert path.read_text() == before  # the flattened copy goes beside it
    assert Config.fromfile(str(work / "toy.merged.py")).train_cfg == {"by_epoch": True, "max_epochs": 1}
