"""Sparse 3D convolution layers in pure PyTorch: ``SubMConv3d``, ``SparseConv3d``, ``SparseInverseConv3d``.

Each layer maps a :class:`~nsmae.ops.sparse.tensor.SparseTensor` to another and
equals a dense ``torch.nn.functional.conv3d`` (or, for the inverse,
``conv_transpose3d``) on the densified input, read at the output's active sites:

- ``SubMConv3d``: submanifold conv; output sites = input sites (dense conv with
  "same" padding ``d (k - 1) / 2``; ``padding`` is accepted for spconv / mmdet3d
  configs and ignored, as spconv does).
- ``SparseConv3d``: regular conv (usually strided); output sites are all sites
  that receive any active input, output grid ``floor((S + 2p - d (k - 1) - 1) / s) + 1``.
- ``SparseInverseConv3d``: the transposed conv of the ``SparseConv3d`` that ran
  with the same ``indice_key``, restoring exactly that layer's input sites and
  grid.

Weight layout: ``weight`` is ``(out_channels, kz, ky, kx, in_channels)``, as in
spconv 2.x, so state dicts transfer between the two; ``bias`` is
``(out_channels,)``.

How it runs: the layer gets the index pairs of its geometry from
:mod:`nsmae.ops.sparse.indices` (built once, cached in the tensor's
``indice_dict``), then :func:`sparse_conv` loops over the kernel offsets:
gather the paired input rows, one matmul with that offset's (C_in, C_out)
weight slice into that offset's rows of one (pairs, C_out) buffer; one
segmented sum (``embedding_bag``) then adds up each output row's products, with
no scatter-add. The backward is written out (a custom autograd function) and
reuses the pairs the same way; nothing per offset is kept between forward and
backward: it re-gathers the input rows instead of keeping a gathered copy per
offset alive (memory: the features and weight only). Caching:

- submanifold pairs depend only on the sites and (kernel, dilation); every
  ``SubMConv3d`` on the same sites reuses them, whatever its ``indice_key``;
- a ``SparseConv3d`` with an ``indice_key`` stores its pairs under that key and
  an inverse conv with the same key uses them with input and output swapped;
- a key is only reused for the very sites it was built on; reusing a key for
  other sites or another geometry is a ``ConfigError`` (spconv reuses pairs by
  key without checking).

An optional library backend (spconv on CUDA) can replace :func:`sparse_conv`
and the pair builders behind these same classes; the weight layout already
matches.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.ops.sparse.indices import (
    IndicePairs,
    build_conv_pairs,
    build_submanifold_pairs,
    to_triple,
)
from nsmae.ops.sparse.tensor import SparseTensor
from nsmae.registry import MODELS

__all__ = ["sparse_conv", "release_workspace", "SubMConv3d", "SparseConv3d", "SparseInverseConv3d"]


_WORKSPACE = threading.local()


def _workspace(slot: int, numel: int, like: Tensor) -> Tensor:
    """A flat scratch buffer of ``numel`` elements of ``like``'s dtype, reused between calls on the CPU.

    The per-offset products of a layer fill a buffer of (pairs x channels), tens of MB
    for a lidar sweep; a fresh one would be mapped anew each time (the allocator hands
    such sizes straight to mmap) and page-faulted in, which measured ~25 ms per layer.
    One buffer per (thread, slot, dtype) is kept and only grows (:func:`release_workspace`
    frees them). Nothing returned to the caller is a view of it. Other devices allocate
    (their caching allocators already reuse memory).
    """
    if like.device.type != "cpu":
        return like.new_empty(numel)
    bufs = getattr(_WORKSPACE, "bufs", None)
    if bufs is None:
        bufs = _WORKSPACE.bufs = {}
    buf = bufs.get((slot, like.dtype))
    if buf is None or buf.numel() < numel:
        buf = bufs[(slot, like.dtype)] = torch.empty(numel, dtype=like.dtype)
    return buf[:numel]


def release_workspace() -> None:
    """Free this thread's scratch buffers of :func:`sparse_conv` on the CPU (they are made again when needed)."""
    _WORKSPACE.bufs = {}


def _bag_sum(rows: Tensor, bags: tuple[Tensor, Tensor]) -> Tensor:
    """(N, C): row r is the sum of ``rows[bag r]`` (zeros for an empty bag): the segmented sum of the pairs."""
    order, offsets = bags
    return F.embedding_bag(order, rows, offsets, mode="sum", include_last_offset=True)


class _GatherMatmulScatter(torch.autograd.Function):
    """``out[o_k] += in[i_k] @ w[k]`` over offsets k, with a hand-written backward.

    Forward: per offset, gather the paired input rows into a reused buffer (still in
    cache for the matmul) and write their product with ``w[k]`` into rows
    ``start:stop`` of one (pairs, C_out) buffer, the *pair layout* of
    :attr:`IndicePairs.blocks`; then one segmented sum (``embedding_bag`` over
    :attr:`IndicePairs.out_bags`) adds each output row's products, and a submanifold
    centre adds ``in @ w[centre]`` in place. No scatter-add: ``index_add_`` per offset
    measured 2-4x slower than the segmented sum. Backward, on the same pairs: per
    offset gather the output-gradient and input rows once, ``grad w[k] = in[i_k]^T @
    grad_out[o_k]`` and ``grad_out[o_k] @ w[k]^T`` into the pair layout, then one
    segmented sum over :attr:`IndicePairs.in_bags` is the input gradient. Nothing per
    offset is kept between forward and backward (memory: the features and weight
    only). Autocast is off inside: the matmuls run in the features' dtype.
    """

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, pairs: IndicePairs) -> Tensor:  # type: ignore[override]
        with torch.autocast(device_type=features.device.type, enabled=False):
            return _GatherMatmulScatter._forward(ctx, features, weight, pairs)

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        with torch.autocast(device_type=grad_out.device.type, enabled=False):
            return _GatherMatmulScatter._backward(ctx, grad_out)

    @staticmethod
    def _forward(ctx, features: Tensor, weight: Tensor, pairs: IndicePairs) -> Tensor:
        # features (V_in, C_in), weight (K, C_in, C_out)
        ctx.save_for_backward(features, weight)
        ctx.pairs = pairs.ensure_bags()
        mid = pairs.identity_offset
        c_in, c_out = weight.shape[1], weight.shape[2]
        out = None
        if pairs.blocks:
            x_buf = _workspace(1, pairs.max_block * c_in, features)
            prod = _workspace(0, pairs.layout_rows * c_out, features).view(-1, c_out)  # the pair layout
            for k, start, stop in pairs.blocks:
                n = stop - start
                x_k = torch.index_select(features, 0, pairs.in_idx[k], out=x_buf[: n * c_in].view(n, c_in))
                torch.mm(x_k, weight[k], out=prod[start:stop])
            out = _bag_sum(prod, pairs.out_bags)
        if mid is not None:  # centre of a submanifold kernel: every row with itself
            out = torch.mm(features, weight[mid]) if out is None else out.addmm_(features, weight[mid])
        elif out is None:
            out = features.new_zeros(pairs.num_out, c_out)
        return out  # (V_out, C_out)

    @staticmethod
    def _backward(ctx, grad_out: Tensor):
        features, weight = ctx.saved_tensors
        pairs: IndicePairs = ctx.pairs
        need_features, need_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous().to(features.dtype)
        grad_features = grad_weight = None
        mid = pairs.identity_offset
        c_in, c_out = weight.shape[1], weight.shape[2]
        if need_weight:
            grad_weight = torch.zeros_like(weight)
            if mid is not None:
                torch.mm(features.t(), grad_out, out=grad_weight[mid])
        if pairs.blocks and (need_features or need_weight):
            g_buf = _workspace(2, pairs.max_block * c_out, grad_out)
            x_buf = _workspace(1, pairs.max_block * c_in, grad_out) if need_weight else None
            prod = _workspace(0, pairs.layout_rows * c_in, grad_out).view(-1, c_in) if need_features else None
            w_t = weight.transpose(1, 2)  # (K, C_out, C_in)
            for k, start, stop in pairs.blocks:
                n = stop - start
                g_k = torch.index_select(grad_out, 0, pairs.out_idx[k], out=g_buf[: n * c_out].view(n, c_out))
                if need_weight:
                    x_k = torch.index_select(features, 0, pairs.in_idx[k], out=x_buf[: n * c_in].view(n, c_in))
                    torch.mm(x_k.t(), g_k, out=grad_weight[k])
                if need_features:
                    torch.mm(g_k, w_t[k], out=prod[start:stop])
            if need_features:
                grad_features = _bag_sum(prod, pairs.in_bags)
        if need_features:
            if mid is not None:
                w_mid = weight[mid].t()
                grad_features = (torch.mm(grad_out, w_mid) if grad_features is None
                                 else grad_features.addmm_(grad_out, w_mid))
            elif grad_features is None:
                grad_features = torch.zeros_like(features)
        return grad_features, grad_weight, None


def sparse_conv(features: Tensor, weight: Tensor, pairs: IndicePairs) -> Tensor:
    """Apply a sparse conv given its index pairs (no bias).

    Args:
        features: (V_in, C_in) input features, rows in the order of ``pairs.in_indices``.
        weight: (C_out, kz, ky, kx, C_in), the spconv layout.
        pairs: the layer's :class:`IndicePairs`.

    Returns:
        (V_out, C_out) features at ``pairs.out_indices``. Differentiable in
        ``features`` and ``weight``.
    """
    c_out, c_in = weight.shape[0], weight.shape[-1]
    num_k = math.prod(weight.shape[1:4])
    w = weight.to(features.dtype).reshape(c_out, num_k, c_in).permute(1, 2, 0).contiguous()  # (K, C_in, C_out)
    return _GatherMatmulScatter.apply(features, w, pairs)


class _SparseConvBase(nn.Module):
    """Weights, bias, argument checks and the shared forward of the three layers."""


    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = True,
        indice_key: str | None = None,
    ):
        super().__init__()
        name = type(self).__name__
        if int(in_channels) < 1 or int(out_channels) < 1:
            raise ConfigError(f"{name}: in_channels and out_channels must be >= 1, got {in_channels}, {out_channels}")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = to_triple(kernel_size, f"{name}.kernel_size")
        self.stride = to_triple(stride, f"{name}.stride")
        self.padding = to_triple(padding, f"{name}.padding")
        self.dilation = to_triple(dilation, f"{name}.dilation")
        if min(self.kernel_size) < 1 or min(self.stride) < 1 or min(self.dilation) < 1 or min(self.padding) < 0:
            raise ConfigError(
                f"{name}: kernel_size, stride and dilation must be >= 1 and padding >= 0, got kernel_size "
                f"{self.kernel_size}, stride {self.stride}, padding {self.padding}, dilation {self.dilation}"
            )
        if indice_key is not None and not isinstance(indice_key, str):
            raise ConfigError(f"{name}: indice_key must be a str or None, got {indice_key!r}")
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.kernel_size, self.in_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Uniform in +-1/sqrt(fan_in), fan_in = C_in * K: nn.Conv3d's default (kaiming_uniform, a=sqrt(5))."""
        bound = 1.0 / math.sqrt(self.in_channels * math.prod(self.kernel_size))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        s = (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"padding={self.padding}, dilation={self.dilation}, bias={self.bias is not None}"
        )
        return s + (f", indice_key={self.indice_key!r}" if self.indice_key else "")

    def _pairs(self, x: SparseTensor) -> tuple[IndicePairs, Tensor, tuple[int, int, int]]:
        """(pairs, output sites, output spatial shape) for input ``x``."""
        raise NotImplementedError

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Sparse conv of ``x``.

        Args:
            x: SparseTensor with features (V_in, C_in), indices (V_in, 4) ``(b, z, y, x)``,
                spatial_shape ``(Z, Y, X)``.

        Returns:
            SparseTensor with features (V_out, C_out) on the layer's output sites and
            grid, sharing ``x``'s index-pair cache.
        """
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} takes a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__}: expected {self.in_channels} input channels, got features of shape "
                f"{tuple(x.features.shape)}"
            )
        pairs, out_indices, out_shape = self._pairs(x)
        out = sparse_conv(x.features, self.weight, pairs)  # (V_out, C_out)
        if self.bias is not None:
            out = out + self.bias.to(out.dtype)
        return SparseTensor(out, out_indices, out_shape, x.batch_size, x.indice_dict)

    def _key_clash(self, key: str, entry: IndicePairs, why: str) -> ConfigError:
        return ConfigError(
            f"{type(self).__name__}: indice_key {key!r} already holds the pairs of a {entry.kind!r} conv "
            f"(kernel_size {entry.kernel_size}, stride {entry.stride}, padding {entry.padding}, dilation "
            f"{entry.dilation}, {entry.num_in} input sites at spatial_shape {entry.in_shape}); {why}. "
            f"Give each layer geometry its own indice_key."
        )


@MODELS.register_module()
class SubMConv3d(_SparseConvBase):
    """Submanifold sparse 3D conv: output sites = input sites (odd kernels).

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size: odd int or ``(kz, ky, kx)``.
        stride: must be 1 (accepted for config compatibility).
        padding: ignored; the kernel is centred on each site (spconv's rule).
        dilation: int or ``(dz, dy, dx)``.
        bias: add a learnable bias.
        indice_key: a name for the pairs in the tensor's cache (spconv's
            argument). Pairs are shared between all submanifold layers on the same
            sites and geometry whether or not they name a key.
    """


    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = True,
        indice_key: str | None = None,
    ):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, dilation, bias, indice_key)
        if self.stride != (1, 1, 1):
            raise ConfigError(f"SubMConv3d keeps the input sites, so stride must be 1, got {self.stride}")
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ConfigError(f"SubMConv3d needs odd kernel sizes (a centre), got kernel_size {self.kernel_size}")

    def _pairs(self, x: SparseTensor):
        auto_key = ("subm", self.kernel_size, self.dilation, id(x.indices))
        entry = x.indice_dict.get(self.indice_key) if self.indice_key else None
        if entry is not None:
            if entry.kind != "subm" or entry.kernel_size != self.kernel_size or entry.dilation != self.dilation:
                raise self._key_clash(self.indice_key, entry, f"this layer is a subm conv with kernel_size "
                                      f"{self.kernel_size}, dilation {self.dilation}")
            if entry.in_indices is not x.indices:
                raise self._key_clash(self.indice_key, entry, f"this layer's input has other sites "
                                      f"({x.num_active} at spatial_shape {x.spatial_shape})")
        else:
            entry = x.indice_dict.get(auto_key)
            if entry is None:
                entry = build_submanifold_pairs(x.indices, x.spatial_shape, self.kernel_size, self.dilation)
                x.indice_dict[auto_key] = entry  # holds x.indices, so the id in the key stays unique
            if self.indice_key:
                x.indice_dict[self.indice_key] = entry
        return entry, x.indices, x.spatial_shape


@MODELS.register_module()
class SparseConv3d(_SparseConvBase):
    """Regular (usually strided) sparse 3D conv: output sites = every site that receives an active input.

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size, stride, padding, dilation: int or ``(z, y, x)`` triples, as
            for ``nn.Conv3d``; output grid ``floor((S + 2p - d (k - 1) - 1) / s) + 1``.
        bias: add a learnable bias.
        indice_key: store the pairs under this name, so that a
            ``SparseInverseConv3d`` with the same key can invert this layer.
    """


    def _pairs(self, x: SparseTensor):
        geometry = (self.kernel_size, self.stride, self.padding, self.dilation)
        entry = x.indice_dict.get(self.indice_key) if self.indice_key else None
        if entry is not None:
            if entry.kind != "conv" or (entry.kernel_size, entry.stride, entry.padding, entry.dilation) != geometry:
                raise self._key_clash(self.indice_key, entry, f"this layer is a strided conv with kernel_size "
                                      f"{self.kernel_size}, stride {self.stride}, padding {self.padding}, "
                                      f"dilation {self.dilation}")
            if entry.in_indices is not x.indices:
                raise self._key_clash(self.indice_key, entry, f"this layer's input has other sites "
                                      f"({x.num_active} at spatial_shape {x.spatial_shape})")
        else:
            entry = build_conv_pairs(x.indices, x.spatial_shape, *geometry)
            if self.indice_key:
                x.indice_dict[self.indice_key] = entry
        return entry, entry.out_indices, entry.out_shape


@MODELS.register_module()
class SparseInverseConv3d(_SparseConvBase):
    """Inverse of the ``SparseConv3d`` that used ``indice_key``: back to that layer's input sites and grid.

    It is the transposed conv (``conv_transpose3d`` with the forward's stride,
    padding and dilation) read at the forward layer's input sites; it reuses the
    forward's pairs with input and output swapped.

    Args:
        in_channels, out_channels: C_in (the strided conv's output channels or
            anything else), C_out.
        kernel_size: must equal the inverted layer's kernel size.
        indice_key: the key of the ``SparseConv3d`` to invert (required).
        bias: add a learnable bias.
    """


    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        indice_key: str,
        bias: bool = True,
    ):
        if not indice_key or not isinstance(indice_key, str):
            raise ConfigError(
                f"SparseInverseConv3d needs the indice_key of the SparseConv3d it inverts, got {indice_key!r}"
            )
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"bias={self.bias is not None}, indice_key={self.indice_key!r}"
        )

    def _pairs(self, x: SparseTensor):
        entry = x.indice_dict.get(self.indice_key)
        if entry is None:
            known = sorted(k for k in x.indice_dict if isinstance(k, str))
            raise ConfigError(
                f"SparseInverseConv3d: no SparseConv3d with indice_key {self.indice_key!r} ran on this "
                f"tensor's history; keys present: {known or 'none'}"
            )
        if entry.kind != "conv":
            raise self._key_clash(self.indice_key, entry, "an inverse conv needs the key of a SparseConv3d")
        if entry.kernel_size != self.kernel_size:
            raise ConfigError(
                f"SparseInverseConv3d: kernel_size {self.kernel_size} differs from the kernel_size "
                f"{entry.kernel_size} of the SparseConv3d with indice_key {self.indice_key!r}"
            )
        if x.indices is not entry.out_indices:
            raise ConfigError(
                f"SparseInverseConv3d: its input must be on the output sites of the SparseConv3d with "
                f"indice_key {self.indice_key!r} ({entry.num_out} sites at spatial_shape {entry.out_shape}); "
                f"got {x.num_active} sites at spatial_shape {x.spatial_shape}"
            )
        inverse_key = ("inverse", self.indice_key)
        inv = x.indice_dict.get(inverse_key)
        if inv is None or inv.in_indices is not entry.out_indices:
            inv = entry.inverted()
            x.indice_dict[inverse_key] = inv
        return inv, inv.out_indices, inv.out_shape
