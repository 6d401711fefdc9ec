"""What NS-MAE pre-training costs on top of the embedding network it trains: the NeRF heads' overhead.

For each setting, on the same model and the same batch, side by side (interleaved repeats, median):

- ``NS-MAE step``: ``NSMAEPretrainer.loss(batch)`` (masking + embedding + render heads + volume
  rendering + reconstruction losses) and ``backward`` of the summed loss terms;
- ``reference``: a plain forward + backward of the SAME embedding network,
  ``embedding(batch)['bev'].sum().backward()``, once on the clean inputs (what a fine-tune step's
  embedding costs) and once on the masked inputs (isolates the heads, rendering and losses: masking
  90 % of the voxels makes the lidar branch cheaper than on clean inputs);
- ``ray_subsample`` variants of the perspective head (None: every pixel of the feature grid is a ray;
  512: UniPAD's 512 random rays per camera), with the memory the autograd graph holds for backward
  (unique storages saved by autograd, measured with ``torch.autograd.graph.saved_tensors_hooks``: the
  activation memory, which is what ray subsampling bounds).

Settings:

- ``tiny``: ``configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py`` as configured (64 x 176 images,
  6 cameras, TinyConvEncoder + LSS 48 bins, sparse lidar branch, ConvFuser, both heads), batch 2 of the
  embedded synthetic dataset (generated into a temporary folder);
- ``paper``: the paper's camera branch: Swin-T at 256 x 704, 6 cameras, GeneralizedLSSFPN, LSS with
  dbound [1, 60, 0.5] (118 bins), 80 channels, 180 x 180 BEV; the PER head is one 1x1 conv on the 80
  channels (the authors'), the BEV head one 3x3 conv on the BEV map, paper loss weights; batch 1 of a
  synthetic 256 x 704 frame, and the lidar branch at 0.075 m voxels (1440 x 1440 x 41 grid, a 32-beam
  synthetic sweep): SECOND-layout SparseEncoder -> 256 channels, ConvFuser 80 + 256 -> 256, the BEV head
  on ``[e_I^BEV; e_L^BEV]`` (80 + 256 channels: the pre-trainer's default ``bev_input='concat'``, the paper
  config's), 90 % of the voxels masked. ``--no-paper-lidar`` measures the camera branch + heads
  alone. (A 32-beam sweep has about a third of the voxels of a 9-sweep nuScenes cloud.)

Usage::

    python benchmarks/bench_pretrain_overhead.py [--quick] [--repeats 3] [--paper-repeats 3] [--threads N]
        [--no-paper-lidar] [--settings tiny paper]

``--quick``: the tiny setting as in the full run (``--repeats`` timed repeats, median), the paper setting with
only the 512-ray variant and ONE timed repeat per case: its paper figures are a smoke run, not a median, and
the output says so (~3 min). The full run takes about 11 minutes at 1 thread on a 2-core AMD EPYC.
On a machine shared with other jobs, ``--threads 1`` gives steadier numbers (two OpenMP threads
contending for a busy core can be many times slower than one).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from anchors import machine_line

REPO = Path(__file__).resolve().parents[1]
TINY_CONFIG = REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny_pretrain_synthetic.py"

# The paper's geometry (docs/method.md, "Hyper-parameters", BEVFusion's nuScenes config).
PAPER_IMAGE = [256, 704]
PAPER_RANGE = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
PAPER_VOXEL = [0.075, 0.075, 0.2]
PAPER_DBOUND = [1.0, 60.0, 0.5]
# Stated once and handed down (docs/conventions.md, "Grids"): the dataset gives it to its steps (range filter,
# BEV depth target, voxels), the pre-trainer to its parts (LSS at 8 / 2 voxels = 0.3 m cells, the sparse
# encoder's 41 x 1440 x 1440 grid, the BEV head's rays down from z_max).
PAPER_GEOMETRY = dict(point_cloud_range=PAPER_RANGE, voxel_size=PAPER_VOXEL)
IMG_NORM = dict(mean=[123.675, 116.28, 103.53], std=[58.395, 57.12, 57.375])


# --------------------------------------------------------------------------- models and batches


def _synthetic(root: Path, image_size, scenes: int, frames: int) -> Path:
    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset

    generate_dataset(root, SyntheticConfig(scenes=scenes, frames_per_scene=frames, cameras=6,
                                           image_size=tuple(image_size), sweeps=0, val_scenes=0),
                     workers=1, progress=False)
    return root


def _batch(dataset_cfg: dict, count: int, context: dict | None = None) -> dict:
    from nsmae.datasets import multimodal_collate
    from nsmae.registry import DATASETS

    dataset = DATASETS.build(dataset_cfg, context=context)
    torch.manual_seed(0)
    return multimodal_collate([dataset[i % len(dataset)] for i in range(count)])


def tiny_setting(tmp: Path):
    from nsmae.apis import build_model, config_context
    from nsmae.config import Config

    cfg = Config.fromfile(TINY_CONFIG)
    root = _synthetic(tmp / "tiny", (128, 352), scenes=1, frames=2)
    ds = dict(cfg.train_dataloader["dataset"])
    ds["data_root"] = str(root)
    torch.manual_seed(0)
    model = build_model(cfg)  # with the config's geometry and classes, as the runner builds it
    return model, _batch(ds, int(cfg.train_dataloader["batch_size"]), config_context(cfg))


def paper_setting(tmp: Path, with_lidar: bool):
    from nsmae.registry import MODELS

    root = _synthetic(tmp / "paper", PAPER_IMAGE, scenes=1, frames=1)
    feature = [PAPER_IMAGE[0] // 8, PAPER_IMAGE[1] // 8]
    grid = dict(zbound=[-10.0, 10.0, 20.0], dbound=PAPER_DBOUND)  # xbound = ybound = [-54, 54, 0.3]: the geometry's
    embedding = dict(
        type="EmbeddingNetwork",
        img_backbone=dict(type="SwinTransformer"),  # Swin-T, out_indices (1, 2, 3)
        img_neck=dict(type="GeneralizedLSSFPN", in_channels=[192, 384, 768], out_channels=256, num_outs=3),
        view_transform=dict(type="LSSTransform", in_channels=256, out_channels=80, image_size=PAPER_IMAGE,
                            feature_size=feature, bev_stride=8, downsample=2, **grid),  # 360 x 360 -> 180 x 180
    )
    bev_channels = 80
    if with_lidar:
        embedding.update(
            pts_voxel_encoder=dict(type="HardSimpleVFE", num_features=4),
            pts_middle_encoder=dict(
                type="SparseEncoder", in_channels=4, output_channels=128,  # the geometry's 41 x 1440 x 1440
                encoder_channels=[[16, 16, 32], [32, 32, 64], [64, 64, 128], [128, 128]],
                encoder_paddings=[[0, 0, 1], [0, 0, 1], [0, 0, [0, 1, 1]], [0, 0]], block_type="basicblock"),
            fuser=dict(type="ConvFuser", in_channels=[80, 256], out_channels=256),
        )
        bev_channels = 80 + 256  # the BEV head reads [e_I^BEV; e_L^BEV] (bev_input='concat', the paper config's)
    maskers = dict(img=dict(type="ImagePatchMasker", patch_size=8, ratio=0.5))
    if with_lidar:
        maskers["voxel"] = dict(type="VoxelMasker", ratio=0.9)
    cfg = dict(
        type="NSMAEPretrainer",
        detector=dict(type="BEVFusion", embedding=embedding),
        geometry=PAPER_GEOMETRY,
        maskers=maskers,
        render_heads=dict(
            per=dict(type="PerspectiveRenderHead", in_channels=80, hidden_channels=80, num_layers=0,
                     dbound=PAPER_DBOUND, out_channels=3, kernel_size=1),
            bev=dict(type="BEVRenderHead", in_channels=bev_channels, hidden_channels=bev_channels, num_layers=0,
                     kernel_size=3),  # 40 height bins: one per voxel layer of the geometry
        ),
        losses=dict(
            color=dict(type="ReconstructionLoss", p=2, weight=1e4, modality="color", channel_dim=2),
            depth_per=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_per"),
            depth_bev=dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_bev"),
        ),
    )
    pipeline = [
        dict(type="LoadMultiViewImages"),
        dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
        dict(type="ImageAug3D", final_dim=PAPER_IMAGE, resize_lim=[1.0, 1.0], bot_pct_lim=[0.0, 0.0],
             rot_lim=[0.0, 0.0], rand_flip=False, is_train=False),
        dict(type="PointsRangeFilter"),
        dict(type="MakeDepthTargets", downsample=8, min_depth=1.0, max_depth=60.0, bev_downsample=8),
        dict(type="Voxelize", max_num_points=10, max_voxels=120000),
        dict(type="NormalizeImages", **IMG_NORM),
    ]
    ds = dict(type="MultiModalDataset", data_root=str(root), ann_file="infos_train.json", pipeline=pipeline,
              test_mode=False, geometry=PAPER_GEOMETRY)
    torch.manual_seed(0)
    model = MODELS.build(cfg)
    return model, _batch(ds, 1)


# --------------------------------------------------------------------------- measurement


@contextlib.contextmanager
def saved_bytes(counter: dict):
    """Count the bytes of the unique storages autograd saves for backward inside the block."""
    seen: set[int] = set()

    def pack(t):
        if isinstance(t, torch.Tensor):
            storage = t.untyped_storage()
            key = storage.data_ptr()
            if key not in seen:
                seen.add(key)
                counter["bytes"] = counter.get("bytes", 0) + storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        yield


class PartTimer:
    """Wall time of the pre-trainer's parts in one forward, from module pre/post hooks."""

    def __init__(self, model):
        self.times: dict[str, float] = {}
        self._start: dict[str, float] = {}
        self.handles = []
        parts = {"masking": list(model.maskers.values()), "embedding": [model.embedding],
                 "render heads": list(model.render_heads.values()), "losses": list(model.losses.values())}
        for name, modules in parts.items():
            for m in modules:
                self.handles.append(m.register_forward_pre_hook(self._pre(name)))
                self.handles.append(m.register_forward_hook(self._post(name)))

    def _pre(self, name):
        def hook(module, args):
            self._start[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(module, args, out):
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - self._start[name]
        return hook

    def reset(self):
        self.times = {}

    def remove(self):
        for h in self.handles:
            h.remove()


def nsmae_step(model, batch, timer: PartTimer | None = None) -> dict:
    model.zero_grad(set_to_none=True)
    mem: dict = {}
    if timer is not None:
        timer.reset()
    t0 = time.perf_counter()
    with saved_bytes(mem):
        losses = model.loss(batch)
    loss = sum(v for k, v in losses.items() if k.startswith("loss"))
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    parts = dict(timer.times) if timer is not None else {}
    return {"forward": t1 - t0, "backward": t2 - t1, "total": t2 - t0, "saved_gb": mem.get("bytes", 0) / 1e9,
            "parts": parts}


def reference_step(model, batch, masked: bool) -> dict:
    """A plain forward + backward of the pre-trainer's embedding network: ``embedding(...)['bev'].sum()``."""
    model.zero_grad(set_to_none=True)
    mem: dict = {}
    kwargs = {}
    if masked:
        with torch.no_grad():
            kwargs, _ = model._masked_inputs(batch, True)  # the same masks as a pre-train step would draw
    t0 = time.perf_counter()
    with saved_bytes(mem):
        bev = model.embedding(batch, **kwargs)["bev"]
    t1 = time.perf_counter()
    bev.sum().backward()
    t2 = time.perf_counter()
    return {"forward": t1 - t0, "backward": t2 - t1, "total": t2 - t0, "saved_gb": mem.get("bytes", 0) / 1e9}


def median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def run_setting(name: str, model, batch, repeats: int, variants, references) -> None:
    model.train()
    head = model.render_heads["per"] if "per" in model.render_heads else None
    timer = PartTimer(model)
    if "voxels" in batch and model.embedding.has_lidar:
        print(f"  lidar: {sum(len(p) for p in batch['points'])} points, {len(batch['voxels'])} non-empty voxels "
              f"(clean input)")
    if head is not None:
        with torch.no_grad():
            e = model.embedding(batch)["e_per"]
        rays = int(e.shape[-2] * e.shape[-1] * head.upsample ** 2)
        print(f"  PER rays per camera: {rays} ({e.shape[-2] * head.upsample} x {e.shape[-1] * head.upsample}),"
              f" {head.num_samples} samples per ray; frustum e_per {tuple(e.shape)}")
        del e
    cases = [(f"NS-MAE step, ray_subsample={v}", "nsmae", v) for v in variants]
    cases += [(f"reference: embedding fwd+bwd, {'masked' if m else 'clean'} inputs", "ref", m) for m in references]
    results: dict[str, list[dict]] = {label: [] for label, _, _ in cases}
    torch.manual_seed(0)
    head.ray_subsample = variants[0]
    nsmae_step(model, batch)  # warm-up: allocator, LSS geometry cache, attention-mask caches
    for _ in range(repeats):  # interleaved, so that a burst of load on the shared machine hits every case
        for label, kind, arg in cases:
            torch.manual_seed(1)
            if kind == "nsmae":
                head.ray_subsample = arg
                results[label].append(nsmae_step(model, batch, timer))
            else:
                results[label].append(reference_step(model, batch, arg))
    timer.remove()
    refs = {label: median(r, "total") for label, r in results.items() if label.startswith("reference")}
    width = max(len(label) for label in results)
    print(f"  {'case':<{width}}  {'fwd s':>7}  {'bwd s':>7}  {'total s':>8}  {'saved GB':>8}  "
          + "  ".join(f"x {k.split(', ')[1]:>13}" for k in refs))
    for label, runs in results.items():
        total = median(runs, "total")
        ratios = "  ".join(f"{total / v:>15.2f}" for v in refs.values())
        print(f"  {label:<{width}}  {median(runs, 'forward'):>7.3f}  {median(runs, 'backward'):>7.3f}  "
              f"{total:>8.3f}  {median(runs, 'saved_gb'):>8.3f}  {ratios}")
    for label, runs in results.items():
        if runs and runs[0].get("parts"):
            parts = {k: statistics.median(r["parts"].get(k, 0.0) for r in runs) for k in runs[0]["parts"]}
            print(f"  forward parts of '{label}': " + ", ".join(f"{k} {v:.3f} s" for k, v in parts.items()))
    if repeats >= 3:
        print(f"  ({repeats} timed repeats after a warm-up, interleaved, medians; ratio = NS-MAE step time / "
              f"reference time)")
    else:
        print(f"  ({repeats} timed repeat{'s' if repeats > 1 else ''} after a warm-up: A SMOKE RUN, not a median of "
              f"enough repeats; ratio = NS-MAE step time / reference time)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="tiny as usual; paper: the 512-ray variant only, one repeat (a smoke run)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per case of the tiny setting (median)")
    ap.add_argument("--paper-repeats", type=int, default=3,
                    help="timed repeats per case of the paper setting (a step takes 20-40 s on 2 cores)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--paper-lidar", action=argparse.BooleanOptionalAction, default=True,
                    help="the paper setting's 0.075 m lidar branch + ConvFuser (--no-paper-lidar: camera only)")
    ap.add_argument("--settings", nargs="+", choices=["tiny", "paper"], default=["tiny", "paper"])
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from nsmae import register_all_modules

    register_all_modules()
    repeats = args.repeats
    print(f"{machine_line(anchors=False)} | {platform.platform()}; float32, train mode")
    if args.quick:
        print("--quick: the paper setting runs one repeat per case (a smoke run: its paper figures are not medians)")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_pretrain_") as tmp:
        if "tiny" in args.settings:
            print("\n[tiny] nsmae_bevfusion-tiny_pretrain_synthetic: 6 x 64 x 176 images, batch 2, camera + lidar")
            model, batch = tiny_setting(Path(tmp))
            run_setting("tiny", model, batch, repeats, variants=[None, 512], references=[False, True])
            del model, batch
        if "paper" in args.settings:
            lidar = " + lidar 0.075 m voxels + ConvFuser" if args.paper_lidar else " (camera branch only)"
            print(f"\n[paper] Swin-T 6 x 256 x 704, LSS 118 bins x 80 ch, 180 x 180 BEV{lidar}, batch 1")
            model, batch = paper_setting(Path(tmp), args.paper_lidar)
            refs = [False, True] if args.paper_lidar else [False]  # camera only: masking changes no shapes
            variants = [512] if args.quick else [None, 512]
            run_setting("paper", model, batch, 1 if args.quick else args.paper_repeats, variants=variants,
                        references=refs)
    print(f"\ntotal benchmark time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
