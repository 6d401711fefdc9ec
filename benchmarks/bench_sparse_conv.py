"""SECOND sparse encoder: ours (pure-PyTorch nsmae.ops.sparse) against the same encoder built from spconv 2.3.8.

Input: a synthetic lidar sweep (40 beams from -30 to +10 degrees, ray-cast
against a ground plane, parked cars and buildings, 2 cm range noise),
voxelised at the paper's 0.075 x 0.075 x 0.2 m in x, y in [-54, 54], z in
[-5, 3], so the voxels are clustered as real ones are (rings on the ground,
car and wall surfaces); a random subset of ``--voxels`` of them (40k by
default) is kept, 5 random input channels.

1. ``encoder``: forward + backward of :class:`~nsmae.models.lidar.SparseEncoder` in the paper config's layout
   (BEVFusion's nuScenes ``basicblock`` layout, channels 16-32-64-128, ``sparse_shape`` (41, 1440, 1440),
   output 256 x 180 x 180) against the same network built from spconv 2.3.8 modules
   (``spconv.pytorch`` ``SubMConv3d`` / ``SparseConv3d`` / ``SparseSequential``, the same ``indice_key`` sharing
   as mmdet3d's encoder: ``subm1`` .. ``subm4``, ``spconv1`` .. ``spconv3``, ``spconv_down2``) with OUR weights
   and norms copied in (both store the conv weight ``(C_out, kz, ky, kx, C_in)``: spconv 2.x's KRSC layout,
   coordinates ``(b, z, y, x)``), on the same voxels. Checked first: the output features at the same output
   coordinates, the BEV map, and the gradients of the input features and of every parameter (loss: the BEV map
   times a fixed random tensor). Timed: medians of interleaved repeats at each ``--threads`` count (1 and 2 by
   default; spconv's bundled OpenMP runtime is set to the same count).
2. ``real``: the same on the real nuScenes LIDAR_TOP sweep of ``../shared/data/mmdet3d_demo_nuscenes_sample``
   (when present), every voxel of it.
3. ``layers``: one ``SubMConv3d`` 32 -> 32 and one strided ``SparseConv3d`` 32 -> 64 (k 3, s 2, p 1), ours vs
   spconv's with the same weights, on the encoder's voxels (outputs compared).

spconv 2.3.8's CPU path needs two fixes, applied at run time by ``benchmarks/anchors.py`` (``patch_spconv_cpu``;
nothing on disk is changed):

- its conv backward (``spconv.pytorch.ops.indice_conv_backward``) calls ``get_current_stream()``, i.e.
  ``torch.cuda.current_stream()``, before it takes its CPU branch, so every backward raises "Torch not compiled
  with CUDA enabled" on a CPU-only torch: the stream getter is made to return 0 (the CPU branch never uses it);
- its CPU scatter-add (``SpconvOps.scatter_add_cpu``, ``GatherCPU::scatter_add`` in spconv/csrc/sparse/gather.py),
  used by the forward and the backward of every conv, declares the row pointers ``buf`` / ``out_ptr`` outside
  its OpenMP ``tv::kernel_1d`` lambda and captures them by reference: all threads share them, so with more than
  one OpenMP thread rows are added into other threads' rows (measured: the input gradient of one 32-channel
  SubMConv3d on 60k voxels off by up to 0.3, different every run, at 2 threads; exact at 1). The scatter-add is
  done with torch's ``index_add_`` on views of the same buffers instead.

Without spconv installed the spconv rows are skipped with a line saying so (``make bench-anchors``) and ours is
timed alone. Usage::

    python benchmarks/bench_sparse_conv.py [--voxels 40000] [--repeats 5] [--threads 1 2] [--device cuda]
        [--json FILE] [--quick]

``--quick``: 4000 voxels, 2 repeats, no real sweep: a smoke run.
"""

from __future__ import annotations

import argparse
import copy
import math
from pathlib import Path

import numpy as np
import torch
from _common import add_device_json_args, cuda_peak_gb, reset_peak, write_json
from anchors import (
    interleaved_times,
    machine_line,
    median,
    patch_spconv_cpu,
    skip_line,
    spconv_conv_from,
    spconv_encoder_from,
    spconv_omp_threads,
    spconv_own_scatter,
    try_import,
)

from nsmae.models.lidar import SparseEncoder
from nsmae.ops.sparse import SparseConv3d, SparseTensor, SubMConv3d
from nsmae.structures import Geometry

RANGE_LO = (-54.0, -54.0, -5.0)  # x, y, z
VOXEL = (0.075, 0.075, 0.2)
GEOMETRY = Geometry([*RANGE_LO, 54.0, 54.0, 3.0], VOXEL)  # BEVFusion's nuScenes grid
GRID_XYZ = GEOMETRY.grid_size  # (1440, 1440, 40)
SPARSE_SHAPE = GEOMETRY.sparse_shape  # (41, 1440, 1440) Z, Y, X: BEVFusion pads z to 41
ENCODER = dict(  # the paper config's (configs/bevfusion, BEVFusion's nuScenes) sparse encoder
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


def rel(a, b) -> float:
    """max |a - b| over max |b|."""
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30)).item()


def site_keys(indices, shape):
    """(V,) int64 keys of (V, 4) sites (b, z, y, x) in a (Z, Y, X) grid."""
    idx = indices.long()
    z, y, x = shape
    return ((idx[:, 0] * z + idx[:, 1]) * y + idx[:, 2]) * x + idx[:, 3]


def match_rows(idx_a, idx_b, shape):
    """Row order of b matching a's rows by (b, z, y, x), or None when the two site sets differ."""
    ka, kb = site_keys(idx_a, shape), site_keys(idx_b, shape)
    if ka.numel() != kb.numel():
        return None
    oa, ob = ka.argsort(), kb.argsort()
    if not torch.equal(ka[oa], kb[ob]):
        return None
    perm = torch.empty_like(oa)
    perm[oa] = ob
    return perm  # b[perm] lines up with a


class Runner:
    """Forward + backward of one encoder on fixed inputs; the loss is ``(bev * probe).sum()``."""

    def __init__(self, kind, net, feats, sites, probe):
        self.kind, self.net, self.feats, self.sites, self.probe = kind, net, feats, sites, probe
        if kind == "spconv":
            self.sites = sites.int()

    def bev(self, x):
        if self.kind == "ours":
            return self.net(x, self.sites, 1)
        dense = self.net(x, self.sites, 1).dense()  # (B, C, Z', Y', X')
        b, c, z, y, w = dense.shape
        return dense.reshape(b, c * z, y, w)

    def __call__(self):
        self.net.zero_grad(set_to_none=True)
        x = self.feats.detach().requires_grad_(True)
        bev = self.bev(x)
        (bev * self.probe).sum().backward()
        return bev.detach(), x.grad


def run_once(kind, net, feats, sites, probe) -> dict:
    """One forward + backward: conv_out's sparse output (sites, features), the BEV map and every gradient."""
    captured = {}
    hook = net.conv_out.register_forward_hook(lambda m, a, out: captured.__setitem__("out", out))
    try:
        bev, grad_x = Runner(kind, net, feats, sites, probe)()
    finally:
        hook.remove()
    out = captured["out"]
    return {"sites": out.indices.detach(), "features": out.features.detach(), "bev": bev, "grad_x": grad_x,
            "grads": [(name, p.grad.detach().clone()) for name, p in net.named_parameters()]}


def compare_runs(a, b, shape) -> dict:
    """b against a: same output sites, features at them, BEV map, gradients (max |b - a| / max |a|)."""
    perm = match_rows(a["sites"], b["sites"], shape)
    out = {"output_sites": (len(a["sites"]), len(b["sites"])), "same_output_sites": perm is not None,
           "features": rel(b["features"][perm], a["features"]) if perm is not None else float("nan"),
           "bev": rel(b["bev"], a["bev"]), "grad_input": rel(b["grad_x"], a["grad_x"])}
    if len(a["grads"]) != len(b["grads"]):
        raise RuntimeError(f"{len(a['grads'])} vs {len(b['grads'])} parameters")
    worst, worst_name = 0.0, ""
    for (name, ga), (_, gb) in zip(a["grads"], b["grads"]):
        if ga.shape != gb.shape:
            raise RuntimeError(f"parameter {name}: {tuple(ga.shape)} vs {tuple(gb.shape)}")
        e = rel(gb, ga)
        if e > worst:
            worst, worst_name = e, name
    out.update(params=len(a["grads"]), grad_params=worst, grad_params_worst=worst_name)
    return out


def check_encoder(ours, feats, sites, probe) -> dict:
    """spconv against ours in float32 and in float64 (nets rebuilt from copies of ours), and each float32 run
    against its float64 run (what float32 rounding alone does to this network)."""
    runs = {}
    for dtype in (torch.float32, torch.float64):
        mine = copy.deepcopy(ours).to(dtype)
        theirs = spconv_encoder_from(mine)
        args = (feats.to(dtype), sites, probe.to(dtype))
        runs["ours", dtype] = run_once("ours", mine, *args)
        runs["spconv", dtype] = run_once("spconv", theirs, *args)
    shape = ours.output_shape
    return {"spconv_vs_ours_float32": compare_runs(runs["ours", torch.float32], runs["spconv", torch.float32], shape),
            "spconv_vs_ours_float64": compare_runs(runs["ours", torch.float64], runs["spconv", torch.float64], shape),
            "ours_float32_vs_float64": compare_runs(runs["ours", torch.float64], runs["ours", torch.float32], shape),
            "spconv_float32_vs_float64": compare_runs(runs["spconv", torch.float64], runs["spconv", torch.float32],
                                                      shape)}


def print_check(check):
    c = check["spconv_vs_ours_float32"]
    print(f"  check ({'same' if c['same_output_sites'] else 'DIFFERENT'} {c['output_sites'][0]} output sites; "
          f"max |diff| / max |reference| of the features at them, the BEV map, the input-feature gradient, the "
          f"worst of the {c['params']} parameter gradients):")
    for key, label in [("spconv_vs_ours_float64", "spconv vs ours, float64"),
                       ("spconv_vs_ours_float32", "spconv vs ours, float32"),
                       ("ours_float32_vs_float64", "ours float32 vs float64"),
                       ("spconv_float32_vs_float64", "spconv float32 vs float64")]:
        c = check[key]
        same = "" if c["same_output_sites"] else " DIFFERENT SITES"
        print(f"    {label:27s} features {c['features']:.1e}, BEV {c['bev']:.1e}, d input {c['grad_input']:.1e}, "
              f"d params {c['grad_params']:.1e} ({c['grad_params_worst']}){same}")


def set_threads(n, have_spconv):
    torch.set_num_threads(n)
    if have_spconv:
        spconv_omp_threads(n)


def _own_scatter(runner):
    def run():
        with spconv_own_scatter():
            return runner()
    return run


def time_encoders(label, ours, theirs, feats, sites, probe, threads, repeats, dev, have_spconv) -> dict:
    report = {}
    for n in threads:
        rows = {"ours": Runner("ours", ours, feats, sites, probe)}
        if theirs is not None:
            rows["spconv"] = Runner("spconv", theirs, feats, sites, probe)
            if n == 1 and dev.type == "cpu":  # spconv's own scatter-add cannot race at one thread: time it too
                rows["spconv own scatter"] = _own_scatter(rows["spconv"])
        if dev.type == "cpu":
            set_threads(n, have_spconv)
        reset_peak(dev)
        times = interleaved_times(rows, repeats, warmup=1, device=dev)
        med = {name: median(ts) for name, ts in times.items()}
        entry = {name: {"median_s": med[name], "times_s": times[name]} for name in rows}
        line = f"  {label}, {n} thread{'s' if n > 1 else ''}: ours {med['ours']:.3f} s"
        if "spconv" in med:
            entry["spconv_over_ours"] = med["spconv"] / med["ours"]
            line += f", spconv {med['spconv']:.3f} s, spconv / ours {med['spconv'] / med['ours']:.2f}x"
        if "spconv own scatter" in med:
            entry["spconv_own_scatter_over_ours"] = med["spconv own scatter"] / med["ours"]
            line += (f"; spconv with its own scatter-add (fix 2 off, exact at 1 thread) {med['spconv own scatter']:.3f}"
                     f" s, {entry['spconv_own_scatter_over_ours']:.2f}x")
        if dev.type == "cuda":
            entry["cuda_peak_gb"] = cuda_peak_gb(dev)
        print(line + f" (median of {repeats} interleaved)")
        report[str(n)] = entry
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--voxels", type=int, default=40000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=None,
                    help="torch (and spconv OpenMP) thread counts to time at (default on the CPU: 1 2)")
    ap.add_argument("--quick", action="store_true", help="4000 voxels, 2 repeats, no real sweep: a smoke run")
    add_device_json_args(ap)
    args = ap.parse_args()
    dev = torch.device(args.device)
    threads = args.threads or ([1, 2] if dev.type == "cpu" else [torch.get_num_threads()])
    if args.quick:
        args.voxels, args.repeats = 4000, 2
    torch.manual_seed(0)
    have_spconv = try_import("spconv.pytorch") is not None
    if dev.type == "cpu":
        set_threads(threads[0], have_spconv)
    print(machine_line(dev))
    if have_spconv and dev.type == "cpu":
        fixes = patch_spconv_cpu()
        print("spconv CPU fixes applied at run time (see the header): " + "; ".join(fixes))
    elif not have_spconv:
        print(skip_line("spconv rows", "spconv 2.3.8"))
    if args.quick:
        print("--quick: a smoke run at a small size; the timings are not the benchmark's")

    points = synthetic_sweep()
    sites = voxel_sites(points, VOXEL, GRID_XYZ, args.voxels).to(dev)
    feats = torch.randn(len(sites), 5).to(dev)
    report = {"points": len(points), "voxels": len(sites), "sparse_shape": list(SPARSE_SHAPE), "threads": threads,
              "quick": args.quick}
    print(f"sweep: {len(points)} points -> {len(sites)} voxels in {SPARSE_SHAPE} (Z, Y, X)")

    # 1. the encoder
    ours = SparseEncoder(5, GEOMETRY, **ENCODER).to(dev).train()
    theirs = spconv_encoder_from(ours).to(dev).train() if have_spconv else None
    probe = torch.randn(1, ours.out_channels, *ours.output_shape[1:], generator=torch.Generator().manual_seed(1))
    probe = probe.to(dev)
    print(f"\n[encoder] forward + backward, paper layout (basicblock, 16-32-64-128, output "
          f"{ours.out_channels} x {ours.output_shape[1]} x {ours.output_shape[2]}), {len(sites)} voxels")
    if theirs is not None:
        report["encoder_check"] = check_encoder(ours, feats, sites, probe)
        print_check(report["encoder_check"])
    report["encoder"] = time_encoders("encoder", ours, theirs, feats, sites, probe, threads, args.repeats, dev,
                                      have_spconv)

    # 2. the real nuScenes sweep
    sample = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"
    found = sorted(sample.glob("*LIDAR_TOP*.pcd.bin")) if sample.is_dir() and not args.quick else []
    if found:
        pts = torch.from_numpy(np.fromfile(found[0], dtype=np.float32).reshape(-1, 5))
        real_sites = voxel_sites(pts[:, :3], VOXEL, GRID_XYZ).to(dev)
        real_feats = torch.randn(len(real_sites), 5).to(dev)
        print(f"\n[real] nuScenes LIDAR_TOP sweep, {len(pts)} points -> {len(real_sites)} voxels")
        report["real"] = {"points": len(pts), "voxels": len(real_sites)}
        if theirs is not None:
            report["real"]["check"] = check_encoder(ours, real_feats, real_sites, probe)
            print_check(report["real"]["check"])
        report["real"]["times"] = time_encoders("real sweep", ours, theirs, real_feats, real_sites, probe,
                                                threads, args.repeats, dev, have_spconv)

    # 3. single layers on the encoder's voxels
    if dev.type == "cpu":
        set_threads(threads[0], have_spconv)
    print(f"\n[layers] forward + backward on the {len(sites)} voxels, grid {SPARSE_SHAPE}, "
          f"{threads[0]} thread{'s' if threads[0] > 1 else ''} (median of {args.repeats} interleaved)")
    c = 32
    x_feats = torch.randn(len(sites), c).to(dev).requires_grad_(True)
    spc = try_import("spconv.pytorch")
    isites = sites.int()
    report["layers"] = {}
    for name, layer in [("SubMConv3d 32->32 k3", SubMConv3d(c, c, 3, bias=False, indice_key="a")),
                        ("SparseConv3d 32->64 k3 s2 p1", SparseConv3d(c, 64, 3, stride=2, padding=1, bias=False,
                                                                     indice_key="b"))]:
        layer = layer.to(dev)
        rows = {"ours": lambda layer=layer: layer(SparseTensor(x_feats, sites, SPARSE_SHAPE, 1))}
        entry = {}
        if have_spconv:
            twin = spconv_conv_from(layer).to(dev)
            rows["spconv"] = lambda twin=twin: twin(spc.SparseConvTensor(x_feats, isites, list(SPARSE_SHAPE), 1))
            with torch.no_grad():
                a, b = rows["ours"](), rows["spconv"]()
                perm = match_rows(a.indices, b.indices, a.spatial_shape)
                entry["features_rel_err"] = rel(b.features[perm], a.features) if perm is not None else float("nan")

        def fb(fn):
            def run():
                x_feats.grad = None
                fn().features.square().sum().backward()
            return run

        times = interleaved_times({k: fb(fn) for k, fn in rows.items()}, args.repeats, warmup=1, device=dev)
        med = {k: median(ts) for k, ts in times.items()}
        line = f"  {name:30s} ours {med['ours'] * 1e3:8.1f} ms"
        if "spconv" in med:
            line += (f"  spconv {med['spconv'] * 1e3:8.1f} ms  spconv / ours {med['spconv'] / med['ours']:5.2f}x  "
                     f"(outputs: max |diff| / max |ours| {entry['features_rel_err']:.1e})")
            entry["spconv_over_ours"] = med["spconv"] / med["ours"]
        print(line)
        entry.update({k: {"median_s": v, "times_s": times[k]} for k, v in med.items()})
        report["layers"][name] = entry

    if have_spconv:
        print("\nratios (spconv time / ours, forward + backward; > 1: ours is faster):")
        for n, e in report["encoder"].items():
            extra = ""
            if "real" in report:
                extra = f", real sweep {report['real']['times'][n]['spconv_over_ours']:.2f}x"
            own = e.get("spconv_own_scatter_over_ours")
            own = f" (spconv with its own scatter-add: {own:.2f}x)" if own is not None else ""
            print(f"  {n} thread{'s' if n != '1' else ''}: encoder {e['spconv_over_ours']:.2f}x{own}{extra}")
        print("  layers (" + f"{threads[0]} thread): " + ", ".join(
            f"{name} {e['spconv_over_ours']:.2f}x" for name, e in report["layers"].items()))
    write_json(args.json, "bench_sparse_conv", dev, args, report)


if __name__ == "__main__":
    main()
