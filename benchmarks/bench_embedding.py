"""The paper-size BEVFusion embedding network, composed by config, forward + backward on the real nuScenes keyframe.

The network is ``configs/_base_/models/bevfusion_paper.py``'s ``model.embedding`` built with
``MODELS.build`` and the config's geometry as build context (as a detector builds it): Swin-T on six
256 x 704 cameras -> GeneralizedLSSFPN -> LSSTransform (118 depth bins, 80 channels, 0.3 m cells downsampled
to 180 x 180), mean VFE (x, y, z, intensity, time lag) -> SparseEncoder (41 x 1440 x 1440 voxels of
0.075 x 0.075 x 0.2 m, basic blocks, 256 x 180 x 180), ConvFuser ([80, 256] -> 256).

The input is the nuScenes keyframe in ``../shared/data/mmdet3d_demo_nuscenes_sample`` through OUR test-time
pipeline (LoadMultiViewImages, LoadPoints, ImageAug3D, PointsRangeFilter, Voxelize, NormalizeImages,
multimodal_collate), its info converted from the mmdetection3d info JSON by
``nsmae.datasets.converters.nuscenes.convert_mmdet3d_info_json``. As a cross-check, the calibration and image
augmentation matrix
the pipeline produced are compared with ``bench_camera_encoder.py``'s independent loader of the same keyframe.

A step is ``out = embedding(batch); out['bev'].float().square().mean().backward()`` in train mode.
Per part, forward times come from forward pre-/post-hooks. For the backward per part the hooks also cut the
graph at every part's output (a detached leaf that requires grad stands in for it), and the backward runs
part by part in reverse order, each timed: ``torch.autograd.backward(part_outputs, leaf_grads)``. One extra
step without cuts (run between the first two timed steps) times the whole step as one backward, to show that
cutting costs nothing. One warm-up step, then ``--steps`` timed steps; the per-part minimum over them is
reported (the machine is shared: on 2 cores with other work running, one step can take twice another).

Memory: the peak resident set size from ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (tracemalloc does not
see torch's allocations), read after loading the data and building the network (with the resident size then,
from ``/proc/self/statm``) and after all the steps.

With ``--device cuda`` the network and the batch are on the GPU, every timing is synchronised
(``torch.cuda.synchronize`` in the hooks and around each backward), and the peak allocated CUDA memory
(``torch.cuda.max_memory_allocated``) over the steps is reported too.

Run: ``.venv/bin/python benchmarks/bench_embedding.py [--steps 2] [--threads N] [--device cuda] [--json FILE]``
(about 20 s per step and 7 GB on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "_base_" / "models" / "bevfusion_paper.py"
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    add_device_json_args,
    cuda_allocated_gb,
    cuda_peak_gb,
    device_name,
    reset_peak,
    sync,
    write_json,
)
from bench_camera_encoder import DATA, _nuscenes_inputs, _peak_rss_gb, _rss_gb  # noqa: E402

PARTS = ("img_backbone", "img_neck", "view_transform", "pts_voxel_encoder", "pts_middle_encoder", "fuser")
BRANCHES = {  # the report's rows: branch -> parts
    "camera: Swin-T + GeneralizedLSSFPN": ("img_backbone", "img_neck"),
    "camera: LSS (lift + splat + downsample)": ("view_transform",),
    "lidar: mean VFE + SparseEncoder": ("pts_voxel_encoder", "pts_middle_encoder"),
    "fuser: ConvFuser": ("fuser",),
}


def _demo_infos() -> dict:
    """Our info dict for the keyframe, from mmdetection3d's info JSON by the nuScenes converter."""
    from nsmae.datasets.converters.nuscenes import convert_mmdet3d_info_json

    return convert_mmdet3d_info_json(DATA / "n015-2018-07-24-11-22-45+0800.pkl.json", data_root=DATA)


def load_keyframe(cfg) -> dict:
    """The keyframe through the test-time pipeline at the config's geometry, collated as a batch of one."""
    from nsmae.datasets import MultiModalDataset, multimodal_collate, write_infos

    pipeline = [  # the range filter and the voxels get the config's geometry from the dataset
        dict(type="LoadMultiViewImages"),
        dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=True),  # x, y, z, intensity, lag
        # BEVFusion's test-time resize: 1600 x 900 * 0.48 = 768 x 432, centred crop in x, bottom crop in y
        dict(type="ImageAug3D", final_dim=cfg.image_size, resize_lim=[0.48, 0.48], bot_pct_lim=[0.0, 0.0],
             is_train=False),
        dict(type="PointsRangeFilter"),
        dict(type="Voxelize", max_num_points=10, max_voxels=120000),
        dict(type="NormalizeImages"),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        info = Path(tmp) / "infos_val.json"
        write_infos(info, _demo_infos())
        item = MultiModalDataset(DATA, info, pipeline=pipeline, test_mode=True, geometry=cfg.geometry)[0]
    return multimodal_collate([item])


def cross_check(batch: dict) -> str:
    """How the pipeline's camera inputs compare with bench_camera_encoder's own loader of the keyframe."""
    ref = _nuscenes_inputs()
    k = batch["cam_intrinsic"][..., :3, :3]
    dk = (k - ref["cam_intrinsic"]).abs().max().item()
    # That loader keeps mmdetection3d's lidar frame (x right, y forward); ours is x forward (the converter's
    # lidar.sensor2lidar, which LoadPoints applies to the points): compare in our frame.
    s2l = torch.tensor(_demo_infos()["data_list"][0]["lidar"].get("sensor2lidar", np.eye(4).tolist()),
                       dtype=torch.float32)
    dc = (batch["cam2lidar"] - s2l @ ref["cam2lidar"]).abs().max().item()
    da = (batch["img_aug_matrix"] - ref["img_aug_matrix"]).abs().max().item()
    di = (batch["img"] - ref["images"]).abs().mean().item()  # ImageAug3D resizes with INTER_AREA, that with LINEAR
    return (f"pipeline vs bench_camera_encoder's loader: max |diff| intrinsics {dk:.1e}, cam2lidar {dc:.1e}, "
            f"img_aug_matrix {da:.1e}; mean |diff| of the normalised images {di:.3f} (area vs bilinear resize)")


class PartTimer:
    """Forward hooks on the embedding's parts: time each forward and, when ``cut``, replace each output
    tensor that requires grad by a detached leaf, so that :meth:`backward` can run the parts one at a time."""

    def __init__(self, model: torch.nn.Module, device="cpu"):
        self.device = device
        self.cut = False
        self.forward: dict[str, float] = {}
        self.cuts: list[tuple[str, list[torch.Tensor], list[torch.Tensor]]] = []
        self._t0: dict[str, float] = {}
        for name in PARTS:
            part = getattr(model, name)
            part.register_forward_pre_hook(lambda mod, args, name=name: self._start(name))
            part.register_forward_hook(lambda mod, args, out, name=name: self._stop(name, out))

    def reset(self, cut: bool) -> None:
        self.cut, self.forward, self.cuts = cut, {}, []

    def _start(self, name: str) -> None:
        sync(self.device)
        self._t0[name] = time.perf_counter()

    def _stop(self, name: str, out):
        sync(self.device)
        self.forward[name] = time.perf_counter() - self._t0[name]
        if not self.cut:
            return None
        outs, leaves = [], []

        def leaf(t):
            if not (isinstance(t, torch.Tensor) and t.requires_grad):
                return t
            new = t.detach().requires_grad_(True)
            outs.append(t)
            leaves.append(new)
            return new

        if isinstance(out, dict):
            out = {k: leaf(v) for k, v in out.items()}
        elif isinstance(out, (tuple, list)):
            out = type(out)(leaf(v) for v in out)
        else:
            out = leaf(out)
        if outs:
            self.cuts.append((name, outs, leaves))
        return out

    def backward(self, loss: torch.Tensor) -> dict[str, float]:
        """Backward of the loss, then of every cut part in reverse order; seconds per part."""
        sync(self.device)
        t0 = time.perf_counter()
        loss.backward()
        sync(self.device)
        times = {"loss": time.perf_counter() - t0}
        for name, outs, leaves in reversed(self.cuts):
            pairs = [(o, lf.grad) for o, lf in zip(outs, leaves) if lf.grad is not None]
            t0 = time.perf_counter()
            if pairs:
                torch.autograd.backward([o for o, _ in pairs], [g for _, g in pairs])
            sync(self.device)
            times[name] = times.get(name, 0.0) + time.perf_counter() - t0
        return times


def _shape(v):
    """A tensor's shape, or a list of them (``img_feats``: the FPN levels)."""
    return tuple(v.shape) if isinstance(v, torch.Tensor) else [tuple(x.shape) for x in v]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2, help="timed steps after one warm-up (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    add_device_json_args(parser)
    args = parser.parse_args()
    dev = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not DATA.is_dir():
        raise SystemExit(f"the nuScenes keyframe is not there: {DATA}")

    import nsmae.models  # noqa: F401  (registers every part)
    from nsmae.apis import config_context
    from nsmae.config import Config
    from nsmae.registry import MODELS

    load = os.getloadavg()
    print(f"machine: {platform.processor() or platform.machine()} ({platform.platform()}), {os.cpu_count()} "
          f"cores, torch {torch.__version__}, {torch.get_num_threads()} threads, load average at start "
          f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)"
          + (f"; device {dev} {device_name(dev)}" if dev.type == "cuda" else ""))
    cfg = Config.fromfile(str(CONFIG))
    t0 = time.perf_counter()
    batch = load_keyframe(cfg)
    t_load = time.perf_counter() - t0
    torch.manual_seed(0)
    model = MODELS.build(cfg.model.embedding, path="model.embedding", context=config_context(cfg)).train()
    model = model.to(dev)
    params = {name: sum(p.numel() for p in getattr(model, name).parameters()) for name in PARTS}
    print(f"config: {CONFIG.relative_to(REPO)}, {sum(params.values()) / 1e6:.2f} M parameters "
          f"({', '.join(f'{k} {v / 1e6:.2f} M' for k, v in params.items())}); BEV grids: camera "
          f"{model.view_transform.bev_size}, lidar {tuple(model.pts_middle_encoder.output_shape[1:])}")
    print(f"input: {DATA.name} through the test pipeline in {t_load:.1f} s: img {tuple(batch['img'].shape)}, "
          f"{len(batch['points'][0])} points in range x {batch['points'][0].shape[1]} features, "
          f"{len(batch['voxels'])} voxels (mean {batch['num_points'].float().mean():.2f} points, at most "
          f"{batch['voxels'].shape[1]}) in {tuple(model.pts_middle_encoder.sparse_shape)}")
    check = cross_check(batch)
    print(check)
    if dev.type != "cpu":
        from nsmae.runner.runner import to_device

        batch = to_device(batch, dev)

    timer = PartTimer(model, dev)

    def step(cut: bool) -> dict:
        model.zero_grad(set_to_none=True)
        timer.reset(cut)
        sync(dev)
        t0 = time.perf_counter()
        out = model(batch)
        sync(dev)
        t_fwd = time.perf_counter() - t0
        loss = out["bev"].float().square().mean()
        t0 = time.perf_counter()
        if cut:
            bwd = timer.backward(loss)
        else:
            loss.backward()
            bwd = {}
        sync(dev)
        t_bwd = time.perf_counter() - t0
        grads = {name: any(p.grad is not None and bool(p.grad.abs().sum() > 0)
                           for p in getattr(model, name).parameters())
                 for name in PARTS if params[name]}
        return dict(forward=dict(timer.forward), backward=bwd, total_forward=t_fwd, total_backward=t_bwd,
                    shapes={k: _shape(v) for k, v in out.items()}, grads=grads)

    peak_before, rss_before = _peak_rss_gb(), _rss_gb()
    cuda_before = cuda_allocated_gb(dev)
    reset_peak(dev)
    step(cut=True)  # warm-up: allocator, attention masks, sparse conv index pairs
    runs = [step(cut=True)]
    whole = step(cut=False)  # between the first two timed steps, so that it sees the same machine load
    runs += [step(cut=True) for _ in range(args.steps - 1)]
    peak_after = _peak_rss_gb()
    cuda_peak = cuda_peak_gb(dev)

    print(f"\nforward + backward of out['bev'].float().square().mean(), batch 1, train mode, float32; "
          f"per part the minimum over {args.steps} timed steps (after one warm-up), in seconds:")
    print(f"  {'branch':42s} {'forward':>8s} {'backward':>9s} {'total':>7s}")
    fwd_sum = bwd_sum = 0.0
    branches = {}
    for row, parts in BRANCHES.items():
        f = min(sum(r["forward"].get(p, 0.0) for p in parts) for r in runs)
        b = min(sum(r["backward"].get(p, 0.0) for p in parts) for r in runs)
        fwd_sum, bwd_sum = fwd_sum + f, bwd_sum + b
        branches[row] = {"forward_s": f, "backward_s": b}
        print(f"  {row:42s} {f:8.2f} {b:9.2f} {f + b:7.2f}")
    best = min(runs, key=lambda r: r["total_forward"] + r["total_backward"])
    print(f"  {'sum of the parts':42s} {fwd_sum:8.2f} {bwd_sum:9.2f} {fwd_sum + bwd_sum:7.2f}")
    print(f"  {'whole step, cut part by part (best step)':42s} {best['total_forward']:8.2f} "
          f"{best['total_backward']:9.2f} {best['total_forward'] + best['total_backward']:7.2f}")
    print(f"  {'whole step, one backward (no cuts)':42s} {whole['total_forward']:8.2f} "
          f"{whole['total_backward']:9.2f} {whole['total_forward'] + whole['total_backward']:7.2f}")
    every = ", ".join(f"{r['total_forward'] + r['total_backward']:.2f}" for r in runs)
    print(f"  every timed step (forward + backward): {every}; the loss's own backward: "
          f"{min(r['backward']['loss'] for r in runs) * 1e3:.1f} ms")
    print(f"\nmemory: peak resident set size (ru_maxrss) {peak_before:.2f} GB after loading the data and building "
          f"the network (resident then {rss_before:.2f} GB, /proc/self/statm), {peak_after:.2f} GB after the "
          f"{args.steps + 2} steps: a step adds about {peak_after - rss_before:.2f} GB")
    if dev.type == "cuda":
        print(f"CUDA memory: {cuda_before:.2f} GB allocated after building the network and moving the batch, peak "
              f"{cuda_peak:.2f} GB over the {args.steps + 2} steps (max_memory_allocated)")
    names = {"e_per": "e_I^PER", "depth_probs": "depth distribution", "e_img_bev": "e_I^BEV",
             "e_lidar_bev": "e_L^BEV", "bev": "fused BEV"}
    print("outputs: " + ", ".join(f"{names.get(k, k)} ({k}) {v}" for k, v in whole["shapes"].items()))
    print(f"parameters with a non-zero gradient, per part: {whole['grads']}")
    load = os.getloadavg()
    print(f"load average at the end: {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}")
    write_json(args.json, "bench_embedding", dev, args, {
        "params": params, "load_s": t_load, "cross_check": check, "branches": branches,
        "sum_of_parts_s": {"forward": fwd_sum, "backward": bwd_sum},
        "best_step_s": {"forward": best["total_forward"], "backward": best["total_backward"]},
        "whole_step_no_cuts_s": {"forward": whole["total_forward"], "backward": whole["total_backward"]},
        "every_step_s": [r["total_forward"] + r["total_backward"] for r in runs],
        "peak_rss_gb": {"after_build": peak_before, "after_steps": peak_after}, "rss_before_gb": rss_before,
        "cuda_before_gb": cuda_before, "cuda_peak_gb": cuda_peak,
        "outputs": whole["shapes"], "grads": whole["grads"],
    })


if __name__ == "__main__":
    main()
