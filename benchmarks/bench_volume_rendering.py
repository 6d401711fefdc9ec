"""Volume rendering: nsmae.ops.volume_rendering.render_rays against nerfacc 0.5.3 and the best naive form.

Forward + backward of R rays x S samples with C channels (float32; default 16384 x 64 at C = 3 and C = 32), the
rendered values, depth and opacity all feeding the loss (random incoming gradients), gradients to ``sigma`` and
to the values. Rows, side by side in one run:

- ``ours``: :func:`nsmae.ops.volume_rendering.render_rays` (public op, whatever it is today);
- ``nerfacc``: nerfacc 0.5.3's torch path on dense rays, as its own ``nerfacc.rendering`` composes it:
  ``render_weight_from_density(t_starts, t_ends, sigmas)`` (``exp(-exclusive_sum(sigma dt))`` and
  ``1 - exp(-sigma dt)``), then ``accumulate_along_rays(weights, values)``, ``(weights, None)`` for the opacity
  and ``(weights, t_starts[..., None])`` for the depth (nerfacc's depth uses the sample mid-points and divides by
  the opacity; here it uses the starts, undivided, to compute the same quantity as ours). Skipped, with a line
  saying so, where nerfacc is not installed (``make bench-anchors``);
- ``naive``: the best plain-autograd form: one log-space cumsum for the exclusive transmittance,
  ``w = T (1 - exp(-sigma delta))``, the weighted sum of the values as one ``torch.bmm`` (no (R, S, C)
  temporary), depth ``w @ t``, opacity ``w.sum(-1)``.

Layout (the render heads'): ``plugin/nsmae/models/renderers/perspective.py`` lays the radiance out
``(rays, C, D)`` contiguous and hands ``render_rays`` the ``(rays, D, C)`` transposed view (``values_rays``); the
BEV head does the same. Every row here gets the values stored ``(R, C, S)`` contiguous, as that view (nerfacc's
``accumulate_along_rays`` reads ``(R, S, C)``), and ``sigma`` as a contiguous ``(R, S)``; the value gradients are
compared in the stored layout.

Checks: every row's outputs AND its gradients w.r.t. ``sigma`` and the values against a float64 evaluation of the
same formula (the naive form in float64), as the max abs error over the max abs reference value.

Timing: medians of interleaved repeats (the rows alternate, the order rotated every repeat, after warm-up
rounds). Ratios: anchor time / ours. Bandwidth floor: the bytes a perfect fused forward + backward must move
(read sigma and the values, write rendered / depth / opacity; backward: read the incoming gradients, read sigma
and the values again, write both gradients; float32) over the copy bandwidth of ``Tensor.copy_`` measured in the
same run; "of the floor" = floor time / measured time. Usage::

    python benchmarks/bench_volume_rendering.py [--rays 16384] [--samples 64] [--channels 3 32] [--repeats 15]
        [--threads N] [--device cuda] [--json FILE] [--quick]

``--quick``: 2048 rays x 32 samples, 5 repeats (a smoke run; its timings mean little).
"""

from __future__ import annotations

import argparse

import torch
from _common import write_json
from anchors import copy_bandwidth, machine_line, median, skip_line, try_import
from anchors import interleaved_times as timed_rows

from nsmae.ops.volume_rendering import render_rays


def naive_render(sigma, values_cf, deltas, t, near):
    """(R, S), (R, C, S), (S,), (S,) -> rendered (R, C), depth (R,), acc (R,): the best plain-autograd form."""
    tau = sigma * deltas
    trans = torch.exp(tau - torch.cumsum(tau, dim=-1))  # exclusive: exp(-sum_{j<i} tau_j)
    weights = trans * -torch.expm1(-tau)
    rendered = torch.bmm(values_cf, weights.unsqueeze(-1)).squeeze(-1)  # (R, C, S) @ (R, S, 1)
    return rendered, weights @ t + near, weights.sum(-1)


def naive_render_cl(sigma, values_cl, deltas, t, near):
    """The naive form on values stored (R, S, C) contiguous, its own best layout: bmm (R, 1, S) @ (R, S, C)."""
    tau = sigma * deltas
    trans = torch.exp(tau - torch.cumsum(tau, dim=-1))
    weights = trans * -torch.expm1(-tau)
    rendered = torch.bmm(weights.unsqueeze(1), values_cl).squeeze(1)
    return rendered, weights @ t + near, weights.sum(-1)


def ours_render_cl(sigma, values_cl, deltas, t, near):
    out = render_rays(sigma, values_cl, deltas, near=near, t=t)
    return out.rendered, out.depth, out.acc


CHANNEL_LAST = {naive_render_cl, ours_render_cl}  # rows whose values are stored (R, S, C) contiguous


def ours_render(sigma, values_cf, deltas, t, near):
    out = render_rays(sigma, values_cf.transpose(1, 2), deltas, near=near, t=t)
    return out.rendered, out.depth, out.acc


def nerfacc_render(sigma, values_cf, deltas, t, near):
    import nerfacc

    num_rays, num_samples = sigma.shape
    t_starts = t.expand(num_rays, num_samples)
    t_ends = (t + deltas).expand(num_rays, num_samples)
    weights, _trans, _alphas = nerfacc.render_weight_from_density(t_starts, t_ends, sigma)
    rendered = nerfacc.accumulate_along_rays(weights, values_cf.transpose(1, 2))  # (R, S, C) view
    acc = nerfacc.accumulate_along_rays(weights, None)
    depth = nerfacc.accumulate_along_rays(weights, t_starts[..., None])
    return rendered, depth.squeeze(-1) + near, acc.squeeze(-1)


def forward_backward(fn, sigma, values_cf, deltas, t, near, grads, values_cl=None):
    """Outputs and the gradients w.r.t. sigma and the values (returned in the (R, C, S) layout). A row of
    CHANNEL_LAST gets ``values_cl``, the same values stored (R, S, C), made before any timing."""
    s = sigma.detach().requires_grad_(True)
    cl = fn in CHANNEL_LAST
    v = (values_cl if cl else values_cf).detach().requires_grad_(True)
    outs = fn(s, v, deltas, t, near)
    torch.autograd.backward(outs, grads)
    return outs, s.grad, (v.grad.transpose(1, 2) if cl else v.grad)


def rel_err(x, ref) -> float:
    return ((x.double() - ref).abs().max() / ref.abs().max().clamp_min(1e-30)).item()


def floor_bytes(num_rays, num_samples, channels, itemsize=4):
    """Bytes a fused forward + backward must move: inputs and outputs, incoming and outgoing gradients."""
    inputs = num_rays * num_samples * (1 + channels)  # sigma, values
    outputs = num_rays * (channels + 2)  # rendered, depth, acc
    forward = inputs + outputs
    backward = outputs + inputs + inputs  # read incoming gradients, re-read sigma and values, write their grads
    return itemsize * (forward + backward)


def run_case(rows, r, s, c, repeats, device, bandwidth):
    gen = torch.Generator().manual_seed(c)
    sigma = (torch.rand(r, s, generator=gen) * 2).to(device)
    values_cf = torch.rand(r, c, s, generator=gen).to(device)  # stored (R, C, S): the render heads' layout
    values_cl = values_cf.transpose(1, 2).contiguous()  # the same values stored (R, S, C), for the *-cl rows
    deltas = torch.full((s,), 0.5).to(device)
    t = torch.cumsum(deltas, 0) - deltas
    near = 1.0
    grads = tuple(torch.randn(shape, generator=gen).to(device) for shape in ((r, c), (r,), (r,)))

    ref_outs, ref_gs, ref_gv = forward_backward(
        naive_render, sigma.double(), values_cf.double(), deltas.double(), t.double(), near,
        tuple(g.double() for g in grads))
    errors = {}
    for name, fn in rows.items():
        outs, gs, gv = forward_backward(fn, sigma, values_cf, deltas, t, near, grads, values_cl)
        errors[name] = {
            "forward": max(rel_err(o, ref) for o, ref in zip(outs, ref_outs)),
            "grad_sigma": rel_err(gs, ref_gs),
            "grad_values": rel_err(gv, ref_gv),
        }
        del outs, gs, gv
    del ref_outs, ref_gs, ref_gv

    fns = {name: (lambda fn=fn: forward_backward(fn, sigma, values_cf, deltas, t, near, grads, values_cl))
           for name, fn in rows.items()}
    times = timed_rows(fns, repeats, warmup=2, device=device)
    med = {name: median(ts) for name, ts in times.items()}
    floor_s = floor_bytes(r, s, c) / bandwidth

    print(f"\nR = {r} rays x S = {s} samples x C = {c} channels, float32, forward + backward "
          f"(median of {repeats} interleaved repeats); bandwidth floor {floor_s * 1e3:.2f} ms "
          f"({floor_bytes(r, s, c) / 1e6:.0f} MB)")
    print(f"  {'row':8s} {'fwd+bwd':>10s} {'row / ours':>11s} {'of floor':>9s}   "
          f"{'err vs float64: fwd':>20s} {'d sigma':>9s} {'d values':>9s}")
    for name in rows:
        e = errors[name]
        print(f"  {name:8s} {med[name] * 1e3:8.2f}ms {med[name] / med['ours']:10.2f}x {floor_s / med[name]:8.1%}   "
              f"{e['forward']:20.1e} {e['grad_sigma']:9.1e} {e['grad_values']:9.1e}")
    return {
        "rays": r, "samples": s, "channels": c, "floor_s": floor_s, "floor_bytes": floor_bytes(r, s, c),
        "rows": {name: {"median_s": med[name], "times_s": times[name], "over_ours": med[name] / med["ours"],
                        "floor_fraction": floor_s / med[name], "rel_err_vs_float64": errors[name]}
                 for name in rows},
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=16384)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--channels", type=int, nargs="+", default=[3, 32])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="2048 rays x 32 samples, 5 repeats: a smoke run")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", metavar="FILE", help="also write the results to this JSON file")
    args = parser.parse_args()
    if args.quick:
        args.rays, args.samples, args.repeats = 2048, 32, 5
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    print(machine_line(device))
    print("values stored (R, C, S) contiguous and passed as the (R, S, C) view (the render heads' layout); "
          "sigma (R, S) contiguous; the *-cl rows get the values stored (R, S, C) instead")
    rows = {"ours": ours_render}
    if try_import("nerfacc") is not None:
        rows["nerfacc"] = nerfacc_render
    else:
        print(skip_line("nerfacc row", "nerfacc 0.5.3"))
    rows["naive"] = naive_render
    rows["naive-cl"] = naive_render_cl  # the naive form with the values in its own best layout
    rows["ours-cl"] = ours_render_cl
    bandwidth = copy_bandwidth(device)
    print(f"copy bandwidth (Tensor.copy_, read + write): {bandwidth / 1e9:.1f} GB/s")
    if args.quick:
        print("--quick: a smoke run at a small size; the timings are not the benchmark's")
    cases = [run_case(rows, args.rays, args.samples, c, args.repeats, device, bandwidth) for c in args.channels]
    print("\nratios (anchor time / ours; > 1: ours is faster):")
    for case in cases:
        ratios = ", ".join(f"{name} {row['over_ours']:.2f}x" for name, row in case["rows"].items() if name != "ours")
        print(f"  C = {case['channels']:3d}: {ratios}; ours at {case['rows']['ours']['floor_fraction']:.1%} "
              f"of the bandwidth floor")
    write_json(args.json, "bench_volume_rendering", device, args, {
        "copy_bandwidth_gb_s": bandwidth / 1e9, "layout": "values (R, C, S) stored, (R, S, C) view",
        "cases": cases, "quick": args.quick,
    })


if __name__ == "__main__":
    main()
