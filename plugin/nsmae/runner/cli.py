"""Command-line entry points: ``train.py`` / ``nsmae-train`` and ``test.py`` / ``nsmae-test``.

Errors caused by the user's input (:class:`~nsmae.errors.NsmaeError`) are
printed as one paragraph, without a traceback, and exit with status 2; set
``NSMAE_DEBUG=1`` to see the traceback too.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

from nsmae.config import Config, parse_cfg_options
from nsmae.errors import NsmaeError
from nsmae.runner.dist import destroy_dist
from nsmae.runner.runner import Runner


def _common_args(p: argparse.ArgumentParser) -> None:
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

    cfg = _load_cfg(args)
    Runner(cfg, launcher=args.launcher).test(args.checkpoint, out=args.out, show_dir=args.show_dir,
                                             show_score_thr=args.show_score_thr, out_mcap=args.out_mcap)


def train_main(argv: list[str] | None = None) -> None:
    sys.exit(_run(_train, sys.argv[1:] if argv is None else argv))


def test_main(argv: list[str] | None = None) -> None:
    sys.exit(_run(_test, sys.argv[1:] if argv is None else argv))
