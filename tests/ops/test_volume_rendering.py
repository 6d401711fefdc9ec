"""Volume rendering against a float64 loop written here, hand-worked rays, gradcheck and extremes."""

from __future__ import annotations

import math

import pytest
import torch

from nsmae.errors import NsmaeError
from nsmae.ops.volume_rendering import render_rays


def _reference(sigma, values, deltas, near=0.0, t=None, background=None):
    """docs/method.md "Volume rendering" for (R, S) rays, one sample at a time in float64 (Python loop over samples)."""
    sigma, deltas = sigma.double(), deltas.double().broadcast_to(sigma.shape)
    num_rays, num_samples = sigma.shape
    trans = torch.ones(num_rays, dtype=torch.float64)
    start = torch.zeros(num_rays, dtype=torch.float64)
    weights, transmittance = [], []
    depth = torch.zeros(num_rays, dtype=torch.float64)
    rendered = None if values is None else torch.zeros(num_rays, values.shape[-1], dtype=torch.float64)
    for i in range(num_samples):
        w = trans * (1 - torch.exp(-sigma[:, i] * deltas[:, i]))
        weights.append(w)
        transmittance.append(trans.clone())
        ti = start if t is None else t.double().broadcast_to(sigma.shape)[:, i]
        depth = depth + w * ti
        if values is not None:
            rendered = rendered + w[:, None] * values[:, i].double()
        trans = trans * torch.exp(-sigma[:, i] * deltas[:, i])
        start = start + deltas[:, i]
    acc = sum(weights)
    if background == "far":
        far = start if t is None else t.double().broadcast_to(sigma.shape)[:, -1] + deltas[:, -1]
        depth = depth + (1 - acc) * far
    elif background is not None:
        rendered = rendered + (1 - acc)[:, None] * background.double()
    return torch.stack(weights, -1), torch.stack(transmittance, -1), rendered, depth + near, acc


def _rays(num_rays=5, num_samples=12, channels=3, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    sigma = torch.rand(num_rays, num_samples, generator=gen, dtype=torch.float64) * 3
    sigma[0] = 0  # an empty ray
    sigma[1, 4] = 50  # an opaque wall
    values = torch.rand(num_rays, num_samples, channels, generator=gen, dtype=torch.float64)
    deltas = torch.rand(num_rays, num_samples, generator=gen, dtype=torch.float64) * 0.9 + 0.1
    return sigma.to(dtype), values.to(dtype), deltas.to(dtype)


@pytest.mark.parametrize("background", [None, "far", "colour"])
@pytest.mark.parametrize("shared_deltas", [False, True])
def test_matches_float64_loop(background, shared_deltas):
    sigma, values, deltas = _rays()
    if shared_deltas:
        deltas = deltas[0]  # (S,) shared by all rays
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64) if background == "colour" else background
    out = render_rays(sigma, values, deltas, near=1.5, background=bg)
    ref = _reference(sigma, values, deltas, near=1.5, background=bg)
    for got, want, name in zip(out, ref, ("weights", "transmittance", "rendered", "depth", "acc")):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12, msg=name)


def test_float32_matches_float64_loop_and_custom_t():
    sigma, values, deltas = _rays(num_rays=7, num_samples=30)
    t = torch.linspace(0.25, 9.0, 30, dtype=torch.float64)  # e.g. bin centres
    near = torch.linspace(0.0, 3.0, 7, dtype=torch.float64)  # one near plane per ray
    out = render_rays(sigma.float(), values.float(), deltas.float(), near=near.float(), t=t.float())
    ref = _reference(sigma, values, deltas, near=near, t=t)
    assert out.depth.dtype == torch.float32
    for got, want in zip(out, ref):
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5)


def test_density_step_at_7m_renders_7m():
    # 0.1 m bins from the near plane at 1 m to 21 m; empty before 7 m, a wall after.
    step = 0.1
    starts = 1.0 + step * torch.arange(200, dtype=torch.float64)
    sigma = torch.where(starts >= 7.0 - 1e-9, 1e4, 0.0).unsqueeze(0)  # (1, S)
    out = render_rays(sigma.float(), None, step, near=1.0)
    assert abs(out.depth.item() - 7.0) <= step / 2
    assert out.acc.item() == pytest.approx(1.0, abs=1e-6)
    first = int(((7.0 - 1.0) / step) + 0.5)
    assert out.weights[0].argmax().item() == first
    assert out.weights[0, :first].abs().max().item() == 0.0
    # Interval centres instead of starts: the wall renders at its bin's centre.
    centres = out.transmittance.new_tensor((starts - 1.0 + step / 2).tolist())
    out_c = render_rays(sigma.float(), None, step, near=1.0, t=centres)
    assert out_c.depth.item() == pytest.approx(7.0 + step / 2, abs=1e-4)


def test_empty_ray_background_choices():
    sigma = torch.zeros(1, 10)
    values = torch.rand(1, 10, 3)
    paper = render_rays(sigma, values, 0.5, near=2.0)
    assert paper.acc.item() == 0.0 and paper.depth.item() == 2.0 and paper.rendered.abs().max() == 0
    far = render_rays(sigma, values, 0.5, near=2.0, background="far")
    assert far.depth.item() == pytest.approx(2.0 + 10 * 0.5)  # the far plane
    white = render_rays(sigma, values, 0.5, background=torch.ones(3))
    torch.testing.assert_close(white.rendered, torch.ones(1, 3))


def test_weights_sum_to_one_minus_final_transmittance():
    sigma, values, deltas = _rays(num_rays=6, num_samples=40, dtype=torch.float32)
    out = render_rays(sigma, values, deltas)
    t_final = torch.exp(-(sigma.double() * deltas.double()).sum(-1))
    torch.testing.assert_close(out.weights.double().sum(-1), 1 - t_final, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.acc.double(), 1 - t_final, rtol=0, atol=1e-6)
    assert (out.weights >= 0).all()


def test_leading_dims_are_flattened_and_restored():
    sigma, values, deltas = _rays(num_rays=6, num_samples=8)
    out = render_rays(sigma.view(2, 3, 8), values.view(2, 3, 8, 3), deltas.view(2, 3, 8), near=0.5)
    flat = render_rays(sigma, values, deltas, near=0.5)
    assert out.weights.shape == (2, 3, 8) and out.rendered.shape == (2, 3, 3) and out.depth.shape == (2, 3)
    torch.testing.assert_close(out.depth.reshape(-1), flat.depth)
    torch.testing.assert_close(out.rendered.reshape(-1, 3), flat.rendered)


@pytest.mark.parametrize("background", [None, "far", "colour"])
def test_gradcheck_sigma_values_background(background):
    sigma, values, deltas = _rays(num_rays=3, num_samples=6, channels=2)
    sigma = sigma.clamp(max=5).requires_grad_(True)
    values = values.requires_grad_(True)
    bg = torch.tensor([0.3, 0.7], dtype=torch.float64, requires_grad=True)

    def fn(s, v, b):
        out = render_rays(s, v, deltas, near=0.7, background=b if background == "colour" else background)
        return tuple(x for x in out)

    assert torch.autograd.gradcheck(fn, (sigma, values, bg))


def test_gradcheck_depth_only_and_channel_first_values():
    sigma, values, deltas = _rays(num_rays=4, num_samples=5)
    sigma = sigma.clamp(max=5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s: tuple(render_rays(s, None, deltas)[i] for i in (0, 1, 3, 4)), (sigma,))
    # Values laid out (R, C, S) and passed as a transposed view take the same path.
    values_cf = values.transpose(1, 2).contiguous().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda s, v: render_rays(s, v.transpose(1, 2), deltas).rendered, (sigma, values_cf)
    )


def test_gradients_match_naive_autograd_in_float32():
    sigma, values, deltas = _rays(num_rays=64, num_samples=48, dtype=torch.float32)
    gen = torch.Generator().manual_seed(3)
    g_r, g_d, g_a = torch.randn(64, 3, generator=gen), torch.randn(64, generator=gen), torch.randn(64, generator=gen)
    s1, v1 = sigma.clone().requires_grad_(True), values.clone().requires_grad_(True)
    out = render_rays(s1, v1, deltas, near=1.0)
    ((out.rendered * g_r).sum() + (out.depth * g_d).sum() + (out.acc * g_a).sum()).backward()
    # Independent naive formula in float64 with plain autograd.
    s2, v2 = sigma.double().requires_grad_(True), values.double().requires_grad_(True)
    tau = s2 * deltas.double()
    trans = torch.exp(-(torch.cumsum(tau, -1) - tau))
    w = trans * (1 - torch.exp(-tau))
    t = torch.cumsum(deltas.double(), -1) - deltas.double()
    loss = ((w[..., None] * v2).sum(1) * g_r.double()).sum() + (((w * t).sum(-1) + 1) * g_d.double()).sum()
    (loss + (w.sum(-1) * g_a.double()).sum()).backward()
    torch.testing.assert_close(s1.grad.double(), s2.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(v1.grad.double(), v2.grad, rtol=1e-4, atol=1e-6)


def test_bfloat16_close_to_float32_and_returns_float32():
    sigma, values, deltas = _rays(num_rays=32, num_samples=64, dtype=torch.float32)
    s16 = sigma.bfloat16().requires_grad_(True)
    v16 = values.bfloat16().requires_grad_(True)
    out16 = render_rays(s16, v16, deltas.bfloat16(), near=1.0)
    out32 = render_rays(s16.detach().float(), v16.detach().float(), deltas.bfloat16().float(), near=1.0)
    assert out16.depth.dtype == torch.float32 and out16.rendered.dtype == torch.float32
    torch.testing.assert_close(out16.depth, out32.depth)
    torch.testing.assert_close(out16.rendered, out32.rendered)
    (out16.depth.sum() + out16.rendered.sum()).backward()
    assert s16.grad.dtype == torch.bfloat16 and v16.grad.dtype == torch.bfloat16
    assert torch.isfinite(s16.grad.float()).all()


def test_extremes_give_no_nan_or_inf():
    gen = torch.Generator().manual_seed(1)
    sigma = torch.where(torch.rand(16, 64, generator=gen) < 0.5, 1e4, 0.0)
    sigma[0] = 1e4
    sigma[1] = 0.0
    deltas = torch.where(torch.rand(16, 64, generator=gen) < 0.5, 10.0, 1e-3)
    values = torch.rand(16, 64, 3, generator=gen)
    for dtype in (torch.float32, torch.bfloat16):
        s = sigma.to(dtype).detach().requires_grad_(True)
        v = values.to(dtype).detach().requires_grad_(True)
        out = render_rays(s, v, deltas.to(dtype), near=1.0, background="far")
        for x in out:
            assert torch.isfinite(x).all()
        (out.depth.sum() + out.rendered.sum() + out.weights.sum() + out.transmittance.sum()).backward()
        assert torch.isfinite(s.grad.float()).all() and torch.isfinite(v.grad.float()).all()
    opaque = render_rays(sigma[:1], None, 10.0)
    assert opaque.weights[0, 0].item() == 1.0 and opaque.depth.item() == 0.0
    assert math.isclose(opaque.acc.item(), 1.0)


def test_errors_name_the_bad_argument():
    sigma = torch.rand(4, 8)
    with pytest.raises(ValueError, match=r"values must have shape sigma.shape \+ \(C,\)") as err:
        render_rays(sigma, torch.rand(4, 7, 3), 0.5)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match="deltas of shape"):
        render_rays(sigma, None, torch.rand(3, 8))
    with pytest.raises(ValueError, match="must have S=8 samples"):
        render_rays(sigma, None, torch.rand(1))
    with pytest.raises(ValueError, match="background must be None, 'far' or a tensor"):
        render_rays(sigma, None, 0.5, background="white")
    with pytest.raises(ValueError, match="needs values to render"):
        render_rays(sigma, None, 0.5, background=torch.ones(3))
    with pytest.raises(TypeError, match="floating tensor"):
        render_rays(torch.ones(4, 8, dtype=torch.long), None, 0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    sigma, values, deltas = _rays(num_rays=64, num_samples=32, dtype=torch.float32)
    cpu = render_rays(sigma, values, deltas, near=1.0)
    gpu = render_rays(sigma.cuda(), values.cuda(), deltas.cuda(), near=1.0)
    for a, b in zip(cpu, gpu):
        torch.testing.assert_close(a, b.cpu(), rtol=1e-5, atol=1e-5)


def _edge_rays(num_rays, num_samples, channels, seed):
    """float64 rays with the edge cases the hand-written backward must get right."""
    gen = torch.Generator().manual_seed(seed)
    sigma = torch.rand(num_rays, num_samples, generator=gen, dtype=torch.float64) * 3
    sigma[torch.rand(num_rays, num_samples, generator=gen) < 0.3] = 0  # masked (zero-density) samples
    sigma[0] = 0  # an empty ray
    sigma[1, 0] = 1e4  # opaque at the first sample: nothing behind it gets weight
    sigma[2, num_samples // 2] = 60  # a wall half way
    sigma[3, -1] = 0  # zero density at the last sample only
    values = torch.rand(num_rays, num_samples, channels, generator=gen, dtype=torch.float64)
    deltas = torch.rand(num_samples, generator=gen, dtype=torch.float64) * 0.5 + 0.05
    grads = [torch.randn(shape, generator=gen, dtype=torch.float64) for shape in (
        (num_rays, num_samples), (num_rays, num_samples), (num_rays, channels), (num_rays,), (num_rays,))]
    return sigma, values, deltas, grads


def _layout(values, layout):
    """(R, S, C) values in the requested memory layout, same shape (channel-first = the heads' layout)."""
    if layout == "channel_first":
        return values.transpose(1, 2).contiguous().transpose(1, 2)
    if layout == "strided":  # neither layout (channel stride 2): copied once inside
        wide = values.new_zeros((*values.shape[:-1], 2 * values.shape[-1]))
        wide[..., ::2] = values
        return wide[..., ::2]
    return values.contiguous()


@pytest.mark.parametrize("channels", [3, 32])
@pytest.mark.parametrize("layout", ["channel_first", "channel_last", "strided"])
@pytest.mark.parametrize("outputs", ["all", "rendered_depth_acc"])
def test_forward_and_gradients_match_float64_loop(channels, layout, outputs):
    """Forward AND gradients (sigma, values) against autograd through the float64 loop, in float64 and float32."""
    sigma, values, deltas, grads = _edge_rays(7, 16, channels, seed=channels)
    if outputs != "all":
        grads[0] = grads[1] = None  # no weight / transmittance gradient: the backward's short path
    s_ref, v_ref = sigma.clone().requires_grad_(True), values.clone().requires_grad_(True)
    ref = _reference(s_ref, v_ref, deltas, near=0.5)
    torch.autograd.backward([x for x, g in zip(ref, grads) if g is not None], [g for g in grads if g is not None])
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 2e-5)):
        s = sigma.to(dtype).clone().requires_grad_(True)
        v = _layout(values.to(dtype), layout).detach().requires_grad_(True)
        out = render_rays(s, v, deltas.to(dtype), near=0.5)
        for got, want, name in zip(out, ref, ("weights", "transmittance", "rendered", "depth", "acc")):
            torch.testing.assert_close(got.double(), want.detach(), rtol=tol, atol=tol, msg=f"{name} {dtype}")
        torch.autograd.backward([x for x, g in zip(out, grads) if g is not None],
                                [g.to(dtype) for g in grads if g is not None])
        scale = s_ref.grad.abs().max().item()
        torch.testing.assert_close(s.grad.double(), s_ref.grad, rtol=tol, atol=tol * scale, msg=f"dsigma {dtype}")
        torch.testing.assert_close(v.grad.double(), v_ref.grad, rtol=tol, atol=tol, msg=f"dvalues {dtype}")
        assert s.grad[1, 1:].abs().max() <= tol * scale  # behind the opaque first sample: no gradient
        assert v.grad[0].abs().max() == 0  # the empty ray renders nothing


@pytest.mark.parametrize("channels,layout", [(3, "channel_last"), (5, "channel_first"), (5, "channel_last")])
def test_gradcheck_all_outputs_bmm_and_fma_paths(channels, layout):
    """gradcheck (float64) of every output at once, for the few-channel FMA path and the bmm path."""
    sigma, values, deltas, _ = _edge_rays(5, 6, channels, seed=1)
    sigma = sigma.clamp(max=8).requires_grad_(True)
    values = _layout(values, layout).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s, v: tuple(render_rays(s, v, deltas, near=0.3, background="far")),
                                    (sigma, values))


def test_partial_gradients():
    """Only some inputs need a gradient, or only some outputs feed the loss."""
    sigma, values, deltas, grads = _edge_rays(6, 10, 3, seed=2)
    ref_s, ref_v = sigma.clone().requires_grad_(True), values.clone().requires_grad_(True)
    _reference(ref_s, ref_v, deltas)[2].mul(grads[2]).sum().backward()
    s, v = sigma.clone().requires_grad_(True), values.clone()  # values need no gradient
    render_rays(s, v, deltas).rendered.mul(grads[2]).sum().backward()
    torch.testing.assert_close(s.grad, ref_s.grad, rtol=1e-10, atol=1e-12)
    s, v = sigma.clone(), values.clone().requires_grad_(True)  # sigma needs no gradient
    render_rays(s, v, deltas).rendered.mul(grads[2]).sum().backward()
    torch.testing.assert_close(v.grad, ref_v.grad, rtol=1e-10, atol=1e-12)
    # Only the weights feed the loss: the values get a zero (None) gradient, sigma the weights' one.
    s, v = sigma.clone().requires_grad_(True), values.clone().requires_grad_(True)
    out = render_rays(s, v, deltas)
    (out.weights * grads[0]).sum().backward()
    ref_s.grad = None
    (_reference(ref_s, values, deltas)[0] * grads[0]).sum().backward()
    torch.testing.assert_close(s.grad, ref_s.grad, rtol=1e-10, atol=1e-12)
    assert v.grad is None or v.grad.abs().max() == 0
