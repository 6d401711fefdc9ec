#!/usr/bin/env python
"""The label-efficient study (the paper's Table 5) and the pre-training ablation (Table 6) on one command.

    python data_tools/study.py --config configs/study/bevfusion-tiny_synthetic.py \\
        [--ratios 0.01 0.05 0.1 1.0] [--seeds 0 1 2]
    python data_tools/study.py --config configs/study/bevfusion-tiny_synthetic.py \\
        --ablation configs/nsmae/ablation/ --ratio 0.1 --seeds 0 1 2

A study config (``configs/study/*.py``) names the pre-training config, the fine-tuning config (the same
detector), the dataset (generated with ``data_tools/create_synthetic.py`` when it is missing), the
schedules and the metrics to report:

- study mode: per seed, NS-MAE pre-training once, then for every label ratio the detector is fine-tuned
  twice with the SAME iterations, labelled subset (``label_ratio``, ``label_seed`` = seed: nested subsets) and
  seed: from scratch and from the exported NS-MAE embedding (``load_from``).
- ablation mode: every pre-training config in the folder (A1 ... default of Table 6) is pre-trained and
  fine-tuned at one ratio, next to the baseline (no pre-training). ``--rows A1 A2`` trains only those rows
  (to split the ablation over processes, like ``--inits`` splits the study); the table shows every finished row.

Every run is its own work dir under the study's ``work_dir`` (``pretrain_<name>_s<seed>``,
``finetune_<init>_r<ratio>_s<seed>``) and is a ``train.py`` subprocess. A finished run leaves
``done.json`` (its final metrics, written atomically) and is never repeated; an interrupted one resumes from
its ``latest.pth``: run the same command again and the study continues where it stopped.

Outputs in the work dir: ``study.json`` (every run's metrics and the mean / standard deviation over seeds),
``study.md`` (the table, per-class AP, which runs converged, the study's cost), ``study.png`` (validation mAP
against the fine-tune iteration, scratch vs NS-MAE, one panel per label ratio) and ``study_ratios.png``
(metrics against the label ratio, error bars over seeds); ``ablation.json`` / ``ablation.md`` in ablation mode.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "plugin"))

from nsmae.config import Config  # noqa: E402
from nsmae.errors import ConfigError, DataError, NsmaeError  # noqa: E402
from nsmae.fileio import atomic_write_json, atomic_write_text  # noqa: E402
from nsmae.runner.cli import auto_threads  # noqa: E402
from nsmae.visualization import converged, read_log_json  # noqa: E402

_REQUIRED = ("pretrain_config", "finetune_config", "data_root", "work_dir")


# ------------------------------------------------------------------------------------------ config
def load_study(path: str) -> Config:
    cfg = Config.fromfile(path)
    missing = [k for k in _REQUIRED if k not in cfg]
    if missing:
        raise ConfigError(f"study config {path}: missing {missing}; it needs {list(_REQUIRED)} (see "
                          f"configs/study/bevfusion-tiny_synthetic.py)")
    cfg.setdefault("ratios", [0.01, 0.05, 0.1, 1.0])
    cfg.setdefault("seeds", [0, 1, 2])
    cfg.setdefault("pretrain_options", {})
    cfg.setdefault("finetune_options", {})
    cfg.setdefault("finetune_iters", 300)
    cfg.setdefault("finetune_evals", 5)
    cfg.setdefault("metrics", ["mAP", "NDS"])
    cfg.setdefault("pretrain_metrics", [])
    cfg.setdefault("dataset", None)
    return cfg


def _fmt_ratio(r: float) -> str:
    return f"{r:g}"


def _options(d: dict) -> list[str]:
    """``--cfg-options`` words: strings as they are (a str-typed key takes the raw text), the rest as literals."""
    return [f"{k}={v}" if isinstance(v, str) else f"{k}={v!r}" for k, v in d.items()]


def _data_options(cfg: Config, prefix_keys=("train_dataloader", "val_dataloader", "test_dataloader")) -> dict:
    return {f"{k}.dataset.data_root": str(cfg.data_root) for k in prefix_keys}


# ------------------------------------------------------------------------------------------ runs
class Study:
    def __init__(self, cfg: Config, dry_run: bool = False, report_only: bool = False):
        self.cfg = cfg
        self.root = Path(cfg.work_dir)
        self.dry_run = dry_run
        self.report_only = report_only  # tables of the finished runs; trains nothing, writes only the tables
        self.python = sys.executable

    def reader(self) -> Study:
        """A Study that only reads finished runs and trains nothing: this one if report-only, else a twin (for the
        runs another process trains: ``--inits``, ``--rows``)."""
        return self if self.report_only else Study(self.cfg, report_only=True)

    def ensure_dataset(self) -> None:
        root = Path(self.cfg.data_root)
        if (root / "infos_train.json").is_file() and (root / "infos_val.json").is_file():
            return
        spec = self.cfg.dataset
        if not spec:
            raise ConfigError(f"study: {root}/infos_train.json does not exist and the study config has no "
                              f"'dataset' entry to generate it")
        args = [self.python, str(REPO / "data_tools" / "create_synthetic.py"), "--out", str(root)]
        for k, v in spec.items():
            flag = f"--{k.replace('_', '-')}"
            if isinstance(v, bool):
                args += [flag] if v else []
            else:
                args += [flag] + ([str(x) for x in v] if isinstance(v, (list, tuple)) else [str(v)])
        print(f"study: generating the dataset in {root}", flush=True)
        self._call(args, root.parent / f".{root.name}.generate.log")

    def _call(self, args: list[str], log: Path | None = None) -> None:
        if self.dry_run:
            print("  $ " + " ".join(args))
            return
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        r = subprocess.run(args, cwd=REPO, env=env)
        if r.returncode != 0:
            raise NsmaeError(f"study: the command failed with exit code {r.returncode}: {' '.join(args)}")

    def run_train(self, name: str, config: str, options: dict, seed: int, load_from: str | None = None) -> dict:
        """One training run in its own work dir; returns its final metrics (done.json), resuming if needed."""
        work = self.root / name
        if self.dry_run or self.report_only:
            return self._run_train_locked(work, name, config, options, seed, load_from)
        work.mkdir(parents=True, exist_ok=True)
        with _RunLock(work, name):
            return self._run_train_locked(work, name, config, options, seed, load_from)

    def _run_train_locked(self, work: Path, name: str, config: str, options: dict, seed: int,
                          load_from: str | None) -> dict:
        done = work / "done.json"
        if done.is_file():
            rec = json.loads(done.read_text())
            # as JSON holds it (tuples as lists), to compare with what done.json recorded
            want = json.loads(json.dumps({"config": config, "seed": seed, "load_from": load_from, "options": options}))
            got = {k: rec.get(k) for k in want}
            if got["load_from"] and load_from:  # a study dir may be moved: the run it starts from is what counts
                got["load_from"], want["load_from"] = (str(Path(*Path(x).parts[-2:])) for x in (got["load_from"],
                                                                                               load_from))
            if want != got:  # a finished run of other settings is not this run's result
                diff = {k: (got[k], want[k]) for k in want if want[k] != got[k]}
                raise ConfigError(f"study: {done} is a finished run with other settings ({diff}, recorded vs "
                                  f"asked); move {work} away or pass another --work-dir")
            return dict(rec["metrics"], train_loss=_final_train_loss(work), _curve=_val_curve(work),
                        _cpu_s=(rec.get("seconds") or 0) * rec.get("threads", _threads()))
        if self.report_only:
            return {}
        threads = auto_threads()  # chosen here, so the CPU time recorded below is the run's
        args = [self.python, str(REPO / "train.py"), config, "--work-dir", str(work), "--seed", str(seed),
                "--allow-new-keys", "--threads", str(threads)]
        if (work / "latest.pth").is_file():
            args.append("--resume")
        if load_from:
            args += ["--load-from", load_from]
        opts = _options(options)
        if opts:
            args += ["--cfg-options", *opts]
        print(f"study: run {name}" + (" (resuming)" if "--resume" in args else ""), flush=True)
        t0 = time.time()
        self._call(args)
        if self.dry_run:
            return {}
        metrics = _last_val_metrics(work)
        seconds = round(time.time() - t0, 1)
        atomic_write_json(done, {"name": name, "config": config, "seed": seed, "load_from": load_from,
                                 "options": options, "metrics": metrics, "seconds": seconds, "threads": threads})
        return dict(metrics, train_loss=_final_train_loss(work), _curve=_val_curve(work), _cpu_s=seconds * threads)

    def pretrain(self, name: str, config: str, seed: int) -> tuple[str, dict]:
        """Pre-train (once per seed) and export the embedding; returns (embedding path, metrics)."""
        run = f"pretrain_{name}_s{seed}"
        options = dict(_data_options(self.cfg, ("train_dataloader", "val_dataloader")), **self.cfg.pretrain_options)
        metrics = self.run_train(run, config, options, seed)
        emb = self.root / run / "embedding.pth"
        if self.report_only:
            return str(emb), metrics
        if not emb.is_file():
            self._call([self.python, str(REPO / "data_tools" / "export_embedding.py"),
                        str(self.root / run / "latest.pth"), str(emb)])
        renders = self.root / run / "renders"
        if self.cfg.get("visualize") and not (renders / "done").exists():
            self._call([self.python, str(REPO / "data_tools" / "visualize_render.py"), config,
                        str(self.root / run / "latest.pth"), "--index", "0", "--out", str(renders),
                        "--cfg-options", f"val_dataloader.dataset.data_root={self.cfg.data_root}"])
            if not self.dry_run:
                (renders / "done").write_text("ok\n")
        return str(emb), metrics

    def finetune(self, init: str, ratio: float, seed: int, load_from: str | None, tag: str = "") -> dict:
        n = int(self.cfg.finetune_iters)
        options = dict(_data_options(self.cfg), **{
            "train_dataloader.dataset.label_ratio": float(ratio),
            "train_dataloader.dataset.label_seed": int(seed),
            # `finetune_evals` evaluations (5: at 20 % ... 100 % of the run): the learning curves in study.png and
            # the convergence test (validation mAP moving less than 1 point over the last fifth) come from them
            "train_cfg": {"_delete_": True, "by_epoch": False, "max_iters": n,
                          "val_interval": max(1, n // int(self.cfg.finetune_evals))},
            "checkpoint": {"_delete_": True, "interval": max(1, n // 4), "by_epoch": False, "max_keep_ckpts": 1},
        }, **self.cfg.finetune_options)
        name = f"finetune_{init}{tag}_r{_fmt_ratio(ratio)}_s{seed}"
        metrics = self.run_train(name, self.cfg.finetune_config, options, seed, load_from)
        if self.report_only:
            return metrics
        show = self.root / name / "show"
        if self.cfg.get("visualize") and not (show / "done").exists():  # boxes on cameras and BEV, per val sample
            self._call([self.python, str(REPO / "test.py"), self.cfg.finetune_config,
                        str(self.root / name / "latest.pth"), "--show-dir", str(show), "--out",
                        str(self.root / name / "results.json"), "--cfg-options",
                        f"test_dataloader.dataset.data_root={self.cfg.data_root}"])
            if not self.dry_run:
                (show / "done").write_text("ok\n")
        return metrics


class _RunLock:
    """One process per run: a second study process on the same work dir (another seed, the ablation) waits
    for a run the first one is training instead of training it twice; a lock left by a dead process is taken."""

    def __init__(self, work: Path, name: str, poll_s: float = 10.0):
        self.path, self.name, self.poll_s = work / ".running", name, poll_s

    def __enter__(self) -> _RunLock:
        told = False
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or "0")
                except (OSError, ValueError):
                    pid = 0
                if pid <= 0 or not _alive(pid):
                    self.path.unlink(missing_ok=True)
                    continue
                if not told:
                    print(f"study: {self.name} is being trained by process {pid}; waiting for it", flush=True)
                    told = True
                time.sleep(self.poll_s)
                continue
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _last_val_metrics(work: Path) -> dict:
    rows = []
    for f in sorted(work.glob("*.log.json")):
        rows += [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
    vals = [r for r in rows if r.get("mode") == "val"]
    if not vals:
        raise NsmaeError(f"study: {work} has no validation metrics in its *.log.json (did the run validate?)")
    return {k: v for k, v in vals[-1].items() if isinstance(v, (int, float)) and k not in ("epoch", "step", "iter")}


def _threads() -> int:
    """The torch threads a train.py subprocess gets (OMP_NUM_THREADS, else every core)."""
    try:
        return int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)
    except ValueError:
        return os.cpu_count() or 1


def _val_curve(work: Path, key: str = "mAP") -> list[tuple[int, float]]:
    """[(iteration, validation ``key``)] of a run, [] where it has none."""
    try:
        val = read_log_json(work).get("val", {})
    except DataError:
        return []
    return [(int(s), float(v)) for s, v in (val.get(key) or val.get(f"val/{key}") or [])]


def _final_train_loss(work: Path) -> float | None:
    """Mean summed training loss over the last quarter of the run's logged iterations: how well the run fits its
    labelled frames, beside the val metrics (how well it generalises). Resumed runs count each step once."""
    try:
        loss = read_log_json(work).get("train", {}).get("loss", [])
    except DataError:
        return None
    if not loss:
        return None
    last = loss[-1][0]
    return float(np.mean([v for step, v in loss if step >= 0.75 * last]))


# ------------------------------------------------------------------------------------------ tables
def _mean_std(values: list[float]) -> dict:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "n": len(v)}


def _cell(s: dict, scale: float = 100.0, of: int | None = None) -> str:
    """mean ± std; "(n of N)" where only n of the N seeds have finished (``--report`` on a running study)."""
    if not s["n"]:
        return "-"
    return (f"{s['mean'] * scale:.1f}" + (f" ± {s['std'] * scale:.1f}" if s["n"] > 1 else "")
            + (f" ({s['n']} of {of})" if of and s["n"] < of else ""))


def study_mode(st: Study, ratios: list[float], seeds: list[int], inits: tuple[str, ...] = ("scratch", "nsmae")) -> None:
    cfg = st.cfg
    runs: dict[str, dict] = {}
    pre_metrics: dict[int, dict] = {}
    report = st.reader()
    for seed in seeds:
        # only the inits asked for train (a scratch-only process needs no pre-training); the tables show every
        # finished run
        emb, pre_metrics[seed] = (st if "nsmae" in inits else report).pretrain("nsmae", cfg.pretrain_config, seed)
        for ratio in ratios:
            for init in ("scratch", "nsmae"):
                runs[f"{init}_r{_fmt_ratio(ratio)}_s{seed}"] = (st if init in inits else report).finetune(
                    init, ratio, seed, emb if init == "nsmae" else None)
    if st.dry_run:
        return
    summary = {}
    for ratio in ratios:
        r = _fmt_ratio(ratio)
        summary[r] = {init: {m: _mean_std([runs[f"{init}_r{r}_s{s}"].get(m) for s in seeds])
                             for m in [*cfg.metrics, "train_loss"]}
                      for init in ("scratch", "nsmae")}
    pre = {m: _mean_std([pre_metrics[s].get(m) for s in seeds]) for m in cfg.pretrain_metrics}
    out = {"config": cfg.filename, "ratios": ratios, "seeds": seeds, "finetune_iters": cfg.finetune_iters,
           "runs": runs, "pretrain": {str(s): pre_metrics[s] for s in seeds}, "summary": summary,
           "pretrain_summary": pre}
    atomic_write_json(st.root / "study.json", out, indent=2)
    lines = [f"# Label-efficient study: {Path(cfg.filename).name}", "",
             f"{len(seeds)} seed(s) {seeds}; every fine-tune {cfg.finetune_iters} iterations; metrics x 100, "
             f"mean ± std over seeds.", ""]
    head = "| labels | " + " | ".join(f"{m} scratch | {m} NS-MAE | Δ" for m in cfg.metrics) + " |"
    lines += [head, "|" + " --- |" * (1 + 3 * len(cfg.metrics))]
    for ratio in ratios:
        r = _fmt_ratio(ratio)
        cells = []
        for m in cfg.metrics:
            a, b = summary[r]["scratch"][m], summary[r]["nsmae"][m]
            gain = f"{(b['mean'] - a['mean']) * 100:+.1f}" if a["n"] and b["n"] else "-"
            cells += [_cell(a, of=len(seeds)), _cell(b, of=len(seeds)), gain]
        lines.append(f"| {ratio * 100:g} % | " + " | ".join(cells) + " |")
    lines += ["", "Final training loss (summed loss terms, last quarter of each fine-tune: how well it fits its "
              "labelled frames):", "", "| labels | scratch | NS-MAE |", "| --- | --- | --- |"]
    for ratio in ratios:
        a, b = (summary[_fmt_ratio(ratio)][init]["train_loss"] for init in ("scratch", "nsmae"))
        lines.append(f"| {ratio * 100:g} % | {_cell(a, 1.0, len(seeds))} | {_cell(b, 1.0, len(seeds))} |")
    classes = sorted({k[:-3] for run in runs.values() for k in run if k.endswith("_AP") and k.count("_AP") == 1
                      and not k.startswith("_")})
    if classes:
        lines += ["", "Per-class AP (x 100, mean over the finished seeds), scratch / NS-MAE:", "",
                  "| labels | " + " | ".join(c for c in classes) + " |", "|" + " --- |" * (1 + len(classes))]
        for ratio in ratios:
            r = _fmt_ratio(ratio)
            cells = []
            for c in classes:
                a, b = (_mean_std([runs[f"{init}_r{r}_s{s}"].get(f"{c}_AP") for s in seeds])
                        for init in ("scratch", "nsmae"))
                cells.append(f"{a['mean'] * 100:.1f} / {b['mean'] * 100:.1f}" if a["n"] and b["n"] else "-")
            lines.append(f"| {ratio * 100:g} % | " + " | ".join(cells) + " |")
    lines += ["", "Converged (validation mAP moving less than 1 point over the last fifth of the fine-tune), "
              "runs that did / did not / could not tell:", ""]
    for ratio in ratios:
        r = _fmt_ratio(ratio)
        cells = []
        for init in ("scratch", "nsmae"):
            flags = [converged(runs[f"{init}_r{r}_s{s}"].get("_curve") or []) for s in seeds]
            cells.append(f"{init} {sum(f is True for f in flags)} / {sum(f is False for f in flags)} / "
                         f"{sum(f is None for f in flags)}")
        lines.append(f"- {ratio * 100:g} %: " + ", ".join(cells))
    cost = [run["_cpu_s"] for run in [*runs.values(), *pre_metrics.values()] if run.get("_cpu_s")]
    if cost:
        lines += ["", f"Cost of the finished runs: {sum(cost) / 3600:.2f} CPU-hours ({len(cost)} runs; wall time x "
                  f"the torch threads of each run)."]
    if pre:
        lines += ["", "Pre-training (NS-MAE reconstruction on the val split): "
                  + ", ".join(f"{m} {v['mean']:.3f}" for m, v in pre.items())]
    atomic_write_text(st.root / "study.md", "\n".join(lines) + "\n")
    _plot_curves(st.root / "study.png", ratios, seeds, runs)
    _plot(st.root / "study_ratios.png", ratios, summary, [*cfg.metrics, "train_loss"])
    print("\n".join(lines))
    print(f"\nstudy: study.json, study.md, study.png and study_ratios.png written to {st.root}/")


def _plot_curves(path: Path, ratios: list[float], seeds: list[int], runs: dict) -> None:
    """One panel per label ratio: validation mAP against the fine-tune iteration, scratch and NS-MAE, a thin
    line per seed and a thick one for their mean (where the seeds share evaluation steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nsmae.fileio import atomic_open

    fig, axes = plt.subplots(1, len(ratios), figsize=(4.2 * len(ratios), 3.4), squeeze=False, sharey=True)
    for ax, ratio in zip(axes[0], ratios):
        r = _fmt_ratio(ratio)
        for init, colour, label in (("scratch", "tab:blue", "from scratch"), ("nsmae", "tab:orange", "NS-MAE")):
            curves = [runs[f"{init}_r{r}_s{s}"].get("_curve") or [] for s in seeds]
            for c in curves:
                if c:
                    ax.plot([x for x, _ in c], [y * 100 for _, y in c], color=colour, alpha=0.35, lw=0.8)
            steps = [x for x, _ in curves[0]] if curves and curves[0] else []
            if steps and all([x for x, _ in c] == steps for c in curves):
                ax.plot(steps, [np.mean([c[i][1] for c in curves]) * 100 for i in range(len(steps))],
                        color=colour, lw=2, marker="o", ms=3, label=label)
            elif any(curves):
                ax.plot([], [], color=colour, label=label)
        ax.set_title(f"{ratio * 100:g} % labels")
        ax.set_xlabel("fine-tune iteration")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("val mAP x 100")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)


def _plot(path: Path, ratios: list[float], summary: dict, metrics: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nsmae.fileio import atomic_open

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    xs = [r * 100 for r in ratios]
    for ax, m in zip(axes[0], metrics):
        for init, style in (("scratch", "o--"), ("nsmae", "s-")):
            mean = [summary[_fmt_ratio(r)][init][m]["mean"] for r in ratios]
            std = [summary[_fmt_ratio(r)][init][m]["std"] for r in ratios]
            ax.errorbar(xs, mean, yerr=std, fmt=style, capsize=3, label="from scratch" if init == "scratch"
                        else "NS-MAE pre-trained")
        ax.set_xscale("log")
        ax.set_xlabel("labelled training samples [%]")
        ax.set_title("final training loss" if m == "train_loss" else m)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)


_ROWS = [  # Table 6's rows: (row, pre-train config file name prefix)
    ("A1", "a1_"), ("A2", "a2_"), ("B1", "b1_"), ("B2", "b2_"), ("B3", "b3_"), ("B4", "b4_"), ("default", "default"),
]


def _flags(config: str) -> dict:
    """Masking / colour / D^PER / D^BEV of a pre-train config, read from its model."""
    m = Config.fromfile(config).model
    maskers = {k: v for k, v in (m.get("maskers") or {}).items() if v}
    losses = {k for k, v in (m.get("losses") or {}).items() if v}
    return {"masking": bool(maskers), "color": "color" in losses, "depth_per": "depth_per" in losses,
            "depth_bev": "depth_bev" in losses}


def _same_config(a: str, b: str) -> bool:
    """Whether two config files resolve to the same settings (the ablation's default row is the study's
    pre-training)."""
    da, db = Config.fromfile(a).to_dict(), Config.fromfile(b).to_dict()
    for d in (da, db):
        d.pop("filename", None)
    return da == db


def ablation_mode(st: Study, folder: str, ratio: float, seeds: list[int], only: list[str] | None = None) -> None:
    """``only``: train just these rows (to split the ablation over processes); the table shows every finished row."""
    cfg = st.cfg
    files = sorted(Path(folder).glob("*.py"))
    rows = []
    for row, prefix in _ROWS:
        match = [f for f in files if f.name.startswith(prefix)]
        if match:
            rows.append((row, str(match[0])))
    if not rows:
        raise ConfigError(f"study --ablation: no pre-train configs named a1_*, a2_*, b1_* ... default* in {folder}")
    known = ["baseline"] + [r for r, _ in rows]
    only = None if only is None else {o.lower() for o in only}  # "a1" or "A1"
    unknown = sorted(only - {k.lower() for k in known}) if only else []
    if unknown:
        raise ConfigError(f"study --rows: {unknown} are not rows of the ablation in {folder}; expected some of {known}")
    report = st.reader()
    trainer = lambda row: st if only is None or row.lower() in only else report  # noqa: E731
    results: dict[str, dict] = {"baseline": {}}
    for seed in seeds:
        results["baseline"][seed] = trainer("baseline").finetune("scratch", ratio, seed, None)
        for row, path in rows:
            r = trainer(row)
            if row == "default" and _same_config(path, cfg.pretrain_config):  # the study's own runs
                emb, _ = r.pretrain("nsmae", cfg.pretrain_config, seed)
                results.setdefault(row, {})[seed] = r.finetune("nsmae", ratio, seed, emb)
                continue
            emb, _ = r.pretrain(row, path, seed)
            results.setdefault(row, {})[seed] = r.finetune("nsmae", ratio, seed, emb, tag=f"-{row}")
    if st.dry_run:
        return
    table = {row: {m: _mean_std([results[row][s].get(m) for s in seeds]) for m in [*cfg.metrics, "train_loss"]}
             for row in results}
    flags = {row: _flags(path) for row, path in rows}
    flags["baseline"] = {"masking": False, "color": False, "depth_per": False, "depth_bev": False}
    atomic_write_json(st.root / "ablation.json", {"ratio": ratio, "seeds": seeds, "rows": table, "flags": flags,
                                                  "runs": {r: {str(s): v for s, v in d.items()}
                                                           for r, d in results.items()}}, indent=2)
    tick = lambda b: "✓" if b else ""  # noqa: E731
    lines = [f"# Ablation (Table 6 layout), {ratio * 100:g} % labels, seeds {seeds}, metrics x 100", "",
             "| row | masking | colour | D^PER | D^BEV | " + " | ".join(cfg.metrics) + " | final train loss |",
             "|" + " --- |" * (6 + len(cfg.metrics))]
    for row in ["baseline"] + [r for r, _ in rows]:
        f = flags[row]
        lines.append(f"| {row} | {tick(f['masking'])} | {tick(f['color'])} | {tick(f['depth_per'])} | "
                     f"{tick(f['depth_bev'])} | " + " | ".join(_cell(table[row][m], of=len(seeds)) for m in cfg.metrics)
                     + f" | {_cell(table[row]['train_loss'], 1.0, len(seeds))} |")
    atomic_write_text(st.root / "ablation.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nstudy: ablation.json and ablation.md written to {st.root}/")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="study config (configs/study/*.py)")
    p.add_argument("--ratios", type=float, nargs="+", help="label ratios (default: the config's)")
    p.add_argument("--seeds", type=int, nargs="+", help="seeds (default: the config's)")
    p.add_argument("--ablation", metavar="DIR", help="run the Table 6 ablation over the pre-train configs in DIR")
    p.add_argument("--ratio", type=float, default=0.1, help="label ratio of the ablation")
    p.add_argument("--work-dir", help="override the study's work_dir")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    p.add_argument("--inits", nargs="+", choices=["scratch", "nsmae"], default=["scratch", "nsmae"],
                   help="train only these fine-tunes (to split a study over processes); default both")
    p.add_argument("--rows", nargs="+", metavar="ROW",
                   help="ablation: train only these rows (baseline a1 a2 b1 b2 b3 b4 default), to split it over "
                        "processes; default all")
    p.add_argument("--report", action="store_true",
                   help="write and print the tables of the runs finished so far; train nothing")
    args = p.parse_args(argv)
    try:
        cfg = load_study(args.config)
        if args.work_dir:
            cfg.work_dir = args.work_dir
        ratios = [float(r) for r in (args.ratios or cfg.ratios)]
        bad = [r for r in ratios if not 0 < r <= 1]
        if bad:
            raise ConfigError(f"study: label ratios must be in (0, 1], got {bad}")
        seeds = [int(s) for s in (args.seeds or cfg.seeds)]
        st = Study(cfg, dry_run=args.dry_run, report_only=args.report)
        if not args.dry_run:  # a dry run writes nothing
            Path(cfg.work_dir).mkdir(parents=True, exist_ok=True)
        if not args.report:
            st.ensure_dataset()
        if args.ablation:
            ablation_mode(st, args.ablation, args.ratio, seeds, args.rows)
        elif args.rows:
            raise ConfigError("study: --rows selects rows of the ablation; it needs --ablation DIR")
        else:
            study_mode(st, ratios, seeds, tuple(args.inits))
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: run the same command again to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
