"""Index pairs of sparse 3D convolution: which input row feeds which output row, per kernel offset.

A sparse conv with a kernel of K = kz * ky * kx offsets is, for each offset k,
``out[out_idx[k]] += in[in_idx[k]] @ W[k]``. This module finds those
``(in_idx[k], out_idx[k])`` pairs, once per layer geometry, from the active
sites alone:

- every site ``(b, z, y, x)`` gets an int64 linear key
  ``((b * Z + z) * Y + y) * X + x``; keys of the input sites are sorted once,
- a neighbour is looked up with ``torch.searchsorted`` on the sorted keys
  (after an explicit bounds check per axis, so no lookup wraps into the next
  row, plane or sample),
- the loop runs over kernel offsets only (27 for a 3x3x3 kernel); each
  iteration is vectorised over all sites.

Geometry, as dense ``torch.nn.functional.conv3d`` (cross-correlation) defines it,
with ``o`` an output coordinate, ``i`` an input coordinate and ``k`` the offset
index along one axis:

- submanifold (``subm``): output sites = input sites; ``o`` receives
  ``i = o + d * (k - (ks - 1) / 2)``, i.e. dense conv with "same" padding
  ``d * (ks - 1) / 2`` evaluated at the active sites (odd kernels only);
- strided (``conv``): ``o`` receives ``i = o * s - p + d * k``; so an input site
  reaches ``o = (i + p - d * k) / s`` when that is a non-negative integer below
  the output size ``floor((S + 2p - d (ks - 1) - 1) / s) + 1``. The output sites
  are all sites that receive at least one active input, sorted by key;
- inverse (``inverse``): the pairs of a strided conv with input and output
  swapped (the transposed conv restricted to the strided conv's input sites).

Within one offset every output row appears at most once (a site and an offset
determine the partner), so ``index_add_`` per offset never adds twice to a row.
The kernel offsets are flattened row-major over ``(kz, ky, kx)``, the order of
the weight layout ``(out, kz, ky, kx, in)`` (spconv's).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from nsmae.errors import ConfigError

__all__ = [
    "IndicePairs",
    "to_triple",
    "conv_output_shape",
    "linear_keys",
    "keys_to_indices",
    "kernel_offsets",
    "build_submanifold_pairs",
    "build_conv_pairs",
]


def to_triple(value: int | Sequence[int], name: str) -> tuple[int, int, int]:
    """``3`` -> ``(3, 3, 3)``; a 3-sequence is kept (as ints). ``name`` is for the error message."""
    if isinstance(value, int):
        return (value, value, value)
    try:
        triple = tuple(int(v) for v in value)
    except TypeError:
        triple = ()
    if len(triple) != 3:
        raise ConfigError(f"{name} must be an int or three ints (z, y, x), got {value!r}")
    return triple  # type: ignore[return-value]


def conv_output_shape(
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
) -> tuple[int, int, int]:
    """Output grid size ``floor((S + 2p - d (k - 1) - 1) / s) + 1`` per axis (dense conv's formula)."""
    out = tuple(
        (s + 2 * p - d * (k - 1) - 1) // st + 1
        for s, k, st, p, d in zip(spatial_shape, kernel_size, stride, padding, dilation)
    )
    if min(out) < 1:
        raise ConfigError(
            f"sparse conv: input spatial_shape {tuple(spatial_shape)} with kernel_size {tuple(kernel_size)}, "
            f"stride {tuple(stride)}, padding {tuple(padding)}, dilation {tuple(dilation)} leaves an empty "
            f"output grid {out}"
        )
    return out  # type: ignore[return-value]


def linear_keys(indices: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """(V,) int64 keys ``((b * Z + z) * Y + y) * X + x`` of sites (V, 4) ``(b, z, y, x)``; order-preserving."""
    z, y, x = spatial_shape
    idx = indices.long()
    return ((idx[:, 0] * z + idx[:, 1]) * y + idx[:, 2]) * x + idx[:, 3]


def keys_to_indices(keys: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """Inverse of :func:`linear_keys`: (V,) keys -> (V, 4) int64 ``(b, z, y, x)``."""
    z, y, x = spatial_shape
    xs = keys % x
    rest = keys // x
    ys = rest % y
    rest = rest // y
    zs = rest % z
    bs = rest // z
    return torch.stack((bs, zs, ys, xs), dim=1)


def kernel_offsets(kernel_size: Sequence[int], device: torch.device | None = None) -> Tensor:
    """(K, 3) int64 offsets ``(kz, ky, kx)``, flattened row-major (the weight's kernel order)."""
    grids = torch.meshgrid(*(torch.arange(k, device=device) for k in kernel_size), indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], dim=1)  # (K, 3)


@dataclass(eq=False)
class IndicePairs:
    """The index pairs of one sparse conv geometry on one set of sites.

    Attributes:
        kind: ``'subm'``, ``'conv'`` (strided / regular) or ``'inverse'``.
        in_indices: (V_in, 4) the input sites the pairs were built on (the very
            tensor: layers check identity before reusing pairs).
        out_indices: (V_out, 4) the output sites (``in_indices`` itself for subm).
        in_shape, out_shape: input and output ``(Z, Y, X)``.
        kernel_size, stride, padding, dilation: the geometry, as triples; for
            ``inverse`` those of the strided conv it inverts.
        in_idx, out_idx: K tensors each, (n_k,) int64 rows of the input / output
            features paired by offset k.
        identity_offset: for subm, the centre offset whose pairs are every row
            with itself (computed as one dense matmul); None otherwise.
    """

    kind: str
    in_indices: Tensor
    out_indices: Tensor
    in_shape: tuple[int, int, int]
    out_shape: tuple[int, int, int]
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    dilation: tuple[int, int, int]
    in_idx: tuple[Tensor, ...]
    out_idx: tuple[Tensor, ...]
    identity_offset: int | None = None

    @property
    def num_in(self) -> int:
        return self.in_indices.shape[0]

    @property
    def num_out(self) -> int:
        return self.out_indices.shape[0]

    @property
    def num_pairs(self) -> int:
        """Total number of (input, output) pairs over all offsets (the multiply-accumulate count / C_in C_out)."""
        return sum(int(t.numel()) for t in self.in_idx)

    def inverted(self) -> IndicePairs:
        """The pairs of the inverse (transposed) conv: outputs become inputs and vice versa."""
        if self.kind != "conv":
            raise ValueError(f"only the pairs of a strided SparseConv3d can be inverted, these are {self.kind!r}")
        return IndicePairs(
            kind="inverse",
            in_indices=self.out_indices,
            out_indices=self.in_indices,
            in_shape=self.out_shape,
            out_shape=self.in_shape,
            kernel_size=self.kernel_size,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            in_idx=self.out_idx,
            out_idx=self.in_idx,
        )


def build_submanifold_pairs(
    indices: Tensor,
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    dilation: Sequence[int],
) -> IndicePairs:
    """Pairs of a submanifold conv: output sites = input sites, kernel centred on each site.

    Args:
        indices: (V, 4) int64 unique sites ``(b, z, y, x)``.
        spatial_shape: ``(Z, Y, X)``.
        kernel_size: odd kernel sizes ``(kz, ky, kx)``.
        dilation: ``(dz, dy, dx)``.

    Only half of the offsets are searched: offset k and its mirror ``K - 1 - k``
    (the negated displacement) pair the same sites the other way round.
    """
    kernel_size = tuple(kernel_size)
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"SubMConv3d needs odd kernel sizes (a centre), got kernel_size {kernel_size}")
    device = indices.device
    v = indices.shape[0]
    shape = torch.tensor(spatial_shape, device=device)
    keys = linear_keys(indices, spatial_shape)
    sorted_keys, order = torch.sort(keys)
    if v > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        dup = int(sorted_keys[1:][sorted_keys[1:] == sorted_keys[:-1]][0])
        site = keys_to_indices(torch.tensor([dup], device=device), spatial_shape)[0].tolist()
        raise ValueError(
            f"sparse conv: the active sites must be unique, but site (b, z, y, x) = {tuple(site)} appears more "
            f"than once; merge duplicate voxels before the encoder"
        )
    offsets = kernel_offsets(kernel_size, device)
    centre = torch.tensor([(k - 1) // 2 for k in kernel_size], device=device)
    dil = torch.tensor(dilation, device=device)
    num_k = offsets.shape[0]
    mid = num_k // 2
    # How far one step along z / y / x moves a linear key.
    key_step = torch.tensor([spatial_shape[1] * spatial_shape[2], spatial_shape[2], 1], device=device)
    coords = indices[:, 1:]
    in_idx: list[Tensor] = [torch.empty(0, dtype=torch.long, device=device)] * num_k
    out_idx: list[Tensor] = list(in_idx)
    for k in range(mid):
        disp = (offsets[k] - centre) * dil  # (3,) displacement from output to input site
        nb = coords + disp  # (V, 3)
        inside = ((nb >= 0) & (nb < shape)).all(dim=1)
        nb_keys = keys + int((disp * key_step).sum())
        if v == 0:
            continue
        pos = torch.searchsorted(sorted_keys, nb_keys).clamp_(max=v - 1)
        found = inside & (sorted_keys[pos] == nb_keys)
        rows_out = found.nonzero().squeeze(1)  # sites that receive through offset k
        rows_in = order[pos[rows_out]]  # the neighbours they receive from
        in_idx[k], out_idx[k] = rows_in, rows_out
        in_idx[num_k - 1 - k], out_idx[num_k - 1 - k] = rows_out, rows_in  # mirrored displacement
    ar = torch.arange(v, device=device)
    in_idx[mid], out_idx[mid] = ar, ar
    shape3 = tuple(int(s) for s in spatial_shape)
    pad = tuple(d * (k - 1) // 2 for k, d in zip(kernel_size, dilation))
    return IndicePairs(
        kind="subm",
        in_indices=indices,
        out_indices=indices,
        in_shape=shape3,
        out_shape=shape3,
        kernel_size=kernel_size,
        stride=(1, 1, 1),
        padding=pad,
        dilation=tuple(dilation),
        in_idx=tuple(in_idx),
        out_idx=tuple(out_idx),
        identity_offset=mid,
    )


def build_conv_pairs(
    indices: Tensor,
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
) -> IndicePairs:
    """Pairs and output sites of a regular (typically strided) sparse conv.

    Args:
        indices: (V, 4) int64 sites ``(b, z, y, x)``.
        spatial_shape: input ``(Z, Y, X)``.
        kernel_size, stride, padding, dilation: triples ``(z, y, x)``.

    The output sites are every site of the dense output that receives at least
    one active input, sorted by linear key (so by b, then z, y, x).
    """
    device = indices.device
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding, dilation)
    offsets = kernel_offsets(kernel_size, device)
    st = torch.tensor(stride, device=device)
    pad = torch.tensor(padding, device=device)
    dil = torch.tensor(dilation, device=device)
    oshape = torch.tensor(out_shape, device=device)
    coords = indices[:, 1:] + pad  # (V, 3)
    batch = indices[:, :1]
    rows_per_k: list[Tensor] = []
    keys_per_k: list[Tensor] = []
    for k in range(offsets.shape[0]):
        num = coords - offsets[k] * dil  # (V, 3) = o * s when the input reaches output o
        o = torch.div(num, st, rounding_mode="floor")
        ok = ((num >= 0) & (o * st == num) & (o < oshape)).all(dim=1)
        rows = ok.nonzero().squeeze(1)
        rows_per_k.append(rows)
        keys_per_k.append(linear_keys(torch.cat((batch[rows], o[rows]), dim=1), out_shape))
    all_keys = torch.cat(keys_per_k)
    out_keys, inverse = torch.unique(all_keys, sorted=True, return_inverse=True)
    counts = [int(r.numel()) for r in rows_per_k]
    return IndicePairs(
        kind="conv",
        in_indices=indices,
        out_indices=keys_to_indices(out_keys, out_shape),
        in_shape=tuple(int(s) for s in spatial_shape),
        out_shape=out_shape,
        kernel_size=tuple(kernel_size),
        stride=tuple(stride),
        padding=tuple(padding),
        dilation=tuple(dilation),
        in_idx=tuple(rows_per_k),
        out_idx=tuple(torch.split(inverse, counts)),
    )
