"""Discrete volume rendering along rays (NeRF alpha compositing), with a hand-written backward.

For one ray with samples ``i = 0 .. S-1``, densities ``sigma_i >= 0`` and spacings
``delta_i`` (metres), exactly as docs/method.md, "Volume rendering" (the paper's eqs. (2)-(4))::

    T_i = exp(-sum_{j<i} sigma_j delta_j)          transmittance before sample i
    w_i = T_i (1 - exp(-sigma_i delta_i))          weight of sample i
    A   = sum_i w_i a_i                            any modality (colour, intensity, features)
    D   = near + sum_i w_i t_i                     depth; t_i = sum_{j<i} delta_j by default (eq. 4)
    acc = sum_i w_i = 1 - T_S                      opacity of the ray

``T`` comes from ONE exclusive cumulative sum in log space (never a loop over
samples), and ``w_i = T_i - T_{i+1}`` (which telescopes, so ``sum w = 1 - T_S``
up to rounding). The backward pass is written by hand (:class:`_Composite`):
with ``g_i = dL/dw_i`` collected from every output (weights, rendered values,
depth, acc) and ``q_i = g_i w_i + (dL/dT_i) T_i``,

    dL/d(sigma_j delta_j) = g_j T_{j+1} - sum_{i>j} q_i,

one reverse cumulative sum instead of the chain of saved temporaries autograd
keeps for the naive formula (see ``benchmarks/bench_volume_rendering.py``).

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


class _Composite(torch.autograd.Function):
    """Alpha compositing of flattened rays: (R, S) densities -> weights, T, values, depth, acc.

    ``deltas`` and ``t`` are (R, S) or (1, S) (shared by all rays); no gradient to them.
    """

    @staticmethod
    def forward(ctx, sigma: Tensor, values: Tensor | None, deltas: Tensor, t: Tensor):
        num_rays, num_samples = sigma.shape
        # Log-transmittance at the S + 1 interval boundaries, written in place into one buffer.
        trans_full = sigma.new_empty(num_rays, num_samples + 1)  # (R, S + 1)
        trans_full[:, 0] = 0
        torch.cumsum(sigma * deltas, dim=-1, out=trans_full[:, 1:])
        trans_full.neg_().exp_()
        trans = trans_full[:, :-1]  # (R, S) T_i
        weights = trans - trans_full[:, 1:]  # (R, S) w_i = T_i - T_{i+1}
        rendered = None
        if values is not None:
            rendered = torch.bmm(values.transpose(1, 2), weights.unsqueeze(-1)).squeeze(-1)  # (R, C)
        if t.shape[0] == 1:
            depth = weights @ t[0]  # (R,)
        else:
            depth = (weights * t).sum(-1)
        acc = weights.sum(-1)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(trans_full, values, deltas, t)
        return weights, trans, rendered, depth, acc

    @staticmethod
    @once_differentiable
    def backward(ctx, g_weights, g_trans, g_rendered, g_depth, g_acc):
        trans_full, values, deltas, t = ctx.saved_tensors
        with torch.autocast(device_type=trans_full.device.type, enabled=False):
            return _Composite._backward(trans_full, values, deltas, t, ctx.needs_input_grad[1],
                                        g_weights, g_trans, g_rendered, g_depth, g_acc)

    @staticmethod
    def _backward(trans_full, values, deltas, t, values_need_grad, g_weights, g_trans, g_rendered, g_depth, g_acc):
        trans, trans_next = trans_full[:, :-1], trans_full[:, 1:]
        weights = trans - trans_next  # (R, S)
        # g_i = dL/dw_i summed over every output that depends on w.
        g = torch.zeros_like(weights) if g_weights is None else g_weights.clone()
        if g_rendered is not None and values is not None:
            g.add_(torch.bmm(g_rendered.unsqueeze(1), values.transpose(1, 2)).squeeze(1))  # (R, S)
        if g_depth is not None:
            g.addcmul_(g_depth.unsqueeze(-1), t)
        if g_acc is not None:
            g.add_(g_acc.unsqueeze(-1))
        q = g * weights
        if g_trans is not None:
            q.addcmul_(g_trans, trans)
        # sum_{i>j} q_i as total - inclusive cumsum (one pass; absolute error ~ eps * sum|q|).
        suffix = q.sum(-1, keepdim=True) - q.cumsum(-1)
        grad_sigma = g.mul_(trans_next).sub_(suffix).mul_(deltas)  # (R, S)
        grad_values = None
        if values is not None and values_need_grad and g_rendered is not None:
            grad_values = (g_rendered.unsqueeze(-1) * weights.unsqueeze(1)).transpose(1, 2)  # (R, S, C)
        return grad_sigma, grad_values, None, None


def _flat_samples(x: Tensor | float, lead: torch.Size, num_samples: int, name: str, dtype, device) -> Tensor:
    """(R, S) or (1, S) view/copy of per-sample geometry broadcastable to ``lead + (S,)``."""
    x = torch.as_tensor(x, dtype=dtype, device=device)
    if x.dim() == 0:
        x = x.expand(num_samples)
    try:
        torch.broadcast_shapes(x.shape, (*lead, num_samples))
    except RuntimeError as e:
        raise ValueError(
            f"render_rays: {name} of shape {tuple(x.shape)} does not broadcast to sigma's shape "
            f"{(*lead, num_samples)}"
        ) from e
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
        values: (..., S, C) per-sample radiance of any modality, or None (depth only).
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
            values_f = values.to(dtype).reshape(-1, num_samples, values.shape[-1])  # (R, S, C)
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

