"""Command-line entry points: ``train.py`` / ``nsmae-train`` and ``test.py`` / ``nsmae-test``.

Errors caused by the user's input (:class:`~nsmae.errors.NsmaeError`) are
printed as one paragraph, without a traceback, and exit with status 2; set
``NSMAE_DEBUG=1`` to see the traceback too.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from pathlib import Path

import torch

from nsmae.config import Config, parse_cfg_options
from nsmae.errors import NsmaeError
from nsmae.runner.dist import destroy_dist
from nsmae.runner.runner import Runner


def _running_tasks() -> int:
    """Runnable tasks on the machine now (``/proc/loadavg``'s 4th field, the median of 5 reads 20 ms apart), this
    process included; -1 where it cannot be read."""
    counts = []
    for i in range(5):
        try:
            counts.append(int(Path("/proc/loadavg").read_text().split()[3].split("/")[0]))
        except (OSError, ValueError, IndexError):
            return -1
        if i < 4:
            time.sleep(0.02)
    return sorted(counts)[2]


def auto_threads() -> int:
    """The CPU threads a training or test process should use when ``--threads`` is not given.

    ``OMP_NUM_THREADS`` when it is set (the user's choice; torchrun sets it to 1 for several processes a node).
    Otherwise the cores of this process's affinity mask not taken by other running tasks, shared among the
    node's ranks (``LOCAL_WORLD_SIZE``), at least 1. Why: an OpenMP thread that waits for a core at every
    barrier slows its whole parallel region to its pace, so on a small machine a 2-thread step beside one other
    busy process is several times slower than a 1-thread step (``benchmarks/bench_threads.py`` measures it).
    """
    env = os.environ.get("OMP_NUM_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    ranks = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))
    return threads_for(cores, _running_tasks(), ranks)


def threads_for(cores: int, running: int, ranks: int = 1) -> int:
    """Threads per process for ``ranks`` processes on ``cores`` cores with ``running`` runnable tasks counted
    (these processes among them; -1: unknown, taken as none besides them)."""
    others = max(0, running - ranks) if running > 0 else 0
    return max(1, (cores - others) // ranks)


def _threads(value: str) -> int | str:
    if value == "auto":
        return value
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--threads takes 'auto' or an integer >= 1, got {value!r}")
    return n


def _set_threads(threads: int | str) -> None:
    torch.set_num_threads(auto_threads() if threads == "auto" else int(threads))


def _common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_threads, default="auto", metavar="N|auto",
                   help="CPU threads per process (torch.set_num_threads). 'auto' (default): OMP_NUM_THREADS when "
                        "set, else the cores not busy with other processes, shared among the node's ranks")
    p.add_argument("--cfg-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override config entries: model.backbone.depth=50 train_cfg.max_epochs=2 "
                        "model.heads[0].weight=2.0 (values are Python literals; unknown keys and type "
                        "changes are errors)")
    p.add_argument("--allow-new-keys", action="store_true",
                   help="let --cfg-options add keys the config does not have")
    p.add_argument("--launcher", choices=["none", "pytorch"], default="none",
                   help="'pytorch' under torchrun for DDP (gloo on CPU, nccl on CUDA)")


def _load_cfg(args):
    cfg = Config.fromfile(args.config)
    if args.cfg_options:
        cfg.merge_from_dict(parse_cfg_options(args.cfg_options), allow_new_keys=args.allow_new_keys)
    return cfg


def _run(fn, argv) -> int:
    try:
        fn(argv)
        return 0
    except NsmaeError as e:
        rank = os.environ.get("RANK")
        prefix = f"[rank {rank}] " if rank not in (None, "0") else ""
        print(f"{prefix}error: {e}", file=sys.stderr)
        if os.environ.get("NSMAE_DEBUG"):
            traceback.print_exc()
        elif e.__cause__ is not None:
            print("(set NSMAE_DEBUG=1 for the full traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        destroy_dist()


def _train(argv) -> None:
    p = argparse.ArgumentParser(prog="train.py", description="Train (or pre-train) a model from a config file.")
    p.add_argument("config", help="config file (.py)")
    p.add_argument("--work-dir", help="where logs and checkpoints go (default: work_dirs/<config name>)")
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="resume from CKPT, or with no value from the work dir's latest checkpoint")
    p.add_argument("--load-from", metavar="CKPT", help="initialise weights from CKPT (sets load_from)")
    p.add_argument("--seed", type=int, help="random seed (sets randomness.seed)")
    p.add_argument("--deterministic", action="store_true",
                   help="deterministic algorithms (sets randomness.deterministic)")
    _common_args(p)
    args = p.parse_args(argv)
    _set_threads(args.threads)

    cfg = _load_cfg(args)
    if args.work_dir:
        cfg.work_dir = args.work_dir
    elif not cfg.get("work_dir"):
        cfg.work_dir = str(Path("work_dirs") / Path(args.config).stem)
    if args.load_from:
        cfg.load_from = args.load_from
    randomness = dict(cfg.get("randomness") or {})
    if args.seed is not None:
        randomness["seed"] = args.seed
    if args.deterministic:
        randomness["deterministic"] = True
    cfg.randomness = randomness
    resume = args.resume
    if resume is None and cfg.get("resume"):
        resume = cfg.resume if isinstance(cfg.resume, str) else "auto"
    Runner(cfg, launcher=args.launcher).train(resume=resume)


def _test(argv) -> None:
    p = argparse.ArgumentParser(prog="test.py", description="Evaluate a checkpoint on the config's test/val split.")
    p.add_argument("config", help="config file (.py)")
    p.add_argument("checkpoint", help="checkpoint (.pth) to evaluate")
    p.add_argument("--out", help="write metrics and predictions to this JSON file (plus, beside it, the nuScenes "
                                 "submission <stem>_nusc.json and/or KITTI labels <stem>_kitti/)")
    p.add_argument("--show-dir", help="write one PNG per sample with predicted and GT boxes on cameras and BEV")
    p.add_argument("--show-score-thr", type=float, default=0.3, help="score threshold of the drawn predictions "
                                                                      "(and of those written to --out-mcap)")
    p.add_argument("--out-mcap", help="write the predictions as boxes to this MCAP (foxglove.SceneUpdate and ROS 2 "
                                      "MarkerArray; for an info dataset beside its sensor topics and ground truth)")
    _common_args(p)
    args = p.parse_args(argv)
    _set_threads(args.threads)

    cfg = _load_cfg(args)
    Runner(cfg, launcher=args.launcher).test(args.checkpoint, out=args.out, show_dir=args.show_dir,
                                             show_score_thr=args.show_score_thr, out_mcap=args.out_mcap)


def train_main(argv: list[str] | None = None) -> None:
    sys.exit(_run(_train, sys.argv[1:] if argv is None else argv))


def test_main(argv: list[str] | None = None) -> None:
    sys.exit(_run(_test, sys.argv[1:] if argv is None else argv))
