"""BEV pooling: nsmae's ``bev_pool`` against plain ``index_add_`` / ``scatter_add_`` (the fair anchors), LSS's cumsum.

Pools P = 1M frustum points x C = 80 channels (float32) into a 180 x 180 grid (the BEVFusion camera
branch after downsampling: 1 x 6 cameras x 118 bins x 32 x 88 = 2M points before it), and reports

- forward and forward + backward time of each row, all measured side by side in this run with the same
  number of repeats, interleaved (the order rotated every repeat), medians; ratio = row / ours;
- float32 accuracy against a float64 pooling: the max per-cell relative error for positive features,
  and for signed features (BEVFusion's context features are a linear conv output) the max error over
  the cell's L1 mass (a signed sum may cancel to about zero);
- the fraction of the memory-bandwidth floor that ``bev_pool`` reaches: the bytes it must move
  (read the features and indices, write the grid; backward: write the feature gradient) divided by
  the copy bandwidth measured here (``Tensor.copy_`` of a 256 MB buffer), over the measured time.

Rows (the anchors are written here; torch has them built in):
- ``ours``: :func:`nsmae.ops.bev_pool.bev_pool` (the public op: bounds handling + ``index_add_``);
- ``index_add_``: ``zeros(num_cells, C).index_add_(0, index, x)``, the bare call (no bounds handling);
- ``scatter_add_``: the same with ``scatter_add`` and the index expanded (a stride-0 view) over channels;
- cumsum trick (LSS ``QuickCumsum``): sort the points by cell, cumulative sum, keep the last point of
  every cell, subtract the previous kept sum; backward hands each point its cell's gradient. Timed
  with the argsort inside (as LSS runs it) and with the order precomputed (as if cached with the
  geometry; the feature gather stays in).

Run: ``.venv/bin/python benchmarks/bench_bev_pool.py [--repeats 7] [--threads N] [--device cuda] [--json FILE]
[--quick]`` (about two minutes on one CPU core; ``--quick``: 100k points x 16 channels, 3 repeats, a smoke
run). On CUDA every timing is synchronised, and the peak allocated CUDA memory of each row is reported.
"""

from __future__ import annotations

import argparse

import torch
from _common import add_device_json_args, cuda_peak_gb, reset_peak, sync, write_json
from anchors import copy_bandwidth, interleaved_times, machine_line, median

from nsmae.ops.bev_pool import bev_pool

P, C, GRID = 1_000_000, 80, (180, 180)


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


def index_add_pool(x, index, num_cells):
    return x.new_zeros(num_cells, x.shape[1]).index_add(0, index, x)


def _call(fn, backward: bool, feats, grad_out):
    x = feats.detach().requires_grad_(backward)
    out = fn(x)
    if backward:
        out.backward(grad_out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats of every row (median)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="100k points x 16 channels, 3 repeats: a smoke run")
    add_device_json_args(parser)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    points, channels, repeats = (100_000, 16, 3) if args.quick else (P, C, args.repeats)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    num_cells = GRID[0] * GRID[1]
    feats = torch.rand(points, channels).to(dev)
    index = torch.randint(0, num_cells, (points,)).to(dev)
    order = index.argsort()
    grad_out = torch.randn(num_cells, channels).to(dev)
    print(machine_line(dev))
    print(f"bev pooling: {points:,} points x {channels} channels (float32) -> {GRID[0]} x {GRID[1]} cells; every row "
          f"{repeats} timed repeats (forward, forward + backward), interleaved, medians"
          + (" -- --quick: a smoke run, not the benchmark's size" if args.quick else "") + "\n")

    methods = {
        "ours: bev_pool": lambda x: bev_pool(x, index, num_cells),
        "index_add_": lambda x: index_add_pool(x, index, num_cells),
        "scatter_add_": lambda x: scatter_pool(x, index, num_cells),
        "cumsum trick (argsort inside)": lambda x: cumsum_pool(x, index, num_cells),
        "cumsum trick (order cached)": lambda x: cumsum_pool(x, index, num_cells, order),
    }
    fns = {}
    for name, fn in methods.items():
        fns[(name, "fwd")] = lambda fn=fn: _call(fn, False, feats, grad_out)
        fns[(name, "fb")] = lambda fn=fn: _call(fn, True, feats, grad_out)
    times = interleaved_times(fns, repeats, warmup=1, device=dev)
    med = {key: median(ts) for key, ts in times.items()}
    peaks = {}
    if dev.type == "cuda":  # each row's own forward + backward, the inputs already allocated
        for name, fn in methods.items():
            sync(dev)
            reset_peak(dev)
            _call(fn, True, feats, grad_out)
            peaks[name] = cuda_peak_gb(dev)

    # accuracy: positive features (relative error per cell) and signed features (error over the cell's
    # L1 mass, since a signed cell sum may cancel to ~0)
    signed = torch.randn(points, channels).to(dev)
    ref_pos = index_add_pool(feats.double(), index, num_cells)
    ref_signed = index_add_pool(signed.double(), index, num_cells)
    mass = index_add_pool(signed.double().abs(), index, num_cells)
    rows = {}
    for name, fn in methods.items():
        with torch.no_grad():
            err_pos = ((fn(feats).double() - ref_pos).abs() / ref_pos.abs()).nan_to_num(0.0).max().item()
            err_signed = ((fn(signed).double() - ref_signed).abs() / mass).nan_to_num(0.0).max().item()
        rows[name] = (med[(name, "fwd")], med[(name, "fb")], err_pos, err_signed)
    ours_f, ours_fb = rows["ours: bev_pool"][:2]
    print(f"{'row':30s} {'forward':>9s} {'fwd+bwd':>9s} {'fwd / ours':>11s} {'fwd+bwd / ours':>15s} "
          f"{'fp32 err: positive':>19s} {'signed':>9s}")
    for name, (fwd, fb, e_pos, e_signed) in rows.items():
        print(f"{name:30s} {fwd * 1e3:7.1f}ms {fb * 1e3:7.1f}ms {fwd / ours_f:10.2f}x {fb / ours_fb:14.2f}x "
              f"{e_pos:19.2e} {e_signed:9.2e}")
    if peaks:
        print("peak allocated CUDA memory of one forward + backward: "
              + ", ".join(f"{name} {gb:.2f} GB" for name, gb in peaks.items()))

    # memory-bandwidth floor
    bandwidth = copy_bandwidth(dev)
    fwd_bytes = points * channels * 4 + points * 8 + num_cells * channels * 4
    bwd_bytes = num_cells * channels * 4 + points * 8 + points * channels * 4  # read grad grid + index, write grad
    fb_bytes = fwd_bytes + bwd_bytes
    print(f"\ncopy bandwidth (read + write): {bandwidth / 1e9:.2f} GB/s")
    print(f"bev_pool forward moves {fwd_bytes / 1e6:.0f} MB: floor {fwd_bytes / bandwidth * 1e3:.1f} ms, "
          f"{fwd_bytes / bandwidth / ours_f:.0%} of the floor reached")
    print(f"bev_pool forward+backward moves {fb_bytes / 1e6:.0f} MB: floor {fb_bytes / bandwidth * 1e3:.1f} ms, "
          f"{fb_bytes / bandwidth / ours_fb:.0%} of the floor reached")
    others = ", ".join(f"{name} {fb / ours_fb:.2f}x" for name, (_, fb, _, _) in rows.items()
                       if name != "ours: bev_pool")
    print(f"\nratios (row time / ours, forward + backward; > 1: ours is faster): {others}")
    write_json(args.json, "bench_bev_pool", dev, args, {
        "points": points, "channels": channels, "grid": list(GRID), "repeats": repeats, "quick": args.quick,
        "methods": {name: {"forward_s": fwd, "forward_backward_s": fb, "forward_times_s": times[(name, "fwd")],
                           "forward_backward_times_s": times[(name, "fb")], "fwd_bwd_over_ours": fb / ours_fb,
                           "fp32_rel_err_positive": e_pos, "fp32_err_over_l1_signed": e_signed,
                           "cuda_peak_gb": peaks.get(name)}
                    for name, (fwd, fb, e_pos, e_signed) in rows.items()},
        "copy_bandwidth_gb_s": bandwidth / 1e9,
        "forward_floor_fraction": fwd_bytes / bandwidth / ours_f,
        "forward_backward_floor_fraction": fb_bytes / bandwidth / ours_fb,
    })


if __name__ == "__main__":
    main()
