"""Logs a reader can use: a one-line validation summary, no empty log files from a run that fails at once."""

import json

import pytest

from nsmae.config import Config
from nsmae.errors import NsmaeError
from nsmae.runner import Runner


def test_validation_line_is_one_headline_summary(tmp_path, write_toy_config):
    cfg = Config.fromfile(str(write_toy_config("toy.py", train_cfg=dict(by_epoch=True, max_epochs=1))))
    cfg.work_dir = str(tmp_path / "w")
    Runner(cfg).train()
    (log,) = (tmp_path / "w").glob("*.log")
    (line,) = [x for x in log.read_text().splitlines() if " val " in x]
    assert line.split(" INFO ")[1].startswith("val epoch 1: r2 ")  # the save_best metric first
    (js,) = (tmp_path / "w").glob("*.log.json")
    val = [json.loads(x) for x in js.read_text().splitlines() if '"val"' in x]
    assert val and "r2" in val[0]  # every metric stays in the JSON log


def test_a_run_that_fails_at_once_leaves_no_empty_logs(tmp_path, write_toy_config):
    cfg = Config.fromfile(str(write_toy_config("toy.py", train_cfg=dict(by_epoch=True))))  # no max_epochs
    cfg.work_dir = str(tmp_path / "w")
    with pytest.raises(NsmaeError, match="needs max_epochs"):
        Runner(cfg).train()
    logs = list((tmp_path / "w").glob("*.log*"))
    assert all(p.stat().st_size > 0 for p in logs), [(p.name, p.stat().st_size) for p in logs]
