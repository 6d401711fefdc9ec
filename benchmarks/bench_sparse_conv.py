"""Speed of our pure-PyTorch sparse conv (nsmae.ops.sparse) against dense Conv3d, side by side.

Input: a synthetic lidar sweep (40 beams from -30 to +10 degrees, ray-cast
against a ground plane, parked cars and buildings, 2 cm range noise),
voxelised at the paper's 0.075 x 0.075 x 0.2 m in x, y in [-54, 54], z in
[-5, 3], so the voxels are clustered as real ones are (rings on the ground,
car and wall surfaces); a random subset of ``--voxels`` of them (40k by
default) is kept.

1. ``encoder``: forward + backward of the SECOND / VoxelNet
   :class:`~nsmae.models.lidar.SparseEncoder` in BEVFusion's nuScenes layout
   (basic blocks, channels 16-32-64-128, output 256 x 180 x 180) at the full
   grid 41 x 1440 x 1440, against the same network built from dense
   ``nn.Conv3d`` (written below) on a grid ``--dense-factor`` times coarser in x
   and y (the full grid would need ~90 GB per 16-channel activation), fed the
   same sweep voxelised at the coarser size. Ratio = dense time / ours.
2. ``real``: the same encoder on the real nuScenes LIDAR_TOP sweep of
   ``../shared/data/mmdet3d_demo_nuscenes_sample`` (when present), mean-VFE
   voxels at the paper geometry.
3. ``layers``: single layers on the coarse grid, where both run on the same
   input: ``SubMConv3d`` 32 -> 32 and a strided ``SparseConv3d`` 32 -> 64
   against ``F.conv3d`` on the densified input (the dense result read at the
   active sites must agree: the max difference is printed).

Timings are the minimum and the median over ``--repeats`` runs after one
warm-up, on the CPU (or on ``--device cuda``, synchronised around every run,
with the peak allocated CUDA memory of each part), with the machine and the load
average printed; ratios use the minima. On a shared machine the median can be far above the minimum: a
multi-threaded run waits for its second thread at every op (hundreds per
layer here) whenever another process holds a core; ``--threads 1`` avoids that.
Usage::

    python benchmarks/bench_sparse_conv.py [--voxels 40000] [--repeats 3] [--dense-factor 8] [--device cuda]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from _common import add_device_json_args, cuda_peak_gb, device_name, reset_peak, sync, write_json
from torch import nn

from nsmae.models.lidar import SparseEncoder
from nsmae.ops.sparse import SparseConv3d, SparseTensor, SubMConv3d
from nsmae.structures import Geometry

RANGE_LO = (-54.0, -54.0, -5.0)  # x, y, z
VOXEL = (0.075, 0.075, 0.2)
GEOMETRY = Geometry([*RANGE_LO, 54.0, 54.0, 3.0], VOXEL)  # BEVFusion's nuScenes grid
GRID_XYZ = GEOMETRY.grid_size  # (1440, 1440, 40)
SPARSE_SHAPE = GEOMETRY.sparse_shape  # (41, 1440, 1440) Z, Y, X: BEVFusion pads z to 41
ENCODER = dict(
    encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128)),
    encoder_paddings=((0, 0, 1), (0, 0, 1), (0, 0, (0, 1, 1)), (0, 0)),
    block_type="basicblock",
    output_channels=128,
)


def synthetic_sweep(beams: int = 40, azimuths: int = 2600, cars: int = 40, buildings: int = 12, seed: int = 0):
    """(P, 3) lidar points: rays from the origin hitting the ground (z = -1.8), cars and buildings."""
    g = torch.Generator().manual_seed(seed)
    el, az = torch.meshgrid(
        torch.linspace(math.radians(-30), math.radians(10), beams),
        torch.arange(azimuths) * (2 * math.pi / azimuths),
        indexing="ij",
    )
    d = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1).reshape(-1, 3).double()  # (R, 3)

    def ring(n, r0, r1):
        a = torch.rand(n, generator=g) * 2 * math.pi
        r = r0 + (r1 - r0) * torch.rand(n, generator=g)
        return a.cos() * r, a.sin() * r

    cx, cy = ring(cars, 4, 44)
    bx, by = ring(buildings, 30, 50)
    centre = torch.cat([
        torch.stack([cx, cy, torch.full((cars,), -1.0)], 1),
        torch.stack([bx, by, torch.full((buildings,), 2.2)], 1),
    ]).double()
    half = torch.cat([
        torch.tensor([2.25, 0.95, 0.8]).expand(cars, 3),
        torch.stack([3 + 5 * torch.rand(buildings, generator=g), 3 + 5 * torch.rand(buildings, generator=g),
                     torch.full((buildings,), 4.0)], 1),
    ]).double()
    inv = 1 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t1, t2 = (centre - half)[None] * inv[:, None], (centre + half)[None] * inv[:, None]  # (R, M, 3) slab test
    t_in, t_out = torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)
    t_box = torch.where((t_out >= t_in) & (t_in > 0), t_in, torch.full_like(t_in, math.inf)).amin(-1)
    t_ground = torch.where(d[:, 2] < 0, -1.8 / d[:, 2].clamp(max=-1e-9), torch.full_like(t_box, math.inf))
    t = torch.minimum(t_box, t_ground)
    t = t + 0.02 * torch.randn(t.shape, generator=g, dtype=t.dtype)
    keep = t < 80
    return (d[keep] * t[keep, None]).float()


def voxel_sites(points, voxel, grid_xyz, num_voxels=None, seed=0):
    """Unique (V, 4) sites (b=0, z, y, x) of the points, optionally a random subset of num_voxels."""
    idx = ((points - torch.tensor(RANGE_LO)) / torch.tensor(voxel)).floor().long()  # (P, 3) x, y, z
    idx = idx[((idx >= 0) & (idx < torch.tensor(grid_xyz))).all(1)]
    nx, ny = grid_xyz[0], grid_xyz[1]
    keys = torch.unique((idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0])
    if num_voxels is not None:
        if keys.numel() < num_voxels:
            raise SystemExit(f"the sweep has only {keys.numel()} voxels, fewer than --voxels {num_voxels}")
        keys = keys[torch.randperm(keys.numel(), generator=torch.Generator().manual_seed(seed))[:num_voxels]]
    zyx = torch.stack([keys // (nx * ny), (keys // nx) % ny, keys % nx], 1)
    return torch.cat([torch.zeros(len(zyx), 1, dtype=torch.long), zyx], 1)


# ---------------------------------------------------------------- dense reference network
class DenseBasicBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv3d(c, c, 3, padding=1, bias=False), nn.BatchNorm3d(c)
        self.conv2, self.bn2 = nn.Conv3d(c, c, 3, padding=1, bias=False), nn.BatchNorm3d(c)

    def forward(self, x):
        return F.relu(self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))) + x)


def conv_bn_relu(c_in, c_out, k, s, p):
    return nn.Sequential(nn.Conv3d(c_in, c_out, k, stride=s, padding=p, bias=False), nn.BatchNorm3d(c_out), nn.ReLU())


class DenseEncoder(nn.Module):
    """The SparseEncoder's basic-block layout with dense Conv3d (submanifold convs become 'same' convs)."""

    def __init__(self, in_channels, encoder_channels, encoder_paddings, output_channels, **_):
        super().__init__()
        layers = [conv_bn_relu(in_channels, 16, 3, 1, 1)]
        c = 16
        for i, (chans, pads) in enumerate(zip(encoder_channels, encoder_paddings)):
            for j, (c_out, pad) in enumerate(zip(chans, pads)):
                if j == len(chans) - 1 and i != len(encoder_channels) - 1:
                    layers.append(conv_bn_relu(c, c_out, 3, 2, pad))
                else:
                    layers.append(DenseBasicBlock(c_out))
                c = c_out
        layers.append(conv_bn_relu(c, output_channels, (3, 1, 1), (2, 1, 1), 0))
        self.net = nn.Sequential(*layers)

    def forward(self, grid):
        out = self.net(grid)  # (B, C, Z', Y', X')
        b, c, z, y, x = out.shape
        return out.reshape(b, c * z, y, x)


# ------------------------------------------------------------------------------- timing
def timed(fn, repeats, device="cpu"):
    """(min, median) seconds over ``repeats`` runs after one warm-up (synchronised on CUDA)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def fwd_bwd(model, *inputs):
    def run():
        model.zero_grad(set_to_none=True)
        model(*inputs).square().mean().backward()
    return run


def densify(features, sites, shape):
    grid = torch.zeros(1, *shape, features.shape[1], device=features.device, dtype=features.dtype)
    grid[sites[:, 0], sites[:, 1], sites[:, 2], sites[:, 3]] = features
    return grid.permute(0, 4, 1, 2, 3).contiguous()  # (1, C, Z, Y, X)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--voxels", type=int, default=40000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dense-factor", type=int, default=8, help="coarsening in x and y of the dense grid")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    add_device_json_args(ap)
    args = ap.parse_args()
    dev = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"machine: {platform.platform()} | processor: {platform.processor() or platform.machine()} | "
          f"torch {torch.__version__} | threads {torch.get_num_threads()} | load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}"
          + (f" | device {dev} {device_name(dev)}" if dev.type == "cuda" else ""))

    points = synthetic_sweep()
    sites = voxel_sites(points, VOXEL, GRID_XYZ, args.voxels)
    feats = torch.randn(len(sites), 5)
    report = {"points": len(points), "voxels": len(sites), "sparse_shape": list(SPARSE_SHAPE)}
    f = args.dense_factor
    coarse_voxel = (VOXEL[0] * f, VOXEL[1] * f, VOXEL[2])
    coarse_xyz = (GRID_XYZ[0] // f, GRID_XYZ[1] // f, GRID_XYZ[2])
    coarse_shape = (SPARSE_SHAPE[0], coarse_xyz[1], coarse_xyz[0])
    coarse_sites = voxel_sites(points, coarse_voxel, coarse_xyz)
    report.update(coarse_shape=list(coarse_shape), coarse_voxels=len(coarse_sites))
    print(f"sweep: {len(points)} points -> {len(sites)} voxels in {SPARSE_SHAPE} (Z, Y, X); "
          f"coarse grid {coarse_shape}: {len(coarse_sites)} voxels")

    # 1. the encoder
    ours = SparseEncoder(5, GEOMETRY, **ENCODER).to(dev)
    feats, sites = feats.to(dev), sites.to(dev)
    reset_peak(dev)
    t_ours = timed(fwd_bwd(ours, feats, sites, 1), args.repeats, dev)
    peak_ours = cuda_peak_gb(dev)
    with torch.no_grad():
        bev = ours(feats, sites, 1)
    dense = DenseEncoder(5, **ENCODER).to(dev)
    grid = densify(torch.randn(len(coarse_sites), 5).to(dev), coarse_sites.to(dev), coarse_shape)
    reset_peak(dev)
    t_dense = timed(fwd_bwd(dense, grid), max(1, args.repeats - 1), dev)
    peak_dense = cuda_peak_gb(dev)
    with torch.no_grad():
        dense_bev = dense(grid)
    print("\n[encoder] forward + backward, BEVFusion basic-block layout, channels 16-32-64-128 (min / median)")
    print(f"  ours  sparse, grid {SPARSE_SHAPE}, {len(sites)} voxels -> {tuple(bev.shape)}: "
          f"{t_ours[0]:7.3f} / {t_ours[1]:7.3f} s")
    print(f"  dense Conv3d, grid {coarse_shape} ({f * f}x fewer cells) -> {tuple(dense_bev.shape)}: "
          f"{t_dense[0]:7.3f} / {t_dense[1]:7.3f} s")
    print(f"  ratio dense / ours: {t_dense[0] / t_ours[0]:.2f}x (the dense run has {f * f}x fewer cells)")
    if dev.type == "cuda":
        print(f"  peak allocated CUDA memory: ours {peak_ours:.2f} GB, dense {peak_dense:.2f} GB")
    report["encoder"] = {
        "ours": {"min_s": t_ours[0], "median_s": t_ours[1], "output": list(bev.shape), "cuda_peak_gb": peak_ours},
        "dense": {"min_s": t_dense[0], "median_s": t_dense[1], "output": list(dense_bev.shape),
                  "cuda_peak_gb": peak_dense},
        "ratio_dense_over_ours": t_dense[0] / t_ours[0],
    }

    # 2. the real nuScenes sweep
    sample = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"
    found = sorted(sample.glob("*LIDAR_TOP*.pcd.bin")) if sample.is_dir() else []
    if found:
        pts = torch.from_numpy(np.fromfile(found[0], dtype=np.float32).reshape(-1, 5))
        real_sites = voxel_sites(pts[:, :3], VOXEL, GRID_XYZ)
        real_feats = torch.randn(len(real_sites), 5).to(dev)
        reset_peak(dev)
        t_real = timed(fwd_bwd(ours, real_feats, real_sites.to(dev), 1), args.repeats, dev)
        print(f"\n[real] nuScenes LIDAR_TOP sweep, {len(pts)} points -> {len(real_sites)} voxels: "
              f"forward + backward {t_real[0]:.3f} / {t_real[1]:.3f} s (min / median)")
        report["real"] = {"points": len(pts), "voxels": len(real_sites), "min_s": t_real[0], "median_s": t_real[1],
                          "cuda_peak_gb": cuda_peak_gb(dev)}

    # 3. single layers on the coarse grid, same input for both
    print(f"\n[layers] forward + backward (min) on grid {coarse_shape}, {len(coarse_sites)} active sites, same input")
    c = 32
    x_feats = torch.randn(len(coarse_sites), c).to(dev).requires_grad_(True)
    coarse_sites = coarse_sites.to(dev)
    x_grid = densify(x_feats.detach(), coarse_sites, coarse_shape).requires_grad_(True)
    report["layers"] = {}
    for name, layer, kw in [
        ("SubMConv3d 32->32 k3", SubMConv3d(c, c, 3, bias=False), dict(padding=1)),
        ("SparseConv3d 32->64 k3 s2 p1", SparseConv3d(c, 64, 3, stride=2, padding=1, bias=False),
         dict(stride=2, padding=1)),
    ]:
        layer = layer.to(dev)
        w = layer.weight.detach().permute(0, 4, 1, 2, 3).contiguous().requires_grad_(True)

        def run_sparse(layer=layer):
            out = layer(SparseTensor(x_feats, coarse_sites, coarse_shape, 1))
            out.features.square().sum().backward()
            return out

        def run_dense(w=w, kw=kw):
            F.conv3d(x_grid, w, **kw).square().sum().backward()

        t_s = timed(run_sparse, args.repeats, dev)[0]
        t_d = timed(run_dense, args.repeats, dev)[0]
        with torch.no_grad():
            out = layer(SparseTensor(x_feats, coarse_sites, coarse_shape, 1))
            ref = F.conv3d(x_grid, w, **kw).permute(0, 2, 3, 4, 1)  # (1, Z', Y', X', C)
            idx = out.indices
            err = (out.features - ref[idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]]).abs().max().item()
        print(f"  {name:30s} ours {t_s * 1e3:8.1f} ms  dense {t_d * 1e3:8.1f} ms  ratio dense / ours "
              f"{t_d / t_s:6.2f}x  (max |diff| at active sites {err:.1e})")
        report["layers"][name] = {"ours_min_s": t_s, "dense_min_s": t_d, "ratio_dense_over_ours": t_d / t_s,
                                  "max_abs_diff": err}
    write_json(args.json, "bench_sparse_conv", dev, args, report)


if __name__ == "__main__":
    main()
