"""Shared pieces of the runner tests: the example toy plugin and small config builders."""

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TOY_DIR = REPO / "examples" / "toy_regression"


@pytest.fixture(scope="session", autouse=True)
def toy_plugin():
    """Import the example plugin once (its registrations are global)."""
    if str(TOY_DIR) not in sys.path:
        sys.path.insert(0, str(TOY_DIR))
    import toy_regression

    return toy_regression


def _toy_cfg_text(**over) -> str:
    """A complete toy training config as the text of a .py file; keyword args override top-level keys."""
    base = dict(
        custom_imports=dict(imports=["toy_regression"], allow_failed_imports=False),
        model=dict(type="ToyMLP", in_dim=8, hidden=32, depth=2, dropout=0.0),
        train_dataloader=dict(batch_size=8, num_workers=0, dataset=dict(type="ToyRegressionDataset", num_samples=64,
                                                                        seed=0)),
        val_dataloader=dict(batch_size=64, dataset=dict(type="ToyRegressionDataset", num_samples=64, seed=1)),
        val_evaluator=dict(type="RegressionMetric"),
        train_cfg=dict(by_epoch=True, max_epochs=3, val_interval=1),
        optim_wrapper=dict(optimizer=dict(type="AdamW", lr=3e-3, weight_decay=0.01)),
        param_scheduler=dict(type="OneCycleLR", pct_start=0.3),
        checkpoint=dict(interval=1, max_keep_ckpts=-1, save_best="r2"),
        log_config=dict(interval=4),
        randomness=dict(seed=0, deterministic=True),
    )
    base.update(over)
    return "\n".join(f"{k} = {v!r}" for k, v in base.items()) + "\n"


@pytest.fixture
def write_toy_config(tmp_path):
    """``write_toy_config(name='toy_cfg.py', extra='', **overrides) -> Path`` of a toy config in tmp_path."""

    def _write(name: str = "toy_cfg.py", extra: str = "", directory: Path | None = None, **over) -> Path:
        path = (directory or tmp_path) / name
        path.write_text(_toy_cfg_text(**over) + extra)
        return path

    return _write


@pytest.fixture
def run_cli(tmp_path):
    """``run_cli(args, cwd=None) -> CompletedProcess`` of ``python <args>`` with the toy plugin importable."""
    import os
    import subprocess

    env = dict(os.environ)
    env["PYTHONPATH"] = str(TOY_DIR) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NSMAE_DEBUG", None)

    def _run(args, cwd=None, timeout=300):
        return subprocess.run([sys.executable, *map(str, args)], cwd=cwd or tmp_path, env=env, capture_output=True,
                              text=True, timeout=timeout)

    return _run
