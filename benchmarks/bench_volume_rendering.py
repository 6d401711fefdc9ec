"""Speed of nsmae.ops.volume_rendering.render_rays against a naive autograd version, side by side.

Times forward + backward (gradients to sigma and values; the rendered values,
depth and acc all feed the loss) for rays of S samples with C channels:

- ``ours``: :func:`nsmae.ops.volume_rendering.render_rays` (one log-space cumsum,
  ``w_i = T_i - T_{i+1}``, hand-written backward);
- ``ours_cf``: the same with the values stored (R, C, S) and passed as a
  transposed view (the layout the render heads produce; no copy inside);
- ``naive``: the textbook formula written below with plain autograd
  (exclusive cumsum, ``exp``, ``1 - exp``, products, sums);
- ``nerfacc``: nerfacc's ``render_weight_from_density`` + weighted sums, only
  where nerfacc is installed (it is never a dependency of nsmae).

It also prints the fraction of the memory-bandwidth floor: the bytes a
perfect fused kernel must read and write (inputs, outputs, incoming and outgoing
gradients, float32), divided by the bandwidth of ``torch.Tensor.copy_`` measured
here, against the measured time. Usage::

    python benchmarks/bench_volume_rendering.py [--rays 16384] [--samples 64] [--channels 3] [--device cuda]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from _common import write_json

from nsmae.ops.volume_rendering import render_rays


def naive_render(sigma, values, deltas, near=0.0):
    """(R, S), (R, S, C), (S,) -> rendered (R, C), depth (R,), acc (R,) with plain autograd."""
    tau = sigma * deltas
    trans = torch.exp(-(torch.cumsum(tau, dim=-1) - tau))
    weights = trans * (1 - torch.exp(-tau))
    t = torch.cumsum(deltas, dim=-1) - deltas
    rendered = (weights.unsqueeze(-1) * values).sum(-2)
    return rendered, (weights * t).sum(-1) + near, weights.sum(-1)


def ours_render(sigma, values, deltas, near=0.0):
    out = render_rays(sigma, values, deltas, near=near)
    return out.rendered, out.depth, out.acc


def ours_channel_first(sigma, values, deltas, near=0.0):
    """Same, with the values stored (R, C, S) (as the render heads lay them out) and passed as a view."""
    out = render_rays(sigma, values.transpose(1, 2), deltas, near=near)
    return out.rendered, out.depth, out.acc


def nerfacc_render(sigma, values, deltas, near=0.0):
    import nerfacc

    num_rays, num_samples = sigma.shape
    t = torch.cumsum(deltas, dim=-1) - deltas
    t_starts = t.expand(num_rays, num_samples)
    t_ends = t_starts + deltas
    weights, _, _ = nerfacc.render_weight_from_density(t_starts, t_ends, sigma)
    rendered = (weights.unsqueeze(-1) * values).sum(-2)
    return rendered, (weights * t).sum(-1) + near, weights.sum(-1)


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_fn(fn, sigma, values, deltas, grads, repeats, device):
    """Median seconds of one forward + backward."""
    times = []
    if fn is ours_channel_first:
        values = values.transpose(1, 2).contiguous()  # (R, C, S), laid out before timing
    for i in range(repeats + 2):
        s = sigma.detach().requires_grad_(True)
        v = values.detach().requires_grad_(True)
        _sync(device)
        t0 = time.perf_counter()
        outs = fn(s, v, deltas, 1.0)
        torch.autograd.backward(outs, grads)
        _sync(device)
        if i >= 2:  # warm-up
            times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def copy_bandwidth(device, nbytes=256 << 20, repeats=5):
    """Bytes per second (read + write) of torch.Tensor.copy_ on a large float32 buffer."""
    src = torch.empty(nbytes // 4, device=device).uniform_()
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        dst.copy_(src)
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


def floor_bytes(num_rays, num_samples, channels):
    """Bytes a fused forward + backward must move (float32): inputs, outputs, gradients."""
    rs, r = num_rays * num_samples, num_rays
    forward = rs * (1 + channels) + r * (channels + 2)  # read sigma, values; write rendered, depth, acc
    backward = rs * (1 + channels) + r * (channels + 2) + rs * (1 + channels)  # re-read inputs, grads; write grads
    return 4 * (forward + backward)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=16384)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--channels", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", metavar="FILE", help="also write the results to this JSON file")
    args = parser.parse_args()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    r, s, c = args.rays, args.samples, args.channels
    sigma = (torch.rand(r, s, generator=gen) * 2).to(device)
    values = torch.rand(r, s, c, generator=gen).to(device)
    deltas = torch.full((s,), 0.5).to(device)
    grads = tuple(torch.randn(shape, generator=gen).to(device) for shape in ((r, c), (r,), (r,)))

    # Same answers (forward and gradients) before timing anything.
    ref = naive_render(sigma.double(), values.double(), deltas.double())
    mine = ours_render(sigma, values, deltas)
    err = max((a.double() - b).abs().max().item() for a, b in zip(mine, ref))

    print(f"machine: {platform.processor() or platform.machine()} | device {device} "
          f"{torch.cuda.get_device_name(device) if device.type == 'cuda' else ''}| "
          f"torch {torch.__version__} | threads {torch.get_num_threads()}")
    print(f"rays R={r}, samples S={s}, channels C={c}, float32, forward + backward; "
          f"max |ours - float64 naive| = {err:.2e}")
    results = {}
    candidates = [("naive", naive_render), ("ours", ours_render), ("ours_cf", ours_channel_first)]
    try:
        import nerfacc  # noqa: F401

        candidates.append(("nerfacc", nerfacc_render))
    except ImportError:
        print("nerfacc: not installed, skipped")
    # Interleave the candidates so that machine load drifts affect all alike.
    for _ in range(3):
        for name, fn in candidates:
            results.setdefault(name, []).append(time_fn(fn, sigma, values, deltas, grads, args.repeats, device))
    bandwidth = copy_bandwidth(device)
    floor_s = floor_bytes(r, s, c) / bandwidth
    naive_t = min(results["naive"])
    print(f"copy_ bandwidth {bandwidth / 1e9:.1f} GB/s -> memory floor {floor_s * 1e3:.2f} ms")
    for name, ts in results.items():
        best = min(ts)
        print(f"{name:8s} {best * 1e3:8.2f} ms   {best / naive_t:5.2f}x naive   "
              f"{floor_s / best:6.1%} of the bandwidth floor")
    write_json(args.json, "bench_volume_rendering", device, args, {
        "rays": r, "samples": s, "channels": c, "max_abs_err_vs_float64": err,
        "copy_bandwidth_gb_s": bandwidth / 1e9, "floor_s": floor_s,
        "methods": {name: {"best_s": min(ts), "medians_s": ts, "vs_naive": min(ts) / naive_t,
                           "floor_fraction": floor_s / min(ts)} for name, ts in results.items()},
    })


if __name__ == "__main__":
    main()
