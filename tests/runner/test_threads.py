"""train.py / test.py --threads: 'auto' leaves the cores other processes use alone; an explicit count is used."""

import pytest

from nsmae.runner import cli
from nsmae.runner.cli import threads_for


@pytest.mark.parametrize("cores, running, ranks, want", [
    (2, 1, 1, 2),  # quiet 2-core machine: both cores
    (2, 2, 1, 1),  # one other busy process: one thread (two would wait for each other at every barrier)
    (2, 5, 1, 1),  # never below one
    (16, 3, 1, 14),
    (16, 4, 4, 4),  # four ranks a node, nothing else: a quarter of the cores each
    (16, 6, 4, 3),  # ... and two other tasks: (16 - 2) // 4
    (8, -1, 1, 8),  # /proc/loadavg unreadable: all cores
])
def test_threads_for(cores, running, ranks, want):
    assert threads_for(cores, running, ranks) == want


def test_omp_num_threads_is_the_users_choice(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert cli.auto_threads() == 3


def test_cli_threads(tmp_path, write_toy_config, run_cli):
    from pathlib import Path

    train = Path(cli.__file__).resolve().parents[3] / "train.py"
    cfg = write_toy_config(train_cfg=dict(by_epoch=True, max_epochs=1))
    r = run_cli([train, cfg, "--threads", "0", "--work-dir", tmp_path / "w0"])
    assert r.returncode == 2 and "--threads takes 'auto' or an integer >= 1, got '0'" in r.stderr
    r = run_cli([train, cfg, "--threads", "1", "--work-dir", tmp_path / "w1"])
    assert r.returncode == 0, r.stderr
    assert "on cpu x1 (1 CPU thread per process)" in r.stderr
