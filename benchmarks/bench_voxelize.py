"""Voxelisation: nsmae.ops.voxelize against spconv 2.3.8's ``PointToVoxel`` and a NumPy ``np.unique`` version.

Workload: one 120k-point sweep (x, y, z, intensity, time lag) spread like a
32/64-beam lidar (dense near the sensor, sparse far away) in the paper's grid,
[-54, 54] x [-54, 54] x [-5, 3] m at 0.075 x 0.075 x 0.2 m (1440 x 1440 x 40),
K = 10 points per voxel, up to 120k voxels. Rows, on the same points with the same voxel size, range, K and
maximum number of voxels:

- ``ours``: :func:`nsmae.ops.voxelize.voxelize` (the public op);
- ``spconv``: ``spconv.pytorch.utils.PointToVoxel`` (CPU: a dense hash table over the grid, built once outside
  the timing as spconv's users build it; each call clears and fills its voxel buffers). Skipped, with a line
  saying so, where spconv is not installed (``make bench-anchors``);
- ``numpy``: the same hard voxelisation with ``np.unique`` (written below).

Outputs compared before timing: the voxel set (coordinates), the points kept per voxel (the set of point rows
of every voxel, order-free, and the counts) and whether the voxel order is the same; ours must equal the NumPy
reference exactly (the run fails otherwise), spconv's differences are counted and printed. Timing: medians of
interleaved repeats (the order rotated every repeat); ratios = row time / ours.
Run: ``python benchmarks/bench_voxelize.py [--device cuda] [--threads 1] [--repeats 11] [--json FILE]
[--quick]`` (``--quick``: 20k points, 5 repeats, a smoke run). On a CPU shared with other jobs, torch's
intra-op threads can wait on each other for far longer than the work takes; ``--threads 1`` measures the
kernels alone.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _common import write_json
from anchors import interleaved_times, machine_line, median, skip_line, try_import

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


def canonical(voxels, coords, num_points, grid_xyz):
    """Order-free form of a voxelisation: voxel keys sorted, each voxel's point rows sorted (padding last)."""
    v = np.asarray(voxels, dtype=np.float32)
    c = np.asarray(coords).astype(np.int64)  # (V, 3) z, y, x
    n = np.asarray(num_points).astype(np.int64)
    nx, ny = grid_xyz[0], grid_xyz[1]
    key = (c[:, 0] * ny + c[:, 1]) * nx + c[:, 2]
    o = np.argsort(key, kind="stable")
    v, key, n = v[o], key[o], n[o]
    bits = np.ascontiguousarray(v[..., :2]).view(np.int32).astype(np.int64)  # x, y bit patterns
    row_key = (bits[..., 0] << 32) | (bits[..., 1] & 0xFFFFFFFF)
    row_key = np.where(np.arange(v.shape[1])[None] < n[:, None], row_key, np.iinfo(np.int64).max)
    v = np.take_along_axis(v, np.argsort(row_key, axis=1, kind="stable")[..., None], axis=1)
    return key, n, v


def compare(a, b, grid_xyz) -> dict:
    """How two (voxels, coords, num_points) results differ."""
    ka, na, va = canonical(*a, grid_xyz)
    kb, nb, vb = canonical(*b, grid_xyz)
    same_set = ka.shape == kb.shape and np.array_equal(ka, kb)
    out = {"voxels": (len(ka), len(kb)), "same_voxel_set": bool(same_set),
           "only_in_first": int(np.setdiff1d(ka, kb).size), "only_in_second": int(np.setdiff1d(kb, ka).size),
           "same_order": bool(len(a[1]) == len(b[1]) and np.array_equal(np.asarray(a[1]), np.asarray(b[1])))}
    common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    same_n = na[ia] == nb[ib]
    same_pts = same_n & (va[ia] == vb[ib]).all(axis=(1, 2))
    out.update(common_voxels=int(common.size), same_counts=int(same_n.sum()), same_point_sets=int(same_pts.sum()))
    out["identical"] = bool(same_set and out["same_point_sets"] == len(ka))
    return out


def describe(name, c) -> str:
    if c["identical"]:
        return (f"{name}: same {c['voxels'][0]} voxels, same points in every voxel"
                + (", same order" if c["same_order"] else ", other voxel order"))
    return (f"{name}: {c['voxels'][0]} vs {c['voxels'][1]} voxels ({c['only_in_first']} / {c['only_in_second']} only "
            f"in one), of the {c['common_voxels']} common ones {c['same_point_sets']} with the same point set and "
            f"{c['same_counts']} with the same count")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--quick", action="store_true", help="20k points, 5 repeats: a smoke run")
    ap.add_argument("--json", metavar="FILE", help="also write the results to this JSON file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = 5 if args.quick else args.repeats
    pts = sweep(20_000 if args.quick else 120_000)
    tp = torch.from_numpy(pts).to(args.device)
    dev = torch.device(args.device)
    grid_xyz = [int(round((RANGE[i + 3] - RANGE[i]) / VOXEL[i])) for i in range(3)]
    print(machine_line(dev) + f" | numpy {np.__version__}")

    rows = {"ours": lambda: voxelize(tp, VOXEL, RANGE, K, MAX_VOXELS)}
    utils = try_import("spconv.pytorch.utils")
    if utils is not None:
        gen = utils.PointToVoxel(vsize_xyz=VOXEL, coors_range_xyz=RANGE, num_point_features=pts.shape[1],
                                 max_num_voxels=MAX_VOXELS, max_num_points_per_voxel=K, device=dev)
        rows["spconv"] = lambda: gen(tp)
    else:
        print(skip_line("spconv PointToVoxel row", "spconv 2.3.8"))
    rows["numpy"] = lambda: numpy_voxelize(pts, VOXEL, RANGE, K, MAX_VOXELS)

    results = {name: [np.asarray(x.cpu()) if isinstance(x, torch.Tensor) else x for x in fn()]
               for name, fn in rows.items()}
    checks = {name: compare(results["ours"], res, grid_xyz) for name, res in results.items() if name != "ours"}
    print(f"points {len(pts)}, voxels {len(results['ours'][0])}, grid {' x '.join(map(str, grid_xyz))} (x, y, z), "
          f"K {K}, max voxels {MAX_VOXELS}")
    for name, c in checks.items():
        print("ours vs " + describe(name, c))

    times = interleaved_times(rows, repeats, warmup=1, device=dev)
    med = {name: median(ts) for name, ts in times.items()}
    print(f"\n{'row':8s} {'time':>10s} {'row / ours':>11s}   (median of {repeats} interleaved repeats"
          + ("; --quick: a smoke run" if args.quick else "") + ")")
    for name in rows:
        print(f"{name:8s} {med[name] * 1e3:8.2f}ms {med[name] / med['ours']:10.2f}x")
    print("ratios (row time / ours; > 1: ours is faster): "
          + ", ".join(f"{name} {med[name] / med['ours']:.2f}x" for name in rows if name != "ours"))
    write_json(args.json, "bench_voxelize", dev, args, {
        "points": len(pts), "voxels": len(results["ours"][0]), "k": K, "max_voxels": MAX_VOXELS, "quick": args.quick,
        "rows": {name: {"median_s": med[name], "times_s": times[name], "over_ours": med[name] / med["ours"]}
                 for name in rows},
        "checks_vs_ours": checks,
    })
    if not checks["numpy"]["identical"]:
        raise SystemExit("ours and the NumPy reference disagree (see above)")


if __name__ == "__main__":
    main()
