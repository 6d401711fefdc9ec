"""BEV pooling: nsmae's ``index_add_`` against the LSS paper's cumsum trick and ``scatter_add_``.

Pools P = 1M frustum points x C = 80 channels (float32) into a 180 x 180 grid (the BEVFusion camera
branch after downsampling: 1 x 6 cameras x 118 bins x 32 x 88 = 2M points before it), and reports

- forward and forward + backward time of each method, measured side by side in this run;
- float32 accuracy against a float64 pooling: the max per-cell relative error for positive features,
  and for signed features (BEVFusion's context features are a linear conv output) the max error over
  the cell's L1 mass (a signed sum may cancel to about zero);
- the fraction of the memory-bandwidth floor that ``bev_pool`` reaches: the bytes it must move
  (read the features and indices, write the grid; backward: write the feature gradient) divided by
  the copy bandwidth measured here (``Tensor.copy_`` of a same-size buffer), over the measured time.

The reference methods are written here:
- cumsum trick (LSS ``QuickCumsum``): sort the points by cell, cumulative sum, keep the last point of
  every cell, subtract the previous kept sum; backward hands each point its cell's gradient. Timed
  with the argsort inside (as LSS runs it) and with the order precomputed (as if cached with the
  geometry; the feature gather stays in).
- ``scatter_add_`` with the index expanded (a stride-0 view) over channels.

Run: ``.venv/bin/python benchmarks/bench_bev_pool.py [--device cuda] [--json FILE]`` (about a minute on 2 CPU
cores). On CUDA every timing is synchronised, and the peak allocated CUDA memory of each method is reported.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch
from _common import add_device_json_args, cuda_peak_gb, device_name, reset_peak, sync, write_json

from nsmae.ops.bev_pool import bev_pool

P, C, GRID = 1_000_000, 80, (180, 180)
REPS = 5
SLOW_REPS = 2  # the cumsum trick takes seconds per call


class QuickCumsum(torch.autograd.Function):
    """The cumsum trick of LSS (Philion & Fidler 2020) on points already sorted by cell ``ranks``."""

    @staticmethod
    def forward(ctx, x, ranks):
        x = x.cumsum(0)
        kept = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        kept[:-1] = ranks[1:] != ranks[:-1]
        x, ranks_kept = x[kept], ranks[kept]
        x = torch.cat((x[:1], x[1:] - x[:-1]))
        ctx.save_for_backward(kept)
        return x, ranks_kept

    @staticmethod
    def backward(ctx, grad_x, _grad_ranks):
        (kept,) = ctx.saved_tensors
        back = torch.cumsum(kept, 0)
        back[kept] -= 1
        return grad_x[back], None


def cumsum_pool(x, index, num_cells, order=None):
    order = index.argsort() if order is None else order
    out_vals, cells = QuickCumsum.apply(x[order], index[order])
    out = x.new_zeros(num_cells, x.shape[1])
    return out.index_put((cells,), out_vals)


def scatter_pool(x, index, num_cells):
    out = x.new_zeros(num_cells, x.shape[1])
    return out.scatter_add(0, index[:, None].expand(-1, x.shape[1]), x)


def _run(fn, backward: bool, feats, grad_out) -> float:
    x = feats.detach().requires_grad_(backward)
    sync(feats.device)
    t0 = time.perf_counter()
    out = fn(x)
    if backward:
        out.backward(grad_out)
    sync(feats.device)
    return time.perf_counter() - t0


def _best_times(methods, feats, grad_out) -> dict[str, tuple[float, float]]:
    """Best forward and forward+backward time of each method; the repetitions are interleaved across
    methods so that load from other processes on a shared machine hits them alike."""
    best = {name: [float("inf"), float("inf")] for name in methods}
    if feats.device.type == "cuda":  # one untimed call of each first: CUDA's lazy kernel loading, the allocator
        for fn in methods.values():
            for backward in (False, True):
                _run(fn, backward, feats, grad_out)
    for rep in range(REPS):
        for name, fn in methods.items():
            if rep >= SLOW_REPS and name.startswith("cumsum"):
                continue
            for k, backward in enumerate((False, True)):
                best[name][k] = min(best[name][k], _run(fn, backward, feats, grad_out))
    return {name: (f, fb) for name, (f, fb) in best.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_device_json_args(parser)
    args = parser.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)
    num_cells = GRID[0] * GRID[1]
    feats = torch.rand(P, C).to(dev)
    index = torch.randint(0, num_cells, (P,)).to(dev)
    order = index.argsort()
    grad_out = torch.randn(num_cells, C).to(dev)
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.2f}"
          + (f", device {dev} {device_name(dev)}" if dev.type == "cuda" else ""))
    print(f"bev pooling: {P:,} points x {C} channels (float32) -> {GRID[0]} x {GRID[1]} cells, best of {REPS} "
          f"({SLOW_REPS} for the "
          f"cumsum trick), interleaved\n")

    methods = {
        "nsmae bev_pool (index_add_)": lambda x: bev_pool(x, index, num_cells),
        "cumsum trick (argsort inside)": lambda x: cumsum_pool(x, index, num_cells),
        "cumsum trick (order cached)": lambda x: cumsum_pool(x, index, num_cells, order),
        "scatter_add_": lambda x: scatter_pool(x, index, num_cells),
    }
    # accuracy: positive features (relative error per cell) and signed features (error over the cell's
    # L1 mass, since a signed cell sum may cancel to ~0)
    signed = torch.randn(P, C).to(dev)
    ref_pos = bev_pool(feats.double(), index, num_cells)
    ref_signed = bev_pool(signed.double(), index, num_cells)
    mass = bev_pool(signed.double().abs(), index, num_cells)
    times = _best_times(methods, feats, grad_out)
    peaks = {}
    if dev.type == "cuda":  # each method's own forward + backward, the inputs already allocated
        for name, fn in methods.items():
            sync(dev)
            reset_peak(dev)
            _run(fn, True, feats, grad_out)
            peaks[name] = cuda_peak_gb(dev)
    rows = {}
    for name, fn in methods.items():
        fwd, fb = times[name]
        with torch.no_grad():
            err_pos = ((fn(feats).double() - ref_pos).abs() / ref_pos.abs()).max().item()
            err_signed = ((fn(signed).double() - ref_signed).abs() / mass).max().item()
        rows[name] = (fwd, fb, err_pos, err_signed)
    ours_f, ours_fb = rows["nsmae bev_pool (index_add_)"][:2]
    print(f"{'method':30s} {'forward':>9s} {'fwd+bwd':>9s} {'fwd+bwd / ours':>15s} {'fp32 err: positive':>19s} "
          f"{'signed':>9s}")
    for name, (fwd, fb, e_pos, e_signed) in rows.items():
        print(f"{name:30s} {fwd * 1e3:7.1f}ms {fb * 1e3:7.1f}ms {fb / ours_fb:14.2f}x {e_pos:19.2e} {e_signed:9.2e}")
    if peaks:
        print("peak allocated CUDA memory of one forward + backward: "
              + ", ".join(f"{name} {gb:.2f} GB" for name, gb in peaks.items()))

    # memory-bandwidth floor
    src = torch.rand(P, C).to(dev)
    dst = torch.empty_like(src)
    copy_t = min(_timed_copy(dst, src) for _ in range(5))
    bandwidth = 2 * src.numel() * 4 / copy_t  # bytes read + written per second
    fwd_bytes = P * C * 4 + P * 8 + num_cells * C * 4
    bwd_bytes = num_cells * C * 4 + P * 8 + P * C * 4  # read grad grid + index, write feature grad
    print(f"\ncopy bandwidth (read + write): {bandwidth / 1e9:.2f} GB/s")
    print(f"bev_pool forward moves {fwd_bytes / 1e6:.0f} MB: floor {fwd_bytes / bandwidth * 1e3:.1f} ms, "
          f"{fwd_bytes / bandwidth / ours_f:.0%} of the floor reached")
    fb_bytes = fwd_bytes + bwd_bytes
    print(f"bev_pool forward+backward moves {fb_bytes / 1e6:.0f} MB: floor {fb_bytes / bandwidth * 1e3:.1f} ms, "
          f"{fb_bytes / bandwidth / ours_fb:.0%} of the floor reached")
    write_json(args.json, "bench_bev_pool", dev, args, {
        "points": P, "channels": C, "grid": list(GRID),
        "methods": {name: {"forward_s": fwd, "forward_backward_s": fb, "fp32_rel_err_positive": e_pos,
                           "fp32_err_over_l1_signed": e_signed, "cuda_peak_gb": peaks.get(name)}
                    for name, (fwd, fb, e_pos, e_signed) in rows.items()},
        "copy_bandwidth_gb_s": bandwidth / 1e9,
        "forward_floor_fraction": fwd_bytes / bandwidth / ours_f,
        "forward_backward_floor_fraction": fb_bytes / bandwidth / ours_fb,
    })


def _timed_copy(dst, src) -> float:
    sync(src.device)
    t0 = time.perf_counter()
    dst.copy_(src)
    sync(src.device)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
