"""Detectors: the paper-size BEVFusion forward + backward on the real nuScenes keyframe, and mAP / NDS of the
tiny detectors after a fixed number of training iterations on the synthetic data.

``paper``: ``configs/_base_/models/bevfusion_paper.py``'s whole detector (Swin-T on six 256 x 704 cameras,
LSS, 0.075 m voxels, ConvFuser, SECOND + SECONDFPN decoder, TransFusionHead with 200 queries and the BEV map
head on [-50, 50] m at 0.5 m) on the keyframe of ``../shared/data/mmdet3d_demo_nuscenes_sample`` through our
test-time pipeline (``bench_embedding.load_keyframe``), with the keyframe's 68 real GT boxes. The shared data
has no nuScenes map expansion, so the map head's loss is computed against an all-zero target: its time and
memory are real, its loss value means nothing (said in the output). A step is ``model.loss(batch)``, the sum
of the ``loss*`` terms, ``backward()``; forward and backward are timed separately, the minimum over the steps
is reported. Memory: the peak resident set size (``ru_maxrss``).

``tiny``: each tiny detector config (CenterPoint lidar-only, BEVDet camera-only, BEVFusion camera + lidar)
trained from scratch for ``--iters`` iterations (the config's optimiser, a one-cycle schedule over those
iterations) on ``--data`` (default ``data/synthetic_det``, made by ``data_tools/create_synthetic.py --out
data/synthetic_det --scenes 30 --frames-per-scene 10 --sweeps 0 --seed 1``), then evaluated on its val split
with the configs' metrics: mAP and NDS (nuScenes definition, class ranges capped at the tiny grid's 32 m) and,
for BEVFusion, the map mIoU. Seconds per iteration are reported with the machine.

Run: ``.venv/bin/python benchmarks/bench_detectors.py paper [--steps 2]`` (about 10 GB) and
``.venv/bin/python benchmarks/bench_detectors.py tiny [--iters 300]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_encoder import _peak_rss_gb, _rss_gb  # noqa: E402
from bench_embedding import load_keyframe  # noqa: E402

TINY = {
    "CenterPoint (lidar)": "configs/centerpoint/centerpoint-tiny_synthetic.py",
    "BEVDet (camera)": "configs/bevdet/bevdet-tiny_synthetic.py",
    "BEVFusion (camera + lidar)": "configs/bevfusion/bevfusion-tiny_synthetic.py",
}


def _machine() -> str:
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
            f"{torch.get_num_threads()} threads")


def paper(steps: int) -> None:
    from nsmae import register_all_modules
    from nsmae.apis import build_model
    from nsmae.config import Config
    from nsmae.structures import Geometry

    register_all_modules()
    cfg = Config.fromfile(str(REPO / "configs" / "_base_" / "models" / "bevfusion_paper.py"))
    batch = load_keyframe(cfg)
    ny, nx = Geometry.build(cfg.geometry).map_shape  # the map head's grid: [-50, 50] m at 0.5 m
    batch["gt_masks_bev"] = torch.zeros(1, 6, ny, nx)  # no map expansion in the shared data: timing only
    torch.manual_seed(0)
    model = build_model(cfg).train()
    n_params = {k: sum(p.numel() for p in getattr(model, k).parameters()) / 1e6 for k in ("embedding", "decoder",
                                                                                          "heads")}
    rss_built = _rss_gb()
    print(f"paper-size BEVFusion: parameters (M) {', '.join(f'{k} {v:.2f}' for k, v in n_params.items())}; "
          f"{len(batch['gt_bboxes_3d'][0])} GT boxes, {len(batch['voxels'])} voxels, images "
          f"{tuple(batch['img'].shape)}; machine: {_machine()}")
    fwd, bwd = [], []
    for s in range(steps + 1):  # one warm-up step
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        losses = model.loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss"))
        t1 = time.perf_counter()
        total.backward()
        t2 = time.perf_counter()
        if s:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
        det = {k: round(float(v.detach()), 3) for k, v in losses.items() if not k.startswith("loss_seg")}
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    step = min(f + b for f, b in zip(fwd, bwd))
    print(f"  forward (loss) {min(fwd):.1f} s, backward {min(bwd):.1f} s, step {step:.1f}"
          f" s (min of {steps}); RSS after build {rss_built:.1f} GB, peak {_peak_rss_gb():.1f} GB")
    print(f"  detection loss terms (real GT): {det}; map head: all-zero target (no map expansion), timing only")


def tiny(iters: int, data: str) -> None:
    from nsmae import register_all_modules
    from nsmae.config import Config
    from nsmae.runner import Runner

    register_all_modules()
    rows = []
    for name, path in TINY.items():
        cfg = Config.fromfile(str(REPO / path))
        for split in ("train_dataloader", "val_dataloader", "test_dataloader"):
            cfg.merge_from_dict({f"{split}.dataset.data_root": data})
        cfg.merge_from_dict({"train_cfg": dict(_delete_=True, by_epoch=False, max_iters=iters, val_interval=iters),
                             "checkpoint": dict(_delete_=True, interval=iters, by_epoch=False, max_keep_ckpts=1),
                             "custom_hooks": [], "log_config": dict(interval=max(1, iters // 5))})
        with tempfile.TemporaryDirectory() as tmp:
            cfg.merge_from_dict({"work_dir": tmp}, allow_new_keys=True)
            t0 = time.perf_counter()
            metrics = Runner(cfg).train()
            dt = time.perf_counter() - t0
        miou = metrics.get("mIoU")
        rows.append((name, metrics.get("mAP", float("nan")), metrics.get("NDS", float("nan")),
                     metrics.get("car_AP", float("nan")), miou, dt / iters))
    print(f"\ntiny detectors from scratch, {iters} iterations on {data}; machine: {_machine()}")
    print("| detector | mAP | NDS | car AP | map mIoU | s / iter (incl. eval) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, m, n, car, miou, spi in rows:
        print(f"| {name} | {m:.3f} | {n:.3f} | {car:.3f} | {'-' if miou is None else f'{miou:.3f}'} | {spi:.2f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=["paper", "tiny", "all"], nargs="?", default="all")
    p.add_argument("--steps", type=int, default=2, help="timed paper-size steps (after one warm-up)")
    p.add_argument("--iters", type=int, default=300, help="training iterations per tiny detector")
    p.add_argument("--data", default="data/synthetic_det", help="synthetic dataset root for the tiny detectors")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.what in ("paper", "all"):
        paper(args.steps)
    if args.what in ("tiny", "all"):
        if not (Path(args.data) / "infos_train.json").is_file():
            sys.exit(f"bench_detectors: {args.data}/infos_train.json not found; generate it with "
                     f"data_tools/create_synthetic.py --out {args.data} --scenes 30 --frames-per-scene 10 --sweeps 0")
        tiny(args.iters, args.data)


if __name__ == "__main__":
    main()
