"""Discrete volume rendering along rays (NeRF alpha compositing), with a hand-written backward.

For one ray with samples ``i = 0 .. S-1``, densities ``sigma_i >= 0`` and spacings
``delta_i`` (metres), exactly as docs/method.md, "Volume rendering" (the paper's eqs. (2)-(4))::

    T_i = exp(-sum_{j<i} sigma_j delta_j)          transmittance before sample i
    w_i = T_i (1 - exp(-sigma_i delta_i))          weight of sample i
    A   = sum_i w_i a_i                            any modality (colour, intensity, features)
    D   = near + sum_i w_i t_i                     depth; t_i = sum_{j<i} delta_j by default (eq. 4)
    acc = sum_i w_i = 1 - T_S                      opacity of the ray

``T`` comes from ONE cumulative sum in log space (never a loop over samples),
and ``w_i = T_i - T_{i+1}`` (which telescopes, so ``sum w = 1 - T_S`` up to
rounding; ``acc`` is returned as ``1 - T_S``). The backward pass is written by
hand (:class:`_Composite`): with ``g_i = dL/dw_i`` collected from the weights,
the rendered values and the depth, and ``q_i = g_i w_i + (dL/dT_i) T_i``,

    dL/d(sigma_j delta_j) = g_j T_{j+1} - sum_{i>j} q_i + (dL/dacc) T_S,

one cumulative sum (the suffix sum is ``total - prefix``, with ``total`` known
before the scan from the forward's outputs: ``sum_i g_i w_i = <dL/dA, A> +
dL/dD D``) and a few in-place passes over (rays, S), instead of the chain of
saved temporaries autograd keeps for the naive formula. The value gradient
``dL/da_i = w_i dL/dA`` is one broadcast product written once in the layout of
``values``; the forward weighted sum and the backward ``dL/dw_i = <dL/dA, a_i>``
are each one batched matrix product over the sample axis (a few fused
multiply-adds for C <= 4 channels), so no (rays, S, C) temporary is ever made.

Memory layout of ``values`` (the contract): CHANNEL-FIRST, i.e. ``values`` of shape
(..., S, C) is the ``transpose(-1, -2)`` view of a contiguous (..., C, S) block, as
the render heads produce it (``radiance.permute(...).contiguous().transpose(-1, -2)``).
It is read in place and its gradient is returned in the same layout. A contiguous
channel-last (..., S, C) tensor is also read in place for C > 4 (copied once to
channel-first for C <= 4, where the batched products are slow on it); any other
layout (e.g. ray dims that do not flatten to one) is copied once to channel-first.

Background: with ``background=None`` (the paper's form) the ``1 - acc`` left
over by a ray that is not opaque goes nowhere. ``'far'`` puts it on the far plane
(``t_{S-1} + delta_{S-1}``) for the depth, so that an empty ray renders the far
plane instead of ``near``; a tensor puts it on that background value (e.g. a
colour) for the rendered values.

Precision: float32 and float64 are computed in their own dtype; bfloat16 and
float16 inputs are computed AND returned in float32 (a bf16 depth of 50 m is
quantised to 0.25 m, too coarse for an L1 target); their gradients are returned
in the input's dtype. Stable for ``sigma`` in [0, 1e4] and ``delta`` in
[1e-3, 10] (no NaN / inf; ``exp`` of a very negative log-transmittance is 0).

Gradients flow to ``sigma`` and ``values`` through the hand-written backward
(and to a tensor ``background`` / ``near`` through ordinary autograd); no
gradient flows to ``deltas`` or ``t``. Double backward is not supported.
Densities must be non-negative (the render heads' activations guarantee it).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["RenderOutput", "render_rays"]


class RenderOutput(NamedTuple):
    """What :func:`render_rays` returns; ``...`` are the ray (leading) dims of ``sigma``.

    Attributes:
        weights: (..., S) ``w_i = T_i (1 - exp(-sigma_i delta_i))``.
        transmittance: (..., S) ``T_i``, the transmittance BEFORE sample i (``T_0 = 1``).
        rendered: (..., C) ``sum_i w_i values_i`` (+ background), or None without values.
        depth: (...) ``near + sum_i w_i t_i`` (+ far-plane term with ``background='far'``).
        acc: (...) ``sum_i w_i``.
    """

    weights: Tensor
    transmittance: Tensor
    rendered: Tensor | None
    depth: Tensor
    acc: Tensor


# Up to this many value channels, sum_c g_c values_c is C fused multiply-adds over (R, S) slices; above it one
# batched matrix product. (On the CPU, bmm runs a scalar loop when C * S < 400 and MKL above: at S = 64 and
# C = 3 that loop is 2x slower than three addcmul passes; at C >= 8 MKL's batched GEMV is the fastest form.)
_SMALL_C = 4


def _channel_dot(g: Tensor, values: Tensor) -> Tensor:
    """(R, C), (R, C, S) -> (R, S) ``sum_c g[:, c] * values[:, c, :]`` (a fresh tensor)."""
    num_channels = values.shape[1]
    if 0 < num_channels <= _SMALL_C:
        out = torch.mul(values[:, 0], g[:, :1])
        for c in range(1, num_channels):
            out.addcmul_(values[:, c], g[:, c : c + 1])
        return out
    return torch.bmm(g.unsqueeze(1), values).squeeze(1)


class _Composite(torch.autograd.Function):
    """Alpha compositing of flattened rays: (R, S) densities -> weights, T, values, depth, acc.

    ``values`` is (R, C, S): channel-first (``stride(-1) == 1``, the render heads' layout) or the
    transposed view of a channel-last (R, S, C) block (``stride(1) == 1``); both are read in place and
    the gradient comes back in the same memory layout. ``deltas`` and ``t`` are (R, S) or (1, S)
    (shared by all rays); no gradient to them.
    """

    @staticmethod
    def forward(ctx, sigma: Tensor, values: Tensor | None, deltas: Tensor, t: Tensor):
        num_rays, num_samples = sigma.shape
        # T at the S + 1 interval boundaries, computed in place in one (R, S + 1) buffer:
        # -tau = sigma * (-delta), inclusive cumsum, exp.
        trans_full = sigma.new_empty(num_rays, num_samples + 1)
        trans_full[:, 0] = 0
        log_next = trans_full[:, 1:]
        if deltas.shape[0] == 1:
            torch.mul(sigma, deltas.neg(), out=log_next)
        else:
            torch.mul(sigma, deltas, out=log_next).neg_()
        log_next.cumsum_(dim=-1)
        trans_full.exp_()
        trans = trans_full[:, :-1]  # (R, S) T_i
        weights = trans - trans_full[:, 1:]  # (R, S) w_i = T_i - T_{i+1}
        rendered = None
        if values is not None:  # (R, 1, S) @ (R, S, C): one batched GEMV over the samples, no (R, S, C) temporary
            rendered = torch.bmm(weights.unsqueeze(1), values.transpose(1, 2)).squeeze(1)  # (R, C)
        depth = torch.mv(weights, t[0]) if t.shape[0] == 1 else (weights * t).sum(-1)
        acc = 1 - trans_full[:, -1]  # = sum_i w_i (telescoping); exact for T_S >= 1/2
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(trans_full, weights, values, deltas, t, rendered, depth)
        return weights, trans, rendered, depth, acc

    @staticmethod
    @once_differentiable
    def backward(ctx, g_weights, g_trans, g_rendered, g_depth, g_acc):
        saved = ctx.saved_tensors  # trans_full, weights, values, deltas, t, rendered, depth
        with torch.autocast(device_type=saved[0].device.type, enabled=False):
            return _Composite._backward(*saved, ctx.needs_input_grad, g_weights, g_trans, g_rendered, g_depth, g_acc)

    @staticmethod
    def _backward(trans_full, weights, values, deltas, t, rendered, depth, needs,
                  g_weights, g_trans, g_rendered, g_depth, g_acc):
        grad_values = None
        if values is not None and needs[1] and g_rendered is not None:
            # dL/dvalues_i = w_i dL/drendered, written in the memory layout of values.
            if values.stride(1) == 1 and values.stride(2) != 1:  # channel-last storage
                grad_values = torch.mul(weights.unsqueeze(-1), g_rendered.unsqueeze(1)).transpose(1, 2)
            else:
                grad_values = torch.mul(g_rendered.unsqueeze(-1), weights.unsqueeze(1))  # (R, C, S)
        if not needs[0]:
            return None, grad_values, None, None
        # g_i = dL/dw_i summed over every output that depends on w (one fresh (R, S) buffer, then in place).
        g = None
        if g_rendered is not None and values is not None:
            g = _channel_dot(g_rendered, values)
            if g_weights is not None:
                g.add_(g_weights)
        elif g_weights is not None:
            g = g_weights.clone(memory_format=torch.contiguous_format)
        else:
            g = torch.zeros_like(weights)
        if g_depth is not None:
            g.addcmul_(g_depth.unsqueeze(-1), t)
        # dL/dtau_j = g_j T_{j+1} - sum_{i>j} q_i + dL/dacc T_S (acc = 1 - T_S), q_i = g_i w_i + (dL/dT_i) T_i.
        # sum_{i>j} q_i = total - prefix_j (one scan; absolute error ~ eps * sum|q|). Without weight and
        # transmittance gradients total = <dL/dA, A> + dL/dD D, known before the scan, so the shift is folded
        # into q_0 (a column op) instead of a pass over (R, S) afterwards.
        q = g * weights
        if g_trans is not None:
            q.addcmul_(g_trans, trans_full[:, :-1])
        early = g_weights is None and g_trans is None
        if early:
            shift = torch.zeros_like(trans_full[:, :1])
            if g_rendered is not None and rendered is not None:
                shift += (g_rendered * rendered).sum(-1, keepdim=True)
            if g_depth is not None:
                shift.addcmul_(g_depth.unsqueeze(-1), depth.unsqueeze(-1))
            if g_acc is not None:
                shift.addcmul_(g_acc.unsqueeze(-1), trans_full[:, -1:], value=-1)
            q[:, :1].sub_(shift)
        q.cumsum_(dim=-1)  # prefix_j - shift when early, else prefix_j
        if not early:
            shift = q[:, -1:].clone()  # total
            if g_acc is not None:
                shift.addcmul_(g_acc.unsqueeze(-1), trans_full[:, -1:], value=-1)
            q.sub_(shift)
        grad_sigma = q.addcmul_(g, trans_full[:, 1:]).mul_(deltas)  # (R, S)
        return grad_sigma, grad_values, None, None


def _flat_samples(x: Tensor | float, lead: torch.Size, num_samples: int, name: str, dtype, device) -> Tensor:
    """(R, S) or (1, S) view/copy of per-sample geometry broadcastable to ``lead + (S,)``."""
    x = torch.as_tensor(x, dtype=dtype, device=device)
    if x.dim() == 0:
        x = x.expand(num_samples)
    target = (*lead, num_samples)
    if x.dim() > len(target) or any(a not in (1, b) for a, b in zip(reversed(x.shape), reversed(target))):
        raise ValueError(
            f"render_rays: {name} of shape {tuple(x.shape)} does not broadcast to sigma's shape {target}"
        )
    if x.shape[-1] != num_samples:
        raise ValueError(f"render_rays: {name} must have S={num_samples} samples in its last dim, got {tuple(x.shape)}")
    if all(s == 1 for s in x.shape[:-1]):
        return x.reshape(1, num_samples)
    return x.broadcast_to((*lead, num_samples)).reshape(-1, num_samples)


def render_rays(
    sigma: Tensor,
    values: Tensor | None,
    deltas: Tensor | float,
    near: float | Tensor = 0.0,
    background: None | str | Tensor = None,
    t: Tensor | None = None,
) -> RenderOutput:
    """Volume-render rays from per-sample densities (and optional per-sample values).

    Args:
        sigma: (..., S) non-negative densities (1/m); ``...`` are the rays.
        values: (..., S, C) per-sample radiance of any modality, or None (depth only). Layout
            contract: channel-first storage, i.e. the ``transpose(-1, -2)`` view of a contiguous
            (..., C, S) tensor (what the render heads pass): read without a copy, and the gradient
            comes back in that layout. Other layouts are correct too (channel-last (..., S, C) is
            read in place for C > 4; anything else is copied once to channel-first).
        deltas: (..., S), (S,) or a scalar: sample spacings ``delta_i`` in metres.
        near: float or (...) tensor: distance of the first sample from the ray origin,
            added to the depth so that it is metres from the sensor.
        background: None (paper: leftover ``1 - acc`` goes nowhere), ``'far'`` (the
            leftover weight sits on the far plane ``t_{S-1} + delta_{S-1}`` for the
            depth) or a tensor (C,) / (..., C) added as ``(1 - acc) * background`` to
            the rendered values.
        t: (..., S) or (S,): sample distances FROM THE NEAR PLANE used for the depth.
            Default: ``t_i = sum_{j<i} delta_j`` (eq. 4: each sample at the start of its
            interval). Pass bin centres here to measure depth to interval centres.

    Returns:
        :class:`RenderOutput` (weights, transmittance, rendered, depth, acc).
    """
    if not isinstance(sigma, Tensor) or not sigma.is_floating_point():
        raise TypeError(f"render_rays: sigma must be a floating tensor of shape (..., S), got {sigma!r:.80}")
    if sigma.dim() < 1:
        raise ValueError(f"render_rays: sigma must be a floating tensor of shape (..., S), got {sigma!r:.80}")
    lead, num_samples = sigma.shape[:-1], sigma.shape[-1]
    if num_samples == 0:
        raise ValueError("render_rays: sigma has zero samples per ray (S = 0)")
    if values is not None and (values.dim() != sigma.dim() + 1 or values.shape[:-1] != sigma.shape):
        raise ValueError(
            f"render_rays: values must have shape sigma.shape + (C,) = {(*sigma.shape, 'C')}, "
            f"got {tuple(values.shape)}"
        )
    # Our own precision policy (float32 for half inputs): autocast must not push bmm / cumsum to bf16.
    with torch.autocast(device_type=sigma.device.type, enabled=False):
        wide = sigma.dtype == torch.float64 or (values is not None and values.dtype == torch.float64)
        dtype = torch.float64 if wide else torch.float32  # half inputs are computed in float32
        device = sigma.device
        deltas_f = _flat_samples(deltas, lead, num_samples, "deltas", dtype, device)
        if t is None:
            t_f = torch.cumsum(deltas_f, dim=-1) - deltas_f  # exclusive cumsum: interval starts
        else:
            t_f = _flat_samples(t, lead, num_samples, "t", dtype, device)

        sigma_f = sigma.to(dtype).reshape(-1, num_samples)  # (R, S)
        values_f = None
        if values is not None:
            # (R, C, S) view, no copy for channel-first storage (the contract); see the module docstring.
            num_channels = values.shape[-1]
            values_f = values.to(dtype).transpose(-1, -2).reshape(-1, num_channels, num_samples)
            if values_f.stride(2) != 1 and (values_f.stride(1) != 1 or num_channels <= _SMALL_C):
                values_f = values_f.contiguous()
        weights, trans, rendered, depth, acc = _Composite.apply(sigma_f, values_f, deltas_f, t_f)

        if isinstance(background, str):
            if background != "far":
                raise ValueError(f"render_rays: background must be None, 'far' or a tensor, got {background!r}")
            far = t_f[:, -1] + deltas_f[:, -1]  # (R,) or (1,): far plane, from the near plane
            depth = depth + (1 - acc) * far
        elif background is not None:
            if rendered is None:
                raise ValueError("render_rays: a background value needs values to render (values is None)")
            bg = torch.as_tensor(background, device=device).to(dtype)
            try:
                bg = bg.broadcast_to((*lead, rendered.shape[-1])).reshape(rendered.shape)  # (R, C)
            except RuntimeError as e:
                raise ValueError(
                    f"render_rays: background of shape {tuple(bg.shape)} does not broadcast to the "
                    f"rendered values' shape {(*lead, rendered.shape[-1])}"
                ) from e
            rendered = rendered + (1 - acc).unsqueeze(-1) * bg
        if isinstance(near, Tensor):
            near = near.to(dtype).broadcast_to(lead).reshape(-1) if near.dim() else near.to(dtype)
        depth = depth + near

    return RenderOutput(
        weights=weights.reshape(sigma.shape),
        transmittance=trans.reshape(sigma.shape),
        rendered=None if rendered is None else rendered.reshape(*lead, rendered.shape[-1]),
        depth=depth.reshape(lead),
        acc=acc.reshape(lead),
    )

