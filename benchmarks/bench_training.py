"""Training throughput (samples/s) and peak memory of NS-MAE pre-training and fine-tuning, tiny and paper size.

Every case is the real training loop: ``nsmae.runner.Runner.train`` on the config (its data pipeline and
dataloader workers, ``model.loss``, backward, gradient clipping, the optimiser and scheduler step, the logger),
with validation and checkpoints moved past the end. A hook records the wall time at the end of every
iteration; after ``--warmup`` iterations, samples/s = batch size x timed iterations / their wall time (data
loading included: it is part of what a user waits for). Each case runs in its own process so that its peak
resident set size (``ru_maxrss``, the main process: dataloader workers not counted) is its own; on CUDA the peak
allocated GPU memory is reported too.

Cases (side by side in one run, same machine):

- ``tiny``: NS-MAE pre-training of the tiny BEVFusion (``nsmae_bevfusion-tiny_pretrain_synthetic.py``) and the
  fine-tuning of the tiny detectors (BEVFusion camera + lidar, CenterPoint pillars, BEVDet camera-only) on the
  embedded synthetic dataset (``--data``, default ``data/synthetic_bench``, 12 frames generated when missing),
  their configs' batch size (2; the pillar CenterPoint 4);
- ``paper``: NS-MAE pre-training of the paper's BEVFusion (Swin-T, 6 x 256 x 704, 0.075 m voxels, 9 sweeps) and
  the fine-tuning of the same detector with TransFusion head, on the real nuScenes keyframe of
  ``../shared/data`` (converted as ``bench_paper_configs.py`` does), batch 1 (the paper: 4 per GPU).

The fine-tune/pre-train ratio is printed per size: what the NeRF heads cost on top of a detector step.

Run: ``.venv/bin/python benchmarks/bench_training.py [--sizes tiny paper] [--iters 20] [--threads 2]``
(about 6 minutes on 2 cores; the paper cases need about 9 GB).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_encoder import _peak_rss_gb  # noqa: E402

CASES = {
    "tiny": [
        ("pre-train", "NS-MAE tiny BEVFusion", "configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py"),
        ("fine-tune", "tiny BEVFusion (camera + lidar)", "configs/bevfusion/bevfusion-tiny_synthetic.py"),
        ("fine-tune", "tiny CenterPoint (pillars)", "configs/centerpoint/centerpoint-pillar-tiny_synthetic.py"),
        ("fine-tune", "tiny BEVDet (camera)", "configs/bevdet/bevdet-tiny_synthetic.py"),
    ],
    "paper": [
        ("pre-train", "NS-MAE BEVFusion Swin-T 256x704", "configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py"),
        ("fine-tune", "BEVFusion Swin-T 256x704 9 sweeps",
         "configs/bevfusion/bevfusion-swint_9sweeps-256x704_20e_nuscenes.py"),
    ],
}


def _ensure_tiny_data(root: Path) -> None:
    if (root / "infos_train.json").is_file():
        return
    print(f"generating the synthetic dataset in {root}", flush=True)
    subprocess.run([sys.executable, str(REPO / "data_tools" / "create_synthetic.py"), "--out", str(root),
                    "--scenes", "2", "--frames-per-scene", "6", "--sweeps", "0", "--seed", "0"],
                   check=True, cwd=REPO)


def child(config: str, size: str, data: str, warmup: int, iters: int, threads: int) -> dict:
    import torch

    from nsmae import register_all_modules
    from nsmae.config import Config
    from nsmae.registry import HOOKS
    from nsmae.runner import Runner
    from nsmae.runner.hooks import Hook

    torch.set_num_threads(threads)
    register_all_modules()
    stamps: list[float] = []

    @HOOKS.register_module(name="_BenchIterTimer", force=True)
    class _BenchIterTimer(Hook):
        priority = 100

        def before_run(self, runner) -> None:
            stamps.append(time.perf_counter())

        def after_train_iter(self, runner, batch_idx, batch, outputs) -> None:
            stamps.append(time.perf_counter())

    cfg = Config.fromfile(str(REPO / config))
    n = warmup + iters
    with tempfile.TemporaryDirectory() as tmp:
        if size == "paper":
            from bench_paper_configs import real_frames

            root, ann = real_frames(Path(tmp))[cfg.train_dataloader.dataset.data_root]
            cfg.merge_from_dict({"train_dataloader.batch_size": 1, "train_dataloader.num_workers": 0})
            for split in ("train_dataloader", "val_dataloader"):  # val is built by the runner, never run here
                if cfg.get(split):
                    cfg.merge_from_dict({f"{split}.dataset.data_root": str(root),
                                         f"{split}.dataset.ann_file": str(ann)})
        else:
            for split in ("train_dataloader", "val_dataloader"):
                if cfg.get(split):
                    cfg.merge_from_dict({f"{split}.dataset.data_root": data})
        cfg.merge_from_dict({
            "train_cfg": dict(_delete_=True, by_epoch=False, max_iters=n, val_interval=10 * n),
            "checkpoint": dict(_delete_=True, interval=10 * n, by_epoch=False, max_keep_ckpts=1),
            "custom_hooks": [dict(type="_BenchIterTimer")], "log_config": dict(interval=max(1, n // 2)),
        })
        cfg.merge_from_dict({"work_dir": str(Path(tmp) / "work")}, allow_new_keys=True)
        cfg.pop("early_stopping", None)
        runner = Runner(cfg)
        runner.train()
        batch = int(cfg.train_dataloader.batch_size)
        device = str(getattr(runner, "device", "cpu"))
        gpu_gb = (torch.cuda.max_memory_allocated() / 2**30) if torch.cuda.is_available() else None
        params = sum(p.numel() for p in runner.model.parameters()) / 1e6 if hasattr(runner, "model") else None
    t = stamps[1 + warmup:]  # stamps[0]: before_run; stamps[k]: end of iteration k
    dt = (t[-1] - stamps[warmup]) if len(t) else float("nan")
    return {"batch": batch, "iters": len(t), "s_per_iter": dt / max(1, len(t)),
            "samples_per_s": batch * len(t) / dt, "peak_rss_gb": _peak_rss_gb(), "gpu_peak_gb": gpu_gb,
            "device": device, "params_m": params}


def main(argv=None) -> int:
    from bench_paper_configs import _machine

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", choices=list(CASES), default=list(CASES))
    p.add_argument("--iters", type=int, default=None, help="timed iterations (default: tiny 20, paper 2)")
    p.add_argument("--warmup", type=int, default=None, help="untimed first iterations (default: tiny 3, paper 1)")
    p.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--data", default="data/synthetic_bench", help="synthetic dataset root for the tiny cases "
                   "(generated there when missing: 2 scenes x 6 frames)")
    p.add_argument("--json", help="also write the rows to this JSON file")
    p.add_argument("--child", nargs=6, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        config, size, data, warmup, iters, threads = args.child
        print("RESULT " + json.dumps(child(config, size, data, int(warmup), int(iters), int(threads))), flush=True)
        return 0
    from bench_paper_configs import NUSC

    if "paper" in args.sizes and not NUSC.is_dir():
        print(f"bench_training: {NUSC} is not available: the paper-size cases are skipped", flush=True)
        args.sizes = [s for s in args.sizes if s != "paper"]
    if "tiny" in args.sizes:
        _ensure_tiny_data(REPO / args.data)
    print(f"# training throughput; machine: {_machine(args.threads)}", flush=True)
    env = dict(os.environ, PYTHONPATH=str(REPO / "plugin") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    rows = []
    for size in args.sizes:
        iters = args.iters or (20 if size == "tiny" else 2)
        warmup = args.warmup if args.warmup is not None else (3 if size == "tiny" else 1)
        for kind, name, config in CASES[size]:
            cmd = [sys.executable, __file__, "--child", config, size, args.data, str(warmup), str(iters),
                   str(args.threads)]
            r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if r.returncode != 0 or not line:
                print(f"{config}: FAILED (exit {r.returncode})\n{r.stderr[-3000:]}", flush=True)
                continue
            res = dict(json.loads(line[-1][len("RESULT "):]), size=size, kind=kind, name=name, config=config)
            rows.append(res)
            print(f"{size} {kind} {name}: {res['samples_per_s']:.3g} samples/s ({res['s_per_iter']:.2f} s/iter at "
                  f"batch {res['batch']}), peak RSS {res['peak_rss_gb']:.1f} GB", flush=True)
    lines = ["", "| size | job | model | device | params (M) | batch | s / iter | samples / s | peak RSS (GB) | "
             "peak GPU (GB) |", "|" + " --- |" * 10]
    for r in rows:
        gpu = "-" if r["gpu_peak_gb"] is None else f"{r['gpu_peak_gb']:.1f}"
        lines.append(f"| {r['size']} | {r['kind']} | {r['name']} | {r['device']} | {r['params_m']:.2f} | "
                     f"{r['batch']} | {r['s_per_iter']:.2f} | {r['samples_per_s']:.3g} | {r['peak_rss_gb']:.1f} | "
                     f"{gpu} |")
    for size in args.sizes:
        pre = [r for r in rows if r["size"] == size and r["kind"] == "pre-train"]
        ft = [r for r in rows if r["size"] == size and r["kind"] == "fine-tune"]
        if pre and ft:  # the first fine-tune row is the same detector as the pre-training
            lines.append(f"\n{size}: pre-training step / fine-tuning step of the same detector = "
                         f"{pre[0]['s_per_iter'] / ft[0]['s_per_iter']:.2f} "
                         f"(per iteration; batches {pre[0]['batch']} / {ft[0]['batch']})")
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if len(rows) == sum(len(CASES[s]) for s in args.sizes) else 1


if __name__ == "__main__":
    sys.exit(main())
