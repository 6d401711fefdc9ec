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

``tiny``: each tiny detector config (CenterPoint lidar-only with voxels and with pillars, BEVDet camera-only,
BEVFusion camera + lidar) trained from scratch on ``--data`` (default ``data/synthetic_study``, the study's dataset:
``data_tools/create_synthetic.py --out data/synthetic_study --scenes 36 --val-scenes 12 --frames-per-scene 10
--sweeps 0 --seed 1``, 240 train / 120 val frames) with the config's schedule (or ``--iters`` iterations), then
evaluated on its val split with the configs' metrics: mAP, NDS, car and pedestrian AP, car AOE with the devkit's
period (2 pi) and with period pi (a front / back flip counts as right), and, for BEVFusion, the map mIoU; the wall
time of each run and whether it converged (validation mAP moving less than 1 point over the last fifth of training).
Runs live in ``--work-dir``: a finished one is read back, a killed one resumes.

Run: ``.venv/bin/python benchmarks/bench_detectors.py paper [--steps 2]`` (about 10 GB) and
``.venv/bin/python benchmarks/bench_detectors.py tiny [--only pillar] [--cfg-options KEY=VALUE ...]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_encoder import _peak_rss_gb, _rss_gb  # noqa: E402
from bench_embedding import load_keyframe  # noqa: E402

TINY = {
    "CenterPoint (lidar, voxels)": "configs/centerpoint/centerpoint-tiny_synthetic.py",
    "CenterPoint (lidar, pillars)": "configs/centerpoint/centerpoint-pillar-tiny_synthetic.py",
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


#: the columns of the tiny table: (header, metric key)
_COLUMNS = (("mAP", "mAP"), ("NDS", "NDS"), ("car AP", "car_AP"), ("ped AP", "pedestrian_AP"),
            ("car AOE", "car_orient_err"), ("car AOE (period pi)", "car_orient_err_pi"), ("map mIoU", "mIoU"))


def _wall_s(work: Path) -> float | None:
    """Training wall time summed over every segment of a run, killed ones included: each ``*.log.json`` spans
    from the start its name records (``YYYYmmdd_HHMMSS``, local time) to its last write (its mtime)."""
    import datetime

    total, n = 0.0, 0
    for f in sorted(work.glob("*.log.json")):
        try:
            start = datetime.datetime.strptime(f.name.split(".")[0], "%Y%m%d_%H%M%S").timestamp()
        except ValueError:
            continue
        total, n = total + max(0.0, f.stat().st_mtime - start), n + 1
    return total if n else None


def tiny(iters: int | None, data: str, names: list[str] | None, options: list[str], work_root: str) -> None:
    """Train each tiny detector from scratch on ``data`` (resumable: a finished run in ``work_root`` is read
    back, a killed one resumes) and print its metrics, wall time and whether it converged."""
    import json

    from nsmae import register_all_modules
    from nsmae.config import Config, parse_cfg_options
    from nsmae.runner import Runner
    from nsmae.visualization.curves import converged, read_log_json

    register_all_modules()
    rows = []
    for name, path in TINY.items():
        if names and not any(n.lower() in name.lower() for n in names):
            continue
        cfg = Config.fromfile(str(REPO / path))
        for split in ("train_dataloader", "val_dataloader", "test_dataloader"):
            cfg.merge_from_dict({f"{split}.dataset.data_root": data})
        if iters is not None:  # a fixed iteration budget instead of the config's epoch schedule
            cfg.merge_from_dict({"train_cfg": dict(_delete_=True, by_epoch=False, max_iters=iters,
                                                   val_interval=max(1, iters // 10)),
                                 "checkpoint": dict(_delete_=True, interval=max(1, iters // 10), by_epoch=False,
                                                    max_keep_ckpts=1)})
        if options:
            cfg.merge_from_dict(parse_cfg_options(options), allow_new_keys=True)
        work = Path(work_root) / Path(path).stem
        done = work / "bench_result.json"
        cfg.merge_from_dict({"work_dir": str(work)}, allow_new_keys=True)
        if done.is_file():
            res = json.loads(done.read_text())
        else:
            t0 = time.perf_counter()
            metrics = Runner(cfg).train(resume="auto" if (work / "latest.pth").is_file() else None)
            # a resumed run's wall time is every segment's, not the last one's
            res = {"metrics": metrics, "wall_s": _wall_s(work) or time.perf_counter() - t0,
                   "segments": len(list(work.glob("*.log.json")))}
            done.write_text(json.dumps(res, indent=1))
        val = read_log_json(work).get("val", {})
        hist = val.get("mAP") or val.get("val/mAP") or []
        rows.append((name, res["metrics"], res["wall_s"], converged(hist), hist[-1][0] if hist else 0))
    print(f"\ntiny detectors from scratch on {data} ({'config schedule' if iters is None else f'{iters} iterations'}"
          f"{', ' + ' '.join(options) if options else ''}); machine: {_machine()}")
    print("| detector | " + " | ".join(c[0] for c in _COLUMNS) + " | iterations | wall (min) | converged |")
    print("| --- " * (len(_COLUMNS) + 4) + "|")
    for name, m, wall, conv, steps in rows:
        cells = [f"{m[k]:.3f}" if isinstance(m.get(k), int | float) else "-" for _, k in _COLUMNS]
        print(f"| {name} | " + " | ".join(cells) + f" | {steps} | {wall / 60:.1f} | "
              f"{'-' if conv is None else ('yes' if conv else 'no')} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=["paper", "tiny", "all"], nargs="?", default="all")
    p.add_argument("--steps", type=int, default=2, help="timed paper-size steps (after one warm-up)")
    p.add_argument("--iters", type=int, default=None,
                   help="training iterations per tiny detector (default: the config's epoch schedule)")
    p.add_argument("--data", default="data/synthetic_study", help="synthetic dataset root for the tiny detectors")
    p.add_argument("--only", nargs="+", default=None, help="detectors whose name contains one of these words")
    p.add_argument("--cfg-options", nargs="+", default=[], metavar="KEY=VALUE", help="overrides for every run")
    p.add_argument("--work-dir", default="work_dirs/bench_detectors",
                   help="runs live here: a finished one is read back, a killed one resumes")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.what in ("paper", "all"):
        paper(args.steps)
    if args.what in ("tiny", "all"):
        if not (Path(args.data) / "infos_train.json").is_file():
            sys.exit(f"bench_detectors: {args.data}/infos_train.json not found; generate it with "
                     f"data_tools/create_synthetic.py --out {args.data} --scenes 30 --frames-per-scene 10 --sweeps 0 "
                     f"--seed 1 (the study's dataset)")
        tiny(args.iters, args.data, args.only, args.cfg_options, args.work_dir)


if __name__ == "__main__":
    main()
