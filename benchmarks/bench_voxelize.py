"""Voxelisation speed: nsmae.ops.voxelize (torch, one sort on an int32 key) vs a NumPy ``np.unique`` version.

Workload: one 120k-point sweep (x, y, z, intensity, time lag) spread like a
32/64-beam lidar (dense near the sensor, sparse far away) in the paper's grid,
[-54, 54] x [-54, 54] x [-5, 3] m at 0.075 x 0.075 x 0.2 m (1440 x 1440 x 40),
K = 10 points per voxel, up to 120k voxels. Both produce the same voxels (checked),
in first-point order; the two are timed alternately (median of the repeats).
Run: ``python benchmarks/bench_voxelize.py [--device cuda] [--threads 1] [--json FILE]``. On a
CPU shared with other jobs, torch's intra-op threads can wait on each other
for far longer than the work takes; ``--threads 1`` measures the kernels alone.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch
from _common import write_json

from nsmae.ops.voxelize import voxelize

RANGE = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
VOXEL = [0.075, 0.075, 0.2]
K, MAX_VOXELS = 10, 120_000


def sweep(n: int = 120_000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.minimum(rng.exponential(12.0, n) + 1.5, 70.0)
    az = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(-2.0, 1.0, n)
    pts = np.stack([r * np.cos(az), r * np.sin(az), z, rng.uniform(0, 1, n), np.zeros(n)], axis=1)
    return pts.astype(np.float32)


def numpy_voxelize(points: np.ndarray, voxel_size, pc_range, k: int, max_voxels: int):
    """Reference: the same hard voxelisation with ``np.unique`` (first-point order, first K points per voxel)."""
    lo, vs = np.asarray(pc_range[:3]), np.asarray(voxel_size)
    grid = np.round((np.asarray(pc_range[3:]) - lo) / vs).astype(np.int64)
    cell = np.floor((points[:, :3].astype(np.float64) - lo) / vs).astype(np.int64)
    inside = ((cell >= 0) & (cell < grid)).all(axis=1)
    idx = np.flatnonzero(inside)
    cell = cell[idx]
    key = (cell[:, 2] * grid[1] + cell[:, 1]) * grid[0] + cell[:, 0]
    _, first, inverse, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    by_first = np.argsort(first)[:max_voxels]
    slot = np.full(len(first), -1)
    slot[by_first] = np.arange(len(by_first))
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.empty(len(idx), np.int64)
    rank[order] = np.arange(len(idx)) - np.repeat(starts, counts)
    s = slot[inverse]
    keep = (s >= 0) & (rank < k)
    voxels = np.zeros((len(by_first), k, points.shape[1]), points.dtype)
    voxels[s[keep], rank[keep]] = points[idx[keep]]
    coords = cell[first[by_first]][:, ::-1]
    return voxels, coords, np.minimum(counts[by_first], k)


def timeit_pair(fa, fb, repeats: int) -> tuple[float, float]:
    """Median seconds of ``fa`` and ``fb``, run alternately so that machine load hits both alike."""
    fa(), fb()  # warm-up
    ta, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fa()
        t1 = time.perf_counter()
        fb()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    return float(np.median(ta)), float(np.median(tb))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--json", metavar="FILE", help="also write the results to this JSON file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    pts = sweep()
    tp = torch.from_numpy(pts).to(args.device)

    def ours():
        out = voxelize(tp, VOXEL, RANGE, K, MAX_VOXELS)
        if tp.is_cuda:
            torch.cuda.synchronize()
        return out

    v, c, n = ours()
    rv, rc, rn = numpy_voxelize(pts, VOXEL, RANGE, K, MAX_VOXELS)
    assert np.array_equal(c.cpu().numpy(), rc) and np.array_equal(n.cpu().numpy(), rn)
    assert np.array_equal(v.cpu().numpy(), rv)
    t_ours, t_ref = timeit_pair(ours, lambda: numpy_voxelize(pts, VOXEL, RANGE, K, MAX_VOXELS), args.repeats)
    dev = torch.cuda.get_device_name() if tp.is_cuda else "cpu"
    print(f"machine: {platform.processor() or platform.machine()}, torch threads {torch.get_num_threads()}, "
          f"device {dev}, torch {torch.__version__}, numpy {np.__version__}")
    print(f"points {len(pts)}, voxels {len(v)}, grid 1440 x 1440 x 40, K {K}")
    print(f"nsmae.ops.voxelize : {t_ours * 1e3:8.2f} ms (median of {args.repeats})")
    print(f"numpy np.unique    : {t_ref * 1e3:8.2f} ms")
    print(f"speed-up           : {t_ref / t_ours:8.2f} x")
    write_json(args.json, "bench_voxelize", tp.device, args, {
        "points": len(pts), "voxels": len(v), "k": K, "max_voxels": MAX_VOXELS, "nsmae_voxelize_s": t_ours,
        "numpy_unique_s": t_ref, "speedup": t_ref / t_ours, "same_voxels_as_numpy": True,
    })


if __name__ == "__main__":
    main()
