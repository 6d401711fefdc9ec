"""The paper-size camera branch on CPU (or CUDA): Swin-T at 256x704 x 6 cameras -> GeneralizedLSSFPN -> LSS
(dbound [1, 60, 0.5]: 118 bins, 0.3 m cells over [-54, 54]^2 downsampled to 180 x 180, 80 channels).

Cases, each in a fresh subprocess so that its peak resident memory is its own:

- ``synthetic``: random images, a synthetic six-camera ring (LSSTransform, no depth input);
- ``nuscenes``: the real nuScenes keyframe in ``../shared/data/mmdet3d_demo_nuscenes_sample``: the six
  1600x900 JPEGs resized by 0.48 and cropped to 256x704 as BEVFusion's test-time ImageAug3D does
  (with the matching ``img_aug_matrix``), the calibration from the info JSON, and the LIDAR_TOP sweep
  fed to DepthLSS (``depth_input=True``, as the NS-MAE authors' fork).

Each reports the forward time per part, the backward time (of a loss touching both ``e_bev`` and
``e_per``), and the peak resident set size (``resource.getrusage``: tracemalloc cannot see torch's
allocations) with the resident size before the timed steps. A warm-up step, then the best of
``TIMED_STEPS`` timed steps (a step takes tens of seconds on 2 cores).

With ``--device cuda`` the inputs and the modules are on the GPU, every part's timing is synchronised, and the
peak allocated CUDA memory (``torch.cuda.max_memory_allocated``) is reported beside the resident set size.

Run: ``.venv/bin/python benchmarks/bench_camera_encoder.py [--case synthetic|nuscenes] [--device cuda]
[--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _common import add_device_json_args, cuda_allocated_gb, cuda_peak_gb, device_name, reset_peak, sync, write_json

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"
IMAGE, FEATURE = (256, 704), (32, 88)
# BEVFusion's nuScenes geometry: 0.075 m voxels; LSS splats on 8 / 2 voxels = 0.3 m cells (xbound = ybound =
# [-54, 54, 0.3]) and downsamples them by 2 to the lidar branch's 180 x 180 grid.
GEOMETRY = dict(point_cloud_range=[-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], voxel_size=[0.075, 0.075, 0.2])
GRID = dict(geometry=GEOMETRY, bev_stride=8, zbound=[-10.0, 10.0, 20.0], dbound=[1.0, 60.0, 0.5])
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)  # ImageNet RGB, as BEVFusion
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
TIMED_STEPS = 2  # the best of two is reported (the machine is shared)


def _rss_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9  # ru_maxrss is in KiB on Linux


def _synthetic_inputs():
    torch.manual_seed(0)
    images = torch.randn(1, 6, 3, *IMAGE)
    k = torch.tensor([[560.0, 0.0, 351.5], [0.0, 560.0, 127.5], [0.0, 0.0, 1.0]]).expand(1, 6, 3, 3)
    c2l = torch.zeros(1, 6, 4, 4)
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for n in range(6):
        a = torch.tensor(np.pi / 3 * n)
        yaw = torch.tensor([[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]])
        c2l[0, n, :3, :3], c2l[0, n, :3, 3], c2l[0, n, 3, 3] = yaw @ base, torch.tensor([1.0, 0.0, 1.6]), 1.0
    return dict(images=images, cam_intrinsic=k, cam2lidar=c2l, img_aug_matrix=None, points=None)


def _nuscenes_inputs():
    import cv2

    from nsmae.structures import NUSCENES_CAMERAS

    info = json.loads((DATA / "n015-2018-07-24-11-22-45+0800.pkl.json").read_text())["data_list"][0]
    scale, crop = 0.48, (32, 176)  # BEVFusion test: resize 1600x900 -> 768x432, centre-crop x, bottom-crop y
    ida = np.eye(4)
    ida[0, 0] = ida[1, 1] = scale
    ida[:2, 3] = 0.5 * scale - 0.5 - np.array(crop)  # pixel centres: u' = s (u + 0.5) - 0.5 - crop
    images, ks, c2ls = [], [], []
    for cam in NUSCENES_CAMERAS:
        meta = info["images"][cam]
        img = cv2.cvtColor(cv2.imread(str(DATA / meta["img_path"])), cv2.COLOR_BGR2RGB)
        img = cv2.resize(img, (768, 432), interpolation=cv2.INTER_LINEAR)
        img = img[crop[1]:crop[1] + IMAGE[0], crop[0]:crop[0] + IMAGE[1]].astype(np.float32)
        images.append(((img - MEAN) / STD).transpose(2, 0, 1))
        ks.append(meta["cam2img"])
        c2ls.append(np.linalg.inv(np.array(meta["lidar2cam"])))
    points = np.fromfile(DATA / info["lidar_points"]["lidar_path"], dtype=np.float32).reshape(-1, 5)
    return dict(
        images=torch.from_numpy(np.stack(images))[None],
        cam_intrinsic=torch.tensor(ks, dtype=torch.float32)[None],
        cam2lidar=torch.tensor(np.stack(c2ls), dtype=torch.float32)[None],
        img_aug_matrix=torch.tensor(ida, dtype=torch.float32).expand(1, 6, 4, 4),
        points=[torch.from_numpy(points)],
    )


def _to(obj, device):
    """The inputs' tensors (and the tensors in lists) on ``device``; None stays None."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to(v, device) for v in obj]
    return obj


def run_case(case: str, device: str = "cpu") -> dict:
    from nsmae.models.encoders import SwinTransformer
    from nsmae.models.necks import GeneralizedLSSFPN
    from nsmae.models.view_transforms import LSSTransform

    dev = torch.device(device)
    inputs = _to(_nuscenes_inputs() if case == "nuscenes" else _synthetic_inputs(), dev)
    backbone = SwinTransformer()  # Swin-T, out_indices (1, 2, 3)
    neck = GeneralizedLSSFPN([192, 384, 768], 256, num_outs=3)
    vt = LSSTransform(256, 80, IMAGE, FEATURE, **GRID, downsample=2, depth_input=inputs["points"] is not None)
    modules = torch.nn.ModuleList([backbone, neck, vt]).train().to(dev)
    params = sum(p.numel() for p in modules.parameters())

    def clock() -> float:
        sync(dev)
        return time.perf_counter()

    def step(timed: bool) -> dict:
        modules.zero_grad(set_to_none=True)
        t = {}
        t0 = clock()
        feats = backbone(inputs["images"].flatten(0, 1))  # (B*N, 3, H, W) -> 3 maps
        t["encoder"] = clock() - t0
        t0 = clock()
        feats = neck(feats)
        t["neck"] = clock() - t0
        t0 = clock()
        out = vt(feats, inputs["cam_intrinsic"], inputs["cam2lidar"], inputs["img_aug_matrix"], None,
                 points=inputs["points"])
        t["lss"] = clock() - t0
        loss = out["e_bev"].square().mean() + out["e_per"].mean()
        t0 = clock()
        loss.backward()
        t["backward"] = clock() - t0
        t["shapes"] = {k: list(v.shape) for k, v in out.items()}
        if "sparse_depth" in out:
            t["depth_pixels_per_camera"] = (out["sparse_depth"][0, :, 0] > 0).flatten(1).sum(1).tolist()
        index = vt.cell_index(inputs["cam_intrinsic"], inputs["cam2lidar"], inputs["img_aug_matrix"])  # cached
        t["grid_cells_reached"] = torch.unique(index[index >= 0]).numel() / (vt.nx * vt.ny * vt.nz)
        t["frustum_points_in_grid"] = float((index >= 0).float().mean())
        return t

    step(False)  # warm-up (allocator, attention-mask caches)
    rss_before = _rss_gb()
    cuda_before = cuda_allocated_gb(dev)
    reset_peak(dev)
    runs = [step(True) for _ in range(TIMED_STEPS)]
    t = min(runs, key=lambda r: r["encoder"] + r["neck"] + r["lss"] + r["backward"])
    t.update(case=case, params=params, rss_before_gb=rss_before, peak_rss_gb=_peak_rss_gb(),
             geometry_cache=(vt.geometry_cache_hits, vt.geometry_cache_misses), device=str(dev))
    if dev.type == "cuda":
        t.update(cuda_before_gb=cuda_before, cuda_peak_gb=cuda_peak_gb(dev))
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=["synthetic", "nuscenes"], help="run one case in this process")
    add_device_json_args(parser)
    args = parser.parse_args()
    dev = torch.device(args.device)
    if args.case:
        r = run_case(args.case, args.device)
        write_json(args.json, "bench_camera_encoder", dev, args, [r])
        print(json.dumps(r))
        return
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.2f}"
          + (f", device {dev} {device_name(dev)}" if dev.type == "cuda" else ""))
    print("camera branch: Swin-T 256x704 x 6 cameras -> GeneralizedLSSFPN [192, 384, 768] -> 256 -> LSS "
          "(C 80, 118 depth bins, 360x360 -> 180x180 BEV), batch 1, train mode, float32\n")
    cases = ["synthetic"] + (["nuscenes"] if DATA.is_dir() else [])
    if not DATA.is_dir():
        print(f"(skipping the nuScenes case: {DATA} not found)")
    results = []
    for case in cases:
        proc = subprocess.run([sys.executable, __file__, "--case", case, "--device", args.device],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr[-4000:])
            raise SystemExit(f"bench_camera_encoder: the {case} case failed (exit {proc.returncode})")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        fwd = r["encoder"] + r["neck"] + r["lss"]
        print(f"[{case}] {'DepthLSS' if case == 'nuscenes' else 'LSS'}, {r['params'] / 1e6:.1f} M parameters")
        print(f"  forward {fwd:.2f} s (encoder {r['encoder']:.2f} s, neck {r['neck']:.2f} s, "
              f"LSS lift + splat {r['lss']:.2f} s), backward {r['backward']:.2f} s, "
              f"forward + backward {fwd + r['backward']:.2f} s")
        print(f"  resident memory: {r['rss_before_gb']:.2f} GB before the step, peak {r['peak_rss_gb']:.2f} GB")
        if "cuda_peak_gb" in r:
            print(f"  CUDA memory: {r['cuda_before_gb']:.2f} GB allocated before the step, peak "
                  f"{r['cuda_peak_gb']:.2f} GB (max_memory_allocated)")
        print(f"  outputs: {r['shapes']}")
        print(f"  frustum points inside the grid: {r['frustum_points_in_grid']:.1%}, 360x360 cells they reach: "
              f"{r['grid_cells_reached']:.1%}; geometry cache (hits, misses): {tuple(r['geometry_cache'])}")
        if "depth_pixels_per_camera" in r:
            print(f"  lidar depth pixels per camera: {r['depth_pixels_per_camera']}")
        write_json(args.json, "bench_camera_encoder", dev, args, results)  # after every case


if __name__ == "__main__":
    main()
