"""Training throughput (samples/s) and peak memory of NS-MAE pre-training and fine-tuning, tiny and paper size,
and what each memory / speed knob does to the paper-size pre-training step.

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
  embedded synthetic dataset (``--data``; by default 16 frames generated in a temporary folder, so an epoch is
  longer than the timed iterations and the loader workers never restart inside them), their configs' batch size
  (2; the pillar CenterPoint 4);
- ``paper``: NS-MAE pre-training of the paper's BEVFusion (Swin-T, 6 x 256 x 704, 0.075 m voxels, 9 sweeps) and
  the fine-tuning of the same detector with TransFusion head, on the real nuScenes keyframe of
  ``../shared/data`` (converted as ``bench_paper_configs.py`` does), batch 1 (the paper: 4 per GPU);
- ``design``: the tiny detectors' fine-tuning step with today's heads beside the previous design (CenterPoint's
  separate branch per output, BEVFusion's resample-then-convolve map head; ``shared_branches`` /
  ``conv_first`` off), each pair in one run: the ratio is what the head redesign saves;
- ``knobs``: the paper-size pre-training step with each knob a user has at that size, one at a time, then all
  together: mixed precision (``amp=dict(enabled=True, dtype='bfloat16')``; ``--amp fp16`` on CUDA adds the
  float16 + grad-scaler row), activation checkpointing of the Swin-T camera backbone
  (``...img_backbone.with_cp=True``), ray sub-sampling of the perspective render
  (``render_heads.per.ray_subsample``: a quarter of each camera's 32 x 88 rays), and gradient accumulation
  (``optim_wrapper.accumulative_counts=2`` at batch 1 beside batch 2: the same effective batch). The ratios to
  the fp32 baseline are printed.

``--amp bf16|fp16`` turns mixed precision on for every case of ``tiny`` and ``paper``; ``--device cuda`` runs on
the GPU (and fails at once without one); ``--device cpu`` hides any GPU from the children.

The fine-tune/pre-train ratio is printed per size: what the NeRF heads cost on top of a detector step.

Run: ``.venv/bin/python benchmarks/bench_training.py [--sizes tiny paper knobs] [--iters 20] [--threads 2]
[--device cpu|cuda] [--amp none|bf16|fp16] [--json FILE]`` (tiny + paper: about 6 minutes on 2 cores, the paper
cases need about 9 GB; knobs: about 8 minutes and 17 GB for its batch-2 row).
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

PAPER_PRETRAIN = "configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py"
BF16 = {"amp": dict(enabled=True, dtype="bfloat16")}
CP = {"model.detector.embedding.img_backbone.with_cp": True}
RAYS = {"model.render_heads.per.ray_subsample": 704}  # a quarter of the 32 x 88 frustum rays of each camera
CASES = {
    "tiny": [
        ("pre-train", "NS-MAE tiny BEVFusion", "configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py", {}),
        ("fine-tune", "tiny BEVFusion (camera + lidar)", "configs/bevfusion/bevfusion-tiny_synthetic.py", {}),
        ("fine-tune", "tiny CenterPoint (pillars)", "configs/centerpoint/centerpoint-pillar-tiny_synthetic.py", {}),
        ("fine-tune", "tiny BEVDet (camera)", "configs/bevdet/bevdet-tiny_synthetic.py", {}),
    ],
    "paper": [
        ("pre-train", "NS-MAE BEVFusion Swin-T 256x704", PAPER_PRETRAIN, {}),
        ("fine-tune", "BEVFusion Swin-T 256x704 9 sweeps",
         "configs/bevfusion/bevfusion-swint_9sweeps-256x704_20e_nuscenes.py", {}),
    ],
    # The tiny detectors' fine-tuning step against the previous design of their heads, side by side: CenterPoint's
    # separate branch per output (7 per task) and BEVFusion's resample-then-convolve map head.
    "design": [
        ("fine-tune", "tiny BEVFusion (camera + lidar)", "configs/bevfusion/bevfusion-tiny_synthetic.py", {}),
        ("previous", "tiny BEVFusion (camera + lidar)", "configs/bevfusion/bevfusion-tiny_synthetic.py",
         {"model.heads.object.shared_branches": False, "model.heads.map.conv_first": False}),
        ("fine-tune", "tiny CenterPoint (pillars)", "configs/centerpoint/centerpoint-pillar-tiny_synthetic.py", {}),
        ("previous", "tiny CenterPoint (pillars)", "configs/centerpoint/centerpoint-pillar-tiny_synthetic.py",
         {"model.heads.object.shared_branches": False}),
        ("fine-tune", "tiny BEVDet (camera)", "configs/bevdet/bevdet-tiny_synthetic.py", {}),
        ("previous", "tiny BEVDet (camera)", "configs/bevdet/bevdet-tiny_synthetic.py",
         {"model.heads.object.shared_branches": False}),
    ],
    # The paper-size pre-training step, one knob at a time (the first row is the baseline of the ratios).
    "knobs": [
        ("baseline", "fp32, batch 1", PAPER_PRETRAIN, {}),
        ("knob", "bf16 autocast", PAPER_PRETRAIN, BF16),
        ("knob", "activation checkpointing (Swin-T blocks)", PAPER_PRETRAIN, CP),
        ("knob", "704 of 2816 rays per camera", PAPER_PRETRAIN, RAYS),
        ("knob", "bf16 + checkpointing + 704 rays", PAPER_PRETRAIN, {**BF16, **CP, **RAYS}),
        ("knob", "checkpointing + 704 rays", PAPER_PRETRAIN, {**CP, **RAYS}),
        ("knob", "batch 1, accumulate 2 (effective batch 2)", PAPER_PRETRAIN,
         {"optim_wrapper.accumulative_counts": 2}),
        ("knob", "batch 2", PAPER_PRETRAIN, {"train_dataloader.batch_size": 2}),
    ],
}
FP16_KNOB = ("knob", "fp16 autocast + grad scaler (CUDA)", PAPER_PRETRAIN,
             {"amp": dict(enabled=True, dtype="float16")})
AMP = {"none": {}, "bf16": BF16, "fp16": {"amp": dict(enabled=True, dtype="float16")}}


def _ensure_tiny_data(root: Path) -> None:
    if (root / "infos_train.json").is_file():
        return
    print(f"generating the synthetic dataset in {root}", flush=True)
    subprocess.run([sys.executable, str(REPO / "data_tools" / "create_synthetic.py"), "--out", str(root),
                    "--scenes", "2", "--frames-per-scene", "8", "--sweeps", "0", "--seed", "0"],
                   check=True, cwd=REPO, stdout=subprocess.DEVNULL)


def child(spec: dict) -> dict:
    import torch

    from nsmae import register_all_modules
    from nsmae.config import Config
    from nsmae.registry import HOOKS
    from nsmae.runner import Runner
    from nsmae.runner.hooks import Hook

    torch.set_num_threads(spec["threads"])
    if spec["device"] == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_training: --device cuda, but torch sees no CUDA device "
                         f"(torch {torch.__version__}, built for CUDA {torch.version.cuda})")
    register_all_modules()
    stamps: list[float] = []

    @HOOKS.register_module(name="_BenchIterTimer", force=True)
    class _BenchIterTimer(Hook):
        priority = 100

        def before_run(self, runner) -> None:
            stamps.append(time.perf_counter())

        def after_train_iter(self, runner, batch_idx, batch, outputs) -> None:
            if runner.device.type == "cuda":
                torch.cuda.synchronize()
            stamps.append(time.perf_counter())

    cfg = Config.fromfile(str(REPO / spec["config"]))
    warmup, iters, size = spec["warmup"], spec["iters"], spec["size"]
    n = warmup + iters
    with tempfile.TemporaryDirectory() as tmp:
        if size in ("paper", "knobs"):
            from bench_paper_configs import real_frames

            root, ann = real_frames(Path(tmp))[cfg.train_dataloader.dataset.data_root]
            if size == "knobs":  # the keyframe twice (two tokens): batch 2, or two accumulated batches of 1, a step
                from nsmae.datasets import write_infos
                from nsmae.datasets.infos import load_infos

                infos = load_infos(ann)
                twin = json.loads(json.dumps(infos["data_list"][0]))
                twin["token"], twin["sample_idx"] = twin["token"] + "_twin", len(infos["data_list"])
                infos["data_list"].append(twin)
                write_infos(ann, infos)
            cfg.merge_from_dict({"train_dataloader.batch_size": 1, "train_dataloader.num_workers": 0})
            for split in ("train_dataloader", "val_dataloader"):  # val is built by the runner, never run here
                if cfg.get(split):
                    cfg.merge_from_dict({f"{split}.dataset.data_root": str(root),
                                         f"{split}.dataset.ann_file": str(ann)})
        else:
            for split in ("train_dataloader", "val_dataloader"):
                if cfg.get(split):
                    cfg.merge_from_dict({f"{split}.dataset.data_root": spec["data"]})
        overrides = dict(spec["overrides"])
        if "amp" in overrides:
            cfg["amp"] = overrides.pop("amp")
        cfg.merge_from_dict(overrides, allow_new_keys=True)  # with_cp, ray_subsample: arguments not in the config
        accum = int((cfg.get("optim_wrapper") or {}).get("accumulative_counts", 1))
        n *= accum  # whole optimiser steps: an accumulated step is `accum` loader iterations
        cfg.merge_from_dict({
            "train_cfg": dict(_delete_=True, by_epoch=False, max_iters=n, val_interval=10 * n),
            "checkpoint": dict(_delete_=True, interval=10 * n, by_epoch=False, max_keep_ckpts=1),
            "custom_hooks": [dict(type="_BenchIterTimer")], "log_config": dict(interval=max(1, n // 2)),
        })
        cfg.merge_from_dict({"work_dir": str(Path(tmp) / "work")}, allow_new_keys=True)
        cfg.pop("early_stopping", None)
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        runner = Runner(cfg)
        runner.train()
        for key, value in overrides.items():  # new keys were allowed: check that each knob reached its module
            attr = key.rsplit(".", 1)[-1]
            if attr in ("with_cp", "ray_subsample", "shared_branches", "conv_first") and not any(
                    getattr(m, attr, None) == value for m in runner.model.modules()):
                raise SystemExit(f"bench_training: {key}={value!r} reached no module of the model")
        batch = int(cfg.train_dataloader.batch_size)
        device = str(getattr(runner, "device", "cpu"))
        gpu_gb = (torch.cuda.max_memory_allocated() / 2**30) if torch.cuda.is_available() else None
        params = sum(p.numel() for p in runner.model.parameters()) / 1e6 if hasattr(runner, "model") else None
    t = stamps[1 + warmup * accum:]  # stamps[0]: before_run; stamps[k]: end of iteration k
    dt = (t[-1] - stamps[warmup * accum]) if len(t) else float("nan")
    samples = batch * len(t)
    return {"batch": batch, "accumulate": accum, "iters": len(t), "s_per_iter": dt / max(1, len(t)),
            "s_per_step": dt / max(1, len(t) // accum), "samples_per_s": samples / dt,
            "peak_rss_gb": _peak_rss_gb(), "gpu_peak_gb": gpu_gb, "device": device, "params_m": params,
            "overrides": spec["overrides"], "threads": int(spec["threads"])}


def _device_name(device: str) -> str:
    import torch

    if device == "cuda" and torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda})"
    return "cpu"


def main(argv=None) -> int:
    from bench_paper_configs import _machine

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", choices=list(CASES), default=["tiny", "paper"])
    p.add_argument("--iters", type=int, default=None, help="timed steps (default: tiny 20, paper and knobs 2)")
    p.add_argument("--warmup", type=int, default=None, help="untimed first steps (default: tiny 3, paper 1)")
    p.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--amp", choices=list(AMP), default="none",
                   help="mixed precision for every tiny and paper case (knobs has its own rows)")
    p.add_argument("--data", default=None, help="synthetic dataset root for the tiny cases (default: 16 frames "
                   "generated in a temporary folder; generated there when missing)")
    p.add_argument("--json", help="also write the rows to this JSON file")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(child(json.loads(args.child))), flush=True)
        return 0
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        print(f"bench_training: --device cuda, but torch sees no CUDA device (torch {torch.__version__}, built for "
              f"CUDA {torch.version.cuda})", flush=True)
        return 2
    if args.amp == "fp16" and args.device != "cuda":
        print("bench_training: --amp fp16 needs --device cuda (float16 autocast with a grad scaler); use bf16 on "
              "the CPU", flush=True)
        return 2
    from bench_paper_configs import NUSC

    if {"paper", "knobs"} & set(args.sizes) and not NUSC.is_dir():
        print(f"bench_training: {NUSC} is not available: the paper-size cases are skipped", flush=True)
        args.sizes = [s for s in args.sizes if s not in ("paper", "knobs")]
    tmp = tempfile.TemporaryDirectory(prefix="bench_training_")
    data = Path(args.data).resolve() if args.data else Path(tmp.name) / "synthetic"
    if {"tiny", "design"} & set(args.sizes):
        _ensure_tiny_data(data)
    print(f"# training throughput; machine: {_machine(args.threads)}; device {_device_name(args.device)}; "
          f"amp {args.amp}", flush=True)
    env = dict(os.environ, PYTHONPATH=str(REPO / "plugin") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if args.device == "cpu":
        env["CUDA_VISIBLE_DEVICES"] = ""
    rows, expected = [], 0
    for size in args.sizes:
        iters = args.iters or (20 if size in ("tiny", "design") else 2)
        warmup = args.warmup if args.warmup is not None else (3 if size in ("tiny", "design") else 1)
        cases = list(CASES[size]) + ([FP16_KNOB] if size == "knobs" and args.device == "cuda" else [])
        if size == "knobs" and args.device == "cpu" and not _cpu_has_bf16():
            # Emulated bf16 (no AVX512-BF16 / AMX): the tiny pre-training step was 20x slower than float32 on this
            # project's AVX2 VM, a paper-size step did not finish one iteration in 20 minutes.
            print(f"knobs: the bf16 rows are skipped: this CPU ({torch.backends.cpu.get_cpu_capability()}) has no "
                  f"bfloat16 instructions, so autocast emulates them", flush=True)
            cases = [c for c in cases if "amp" not in c[3]]
        for kind, name, config, overrides in cases:
            expected += 1
            if size != "knobs":
                overrides = {**AMP[args.amp], **overrides}
            spec = dict(config=config, size=size, data=str(data), warmup=warmup, iters=iters, threads=args.threads,
                        device=args.device, overrides=overrides)
            r = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True,
                               text=True, env=env, cwd=REPO)
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if r.returncode != 0 or not line:
                print(f"{size} {name} ({config}): FAILED (exit {r.returncode})\n{r.stderr[-3000:]}", flush=True)
                continue
            res = dict(json.loads(line[-1][len("RESULT "):]), size=size, kind=kind, name=name, config=config,
                       amp=args.amp if size != "knobs" else None)
            rows.append(res)
            gpu = "" if res["gpu_peak_gb"] is None else f", peak GPU {res['gpu_peak_gb']:.1f} GB"
            print(f"{size} {kind} {name}: {res['samples_per_s']:.3g} samples/s ({res['s_per_step']:.2f} s/step at "
                  f"batch {res['batch']} x {res['accumulate']}), peak RSS {res['peak_rss_gb']:.1f} GB{gpu}",
                  flush=True)
            if args.json:  # after every case, so an interrupted run keeps what finished
                _write_json(Path(args.json), rows)
    lines = ["", "| size | job | model | device | params (M) | batch | s / step | samples / s | peak RSS (GB) | "
             "peak GPU (GB) |", "|" + " --- |" * 10]
    if not any(r["size"] not in ("knobs", "design") for r in rows):
        lines = []
    for r in (r for r in rows if r["size"] not in ("knobs", "design")):
        gpu = "-" if r["gpu_peak_gb"] is None else f"{r['gpu_peak_gb']:.1f}"
        lines.append(f"| {r['size']} | {r['kind']} | {r['name']} | {r['device']} | {r['params_m']:.2f} | "
                     f"{r['batch']} | {r['s_per_step']:.2f} | {r['samples_per_s']:.3g} | {r['peak_rss_gb']:.1f} | "
                     f"{gpu} |")
    for size in args.sizes:
        pre = [r for r in rows if r["size"] == size and r["kind"] == "pre-train"]
        ft = [r for r in rows if r["size"] == size and r["kind"] == "fine-tune"]
        if pre and ft:  # the first fine-tune row is the same detector as the pre-training
            lines.append(f"\n{size}: pre-training step / fine-tuning step of the same detector = "
                         f"{pre[0]['s_per_iter'] / ft[0]['s_per_iter']:.2f} "
                         f"(per iteration; batches {pre[0]['batch']} / {ft[0]['batch']})")
    design = [r for r in rows if r["size"] == "design"]
    if design:
        lines += ["", "Tiny fine-tuning step, today's heads against the previous design (separate CenterPoint "
                  "branches, BEVFusion's resample-then-convolve map head), same data and batch:", "",
                  "| detector | batch | s / step (previous) | s / step (now) | samples / s (now) | previous / now |",
                  "|" + " --- |" * 6]
        for r in (r for r in design if r["kind"] == "fine-tune"):
            prev = next((q for q in design if q["kind"] == "previous" and q["name"] == r["name"]), None)
            if prev:
                lines.append(f"| {r['name']} | {r['batch']} | {prev['s_per_step']:.2f} | {r['s_per_step']:.2f} | "
                             f"{r['samples_per_s']:.3g} | {prev['s_per_step'] / r['s_per_step']:.2f}x |")
    knobs = [r for r in rows if r["size"] == "knobs"]
    base = next((r for r in knobs if r["kind"] == "baseline"), None)
    if knobs:
        mem = "peak GPU (GB)" if base and base["gpu_peak_gb"] is not None else "peak RSS (GB)"
        lines += ["", "Paper-size NS-MAE pre-training step (BEVFusion Swin-T, 6 x 256 x 704, 9 sweeps), one knob at "
                  "a time:", "", f"| knob | batch x accumulate | s / step | samples / s | {mem} | "
                  "time / sample vs fp32 | memory vs fp32 |", "|" + " --- |" * 7]
        for r in knobs:
            m = r["gpu_peak_gb"] if r["gpu_peak_gb"] is not None else r["peak_rss_gb"]
            ratio_t = ratio_m = "-"
            if base:
                bm = base["gpu_peak_gb"] if base["gpu_peak_gb"] is not None else base["peak_rss_gb"]
                ratio_t = f"{base['samples_per_s'] / r['samples_per_s']:.2f}x"
                ratio_m = f"{m / bm:.2f}x"
            lines.append(f"| {r['name']} | {r['batch']} x {r['accumulate']} | {r['s_per_step']:.2f} | "
                         f"{r['samples_per_s']:.3g} | {m:.1f} | {ratio_t} | {ratio_m} |")
    print("\n".join(lines))
    if args.json:
        _write_json(Path(args.json), rows)
    tmp.cleanup()
    return 0 if len(rows) == expected else 1


def _cpu_has_bf16() -> bool:
    from nsmae.runner.runner import _cpu_has_bf16 as has

    return has()


def _write_json(path: Path, rows: list) -> None:
    from nsmae.fileio import atomic_write_json

    atomic_write_json(path, rows, indent=2)


if __name__ == "__main__":
    sys.exit(main())
