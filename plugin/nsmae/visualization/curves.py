"""Learning curves: every logged loss term and metric of a run, from its ``*.log.json`` files."""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from pathlib import Path

from matplotlib.figure import Figure

from nsmae.errors import DataError
from nsmae.fileio import atomic_open

_SKIP = {"mode", "epoch", "inner_iter", "step", "time", "lr"}


def converged(curve: list[tuple[int, float]], tol: float = 0.01) -> bool | None:
    """Whether a validation curve has converged: it moves less than ``tol`` over the last fifth of the run
    (max - min of the evaluations from 80 % of the last one's step on, both ends included).

    Args:
        curve: ``[(step, value), ...]`` in step order (``read_log_json(...)["val"]["mAP"]``).
        tol: the largest movement that counts as converged (0.01 = 1 mAP point).

    Returns:
        None with fewer than two evaluations in the last fifth (nothing to tell from).
    """
    if not curve:
        return None
    tail = [v for step, v in curve if step >= 0.8 * curve[-1][0]]
    return None if len(tail) < 2 else max(tail) - min(tail) < tol


def read_log_json(work_dir: str | os.PathLike) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """``{mode: {key: [(step, value), ...]}}`` from every ``*.log.json`` in ``work_dir``.

    A resumed run appends a new log file; where two files log the same step,
    the later file (the resumed run) wins, so the curve has no duplicate steps.
    """
    files = sorted(Path(work_dir).glob("*.log.json"))
    if not files:
        raise DataError(f"no *.log.json files in {work_dir}")
    series: dict[str, dict[str, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    for f in files:
        lines = f.read_text().splitlines()
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:  # a run killed mid-write leaves a partial last line
                if n == len(lines):
                    continue
                raise DataError(f"{f}:{n}: not a JSON object ({e})") from e
            mode, step = rec.get("mode"), rec.get("step")
            if mode is None or step is None:
                continue
            for k, v in rec.items():
                if k in _SKIP or not isinstance(v, int | float) or isinstance(v, bool):
                    continue
                series[mode][k][int(step)] = float(v)
    return {m: {k: sorted(d.items()) for k, d in keys.items()} for m, keys in series.items()}


def headline_val_keys(keys: list[str], limit: int = 12) -> list[str]:
    """The validation metrics worth a panel: summary names first (``mAP``, ``NDS``, ``mIoU``, ``mATE``: no ``_``
    or ``/``), then view/layer summaries (``per/RMSE``), at most ``limit``; per-class and per-threshold
    breakdowns (``car_AP_0.5``, ``divider/IoU@0.5``: a hundred of them for nuScenes) stay in the log."""
    def rank(k: str) -> int:
        if "_" not in k and "/" not in k:
            return 0
        if "/" in k and "_" not in k.split("/", 1)[1] and "@" not in k:
            return 1
        return 2

    ranked = sorted((rank(k), k) for k in keys)
    return [k for r, k in ranked if r < 2][:limit]


def plot_learning_curves(work_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Plot every training loss term (log scale where positive) and the headline validation metrics to a PNG."""
    series = read_log_json(work_dir)
    train = {k: v for k, v in series.get("train", {}).items() if k.startswith("loss") or k.endswith("_err")}
    val = series.get("val", {})
    shown = headline_val_keys(list(val))
    panels = [("train", k, v) for k, v in sorted(train.items())] + [("val", k, val[k]) for k in shown]
    if not panels:
        raise DataError(f"{work_dir}: the logs hold no loss terms or metrics to plot")
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(4.2 * cols, 3.0 * rows))  # no pyplot: no global state, no backend switch
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, (mode, key, pts) in zip(axes.flat, panels):
        steps, values = zip(*pts)
        ax.plot(steps, values, marker="o" if mode == "val" or len(pts) < 30 else None, ms=3,
                color="tab:blue" if mode == "train" else "tab:orange")
        if mode == "train" and all(v > 0 for v in values) and max(values) / max(min(values), 1e-12) > 20:
            ax.set_yscale("log")
        ax.set_title(f"{mode}: {key}", fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    more = len(val) - len(shown)
    fig.suptitle(f"learning curves: {Path(work_dir).name}"
                 + (f" ({more} more val metrics in the *.log.json)" if more else ""), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (3.0 * rows)))  # room for the title above the first row
    out = Path(out) if out else Path(work_dir) / "learning_curves.png"
    with atomic_open(out, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    fig.clear()
    return out
