"""Index pairs of sparse 3D convolution: which input row feeds which output row, per kernel offset.

A sparse conv with a kernel of K = kz * ky * kx offsets is, for each offset k,
``out[out_idx[k]] += in[in_idx[k]] @ W[k]``. This module finds those
``(in_idx[k], out_idx[k])`` pairs, once per layer geometry, from the active
sites alone:

- submanifold: every site ``(b, z, y, x)`` gets an int64 linear key on the grid
  padded by the kernel's reach (so a neighbour key never wraps into the next row,
  plane or sample; no bounds checks); the keys are sorted once and the
  neighbours through half of the offsets are found with one ``searchsorted`` per
  kernel row ``(dz, dy)`` on them; the mirrored offsets pair the same sites the
  other way round;
- strided: which kernel index reaches which output coordinate is decided per
  axis and combined by broadcasting into one (K, V) table; one sort of the
  pairs' output keys gives the output sites;
- everything is vectorised over sites and offsets (a handful of Python-level
  loops over kernel rows, none over sites).

Besides the per-offset pairs the builders give the *pair layout* (the pairs of
all offsets but the submanifold centre in one sequence, offset by offset) and
the *bags*: for each output (input) row the layout rows of its pairs, so that
the conv adds up its per-offset products with one segmented sum instead of a
scatter-add per offset (see :class:`IndicePairs`).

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
determine the partner), and so does every input row. The kernel offsets are
flattened row-major over ``(kz, ky, kx)``, the order of the weight layout
``(out, kz, ky, kx, in)`` (spconv's).
"""

from __future__ import annotations

import math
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
            features paired by offset k. Within one offset every row appears at
            most once on either side.
        identity_offset: for subm, the centre offset whose pairs are every row
            with itself (computed as one dense matmul); None otherwise.
        blocks: ``(k, start, stop)`` for every offset with pairs except the
            identity offset: the rows of the *pair layout*, in which
            the pairs of offset k are rows ``start:stop`` in the order of ``in_idx[k]``
            (the conv computes its per-offset products into one buffer in this layout).
        out_bags, in_bags: ``(rows, offsets)`` int64: the pair-layout rows that each
            output (input) row sums, as ``embedding_bag`` takes them: the bag of row r
            is ``rows[offsets[r]:offsets[r + 1]]`` (``offsets`` has V_out + 1 (V_in + 1)
            entries). They turn the scatter-add of the forward (the backward's input
            gradient) into one segmented sum. Built by the pair builders; pairs made
            without them get them from :meth:`ensure_bags`.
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
    blocks: tuple[tuple[int, int, int], ...] | None = None
    out_bags: tuple[Tensor, Tensor] | None = None
    in_bags: tuple[Tensor, Tensor] | None = None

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

    @property
    def layout_rows(self) -> int:
        """Rows of the pair layout (the pairs of all blocks); needs ``blocks``."""
        return max((stop for _, _, stop in self.blocks), default=0)

    @property
    def max_block(self) -> int:
        """Pairs of the largest block; needs ``blocks``."""
        return max((stop - start for _, start, stop in self.blocks), default=0)

    def ensure_bags(self) -> IndicePairs:
        """Fill ``blocks``, ``out_bags`` and ``in_bags`` where missing (a generic sort; the builders make them)."""
        if self.blocks is None:
            blocks, start = [], 0
            for k, i_idx in enumerate(self.in_idx):
                n = int(i_idx.numel())
                if k != self.identity_offset and n:
                    blocks.append((k, start, start + n))
                    start += n
            self.blocks = tuple(blocks)
        empty = torch.empty(0, dtype=torch.long, device=self.in_indices.device)
        if self.out_bags is None:
            self.out_bags = _bags(torch.cat([self.out_idx[k] for k, _, _ in self.blocks] + [empty]), self.num_out)
        if self.in_bags is None:
            self.in_bags = _bags(torch.cat([self.in_idx[k] for k, _, _ in self.blocks] + [empty]), self.num_in)
        return self

    def inverted(self) -> IndicePairs:
        """The pairs of the inverse (transposed) conv: outputs become inputs and vice versa."""
        if self.kind != "conv":
            raise ValueError(f"only the pairs of a strided SparseConv3d can be inverted, these are {self.kind!r}")
        self.ensure_bags()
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
            blocks=self.blocks,
            out_bags=self.in_bags,
            in_bags=self.out_bags,
        )


def _bags(rows: Tensor, num_rows: int) -> tuple[Tensor, Tensor]:
    """CSR bags ``(order, offsets)`` of the pair-layout rows ``0 .. P-1`` by their row ``rows[p]`` (a stable sort,
    on int32 keys where they fit: twice as fast as int64)."""
    keys = rows.int() if num_rows < 2**31 else rows
    order = torch.sort(keys, stable=True).indices
    return order, _offsets(torch.bincount(rows, minlength=num_rows))


def _offsets(counts: Tensor) -> Tensor:
    """(N + 1,) int64 ``[0, c_0, c_0 + c_1, ...]`` of (N,) counts."""
    offsets = counts.new_zeros(counts.shape[0] + 1, dtype=torch.long)
    torch.cumsum(counts, 0, out=offsets[1:])
    return offsets


def _k_major(valid: Tensor) -> tuple[Tensor, Tensor, Tensor, list[int]]:
    """The entries of a (K, V) bool table in k-major order: flat positions ``k * V + row``, rows and ks (P,)
    int64 (rows increasing within a k), and the count of each k (K python ints)."""
    num_k, v = valid.shape
    flat = valid.reshape(-1).nonzero().squeeze(1)  # k * V + row, increasing
    ks = torch.div(flat, v, rounding_mode="floor") if v else flat
    return flat, flat - ks * v, ks, torch.bincount(ks, minlength=num_k).tolist()


def _split(flat: Tensor, counts: Sequence[int]) -> tuple[Tensor, ...]:
    return tuple(torch.split(flat, list(counts))) if counts else ()


def _half_neighbours(sorted_keys: Tensor, kernel_size: Sequence[int], dilation: Sequence[int],
                     padded: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Neighbours of sorted sites through the first half of a submanifold kernel's offsets (k < K / 2).

    Args:
        sorted_keys: (V,) sorted distinct keys of the sites on the padded grid ``padded`` (Z', Y', X').

    Returns:
        found (K / 2, V) bool and pos (K / 2 * V,) int64: sorted site s receives from sorted site
        ``pos[k * V + s]`` through offset k where ``found[k, s]``.

    One ``searchsorted`` per kernel row ``(dz, dy)`` instead of one per offset: the
    sites of a row's window ``x - r dx .. x + r dx`` are the next entries after the
    first key at or above its left end (keys of one padded grid row are consecutive
    integers), so each x offset is one of those few candidates; the centre row's
    left half is the entries just before the site itself.
    """
    v = sorted_keys.numel()
    device = sorted_keys.device
    kz, ky, kx = kernel_size
    dz, dy, dx = dilation
    rz, ry, rx = (kz - 1) // 2, (ky - 1) // 2, (kx - 1) // 2
    half = kz * ky * kx // 2
    found = torch.zeros(half, v, dtype=torch.bool, device=device)
    pos = torch.zeros(half, v, dtype=torch.long, device=device)
    rows = rz * ky + ry  # kernel rows (dz, dy) before the centre row: offsets k = row * kx + xi
    if rows:
        shifts = torch.tensor(
            [((a - rz) * dz * padded[1] + (b - ry) * dy) * padded[2] - rx * dx
             for a, b in (divmod(g, ky) for g in range(rows))],
            device=device,
        )
        left = shifts[:, None] + sorted_keys[None, :]  # (rows, V): key of the window's left end
        first = torch.searchsorted(sorted_keys, left)
        width = (kx - 1) * dx + 1
        cand = first[:, None, :] + torch.arange(width, device=device)[None, :, None]  # (rows, width, V)
        t = sorted_keys.index_select(0, cand.clamp(max=v - 1).view(-1)).view_as(cand) - left[:, None, :]
        t.masked_fill_(cand >= v, -1)  # t: x offset of the candidate from the left end
        found3, pos3 = found[: rows * kx].view(rows, kx, v), pos[: rows * kx].view(rows, kx, v)
        for xi in range(kx):
            target = xi * dx  # at most `target` sites lie between the left end and the wanted one
            hit_any, at = found3[:, xi], pos3[:, xi]
            at.copy_(first)
            for j in range(target + 1):
                hit = t[:, j] == target
                hit_any |= hit
                if j:
                    at.add_(hit, alpha=j)
    site = torch.arange(v, device=device)
    for xi in range(rx):  # the centre row, left of the site: the site `back` to the left is at most `back` before it
        back = (rx - xi) * dx
        k = rows * kx + xi
        for j in range(1, min(back, v - 1) + 1):
            earlier = site[j:] - j
            hit = sorted_keys[j:] - sorted_keys.index_select(0, earlier) == back
            found[k, j:] |= hit
            pos[k, j:] += earlier * hit
    return found, pos.view(-1)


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

    The keys are taken on the grid padded by the kernel's reach ``d (k - 1) / 2`` on
    every side, so a neighbour key never wraps into another row, plane or sample and
    no bounds check is needed. Only half of the offsets are searched
    (:func:`_half_neighbours`): offset k and its mirror ``K - 1 - k`` (the negated
    displacement) pair the same sites the other way round.
    """
    kernel_size = tuple(int(k) for k in kernel_size)
    dilation = tuple(int(d) for d in dilation)
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"SubMConv3d needs odd kernel sizes (a centre), got kernel_size {kernel_size}")
    device = indices.device
    v = indices.shape[0]
    shape3 = tuple(int(s) for s in spatial_shape)
    pad = tuple(d * (k - 1) // 2 for k, d in zip(kernel_size, dilation))
    padded = tuple(s + 2 * p for s, p in zip(shape3, pad))
    idx = indices.long()
    keys = linear_keys(idx + torch.tensor((0, *pad), device=device), padded)
    sorted_keys, order = torch.sort(keys)
    if v > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        same = (sorted_keys[1:] == sorted_keys[:-1]).nonzero()[0, 0]
        site = idx[order[same]].tolist()
        raise ValueError(
            f"sparse conv: the active sites must be unique, but site (b, z, y, x) = {tuple(site)} appears more "
            f"than once; merge duplicate voxels before the encoder"
        )
    num_k = math.prod(kernel_size)
    mid = num_k // 2

    empty = torch.empty(0, dtype=torch.long, device=device)
    in_idx: list[Tensor] = [empty] * num_k
    out_idx: list[Tensor] = [empty] * num_k
    in_idx[mid] = out_idx[mid] = torch.arange(v, device=device)  # the centre: every row with itself
    blocks: list[tuple[int, int, int]] = []
    out_bags = in_bags = (empty, torch.zeros(v + 1, dtype=torch.long, device=device))  # no pairs but the centre
    if v and mid:
        found, pos = _half_neighbours(sorted_keys, kernel_size, dilation, padded)
        flat, rows, ks, counts = _k_major(found)  # half pairs (receiving site, offset), k-major
        nbrs = pos.index_select(0, flat)  # the sites they receive from
        if not torch.equal(order, torch.arange(v, device=device)):  # sorted sites -> feature rows
            rows, nbrs = order.index_select(0, rows), order.index_select(0, nbrs)
        half = rows.numel()
        # Pair layout: the half offsets k = 0 .. K/2 - 1, then their mirrors K - 1 - k in the same order, the
        # same pairs the other way round (rows ``half + p``).
        start = 0
        for k, n in enumerate(counts):
            if n:
                stop = start + n
                out_idx[k], in_idx[k] = rows[start:stop], nbrs[start:stop]
                out_idx[num_k - 1 - k], in_idx[num_k - 1 - k] = nbrs[start:stop], rows[start:stop]
                blocks.append((k, start, stop))
                start = stop
        blocks += [(num_k - 1 - k, half + a, half + b) for k, a, b in blocks]
    if blocks:
        # Output r sums its half pairs p (rows[p] == r) and the mirrors half + p of the pairs it sends
        # (nbrs[p] == r); an input sums the same pairs with the halves swapped.
        out_rows, out_offsets = _bags(torch.cat((rows, nbrs)), v)
        in_rows = torch.remainder(out_rows + half, 2 * half)
        out_bags, in_bags = (out_rows, out_offsets), (in_rows, out_offsets)
    return IndicePairs(
        kind="subm",
        in_indices=indices,
        out_indices=indices,
        in_shape=shape3,
        out_shape=shape3,
        kernel_size=kernel_size,
        stride=(1, 1, 1),
        padding=pad,
        dilation=dilation,
        in_idx=tuple(in_idx),
        out_idx=tuple(out_idx),
        identity_offset=mid,
        blocks=tuple(blocks),
        out_bags=out_bags,
        in_bags=in_bags,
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
    one active input, sorted by linear key (so by b, then z, y, x). Which offsets
    reach which output is decided per axis (``k`` values of each coordinate) and
    combined by broadcasting into one (K, V) table; one sort of the pairs' output
    keys gives the output sites and the output bags.
    """
    kernel_size, stride = tuple(int(k) for k in kernel_size), tuple(int(s) for s in stride)
    padding, dilation = tuple(int(p) for p in padding), tuple(int(d) for d in dilation)
    device = indices.device
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding, dilation)
    v = indices.shape[0]
    idx = indices.long()
    num_k = math.prod(kernel_size)
    ok_axes, o_axes = [], []
    for a in range(3):  # (k_a, V): which kernel index along axis a reaches which output coordinate
        num = idx[None, :, a + 1] + padding[a] - (torch.arange(kernel_size[a], device=device) * dilation[a])[:, None]
        o = torch.div(num, stride[a], rounding_mode="floor")
        ok_axes.append((num >= 0) & (o * stride[a] == num) & (o < out_shape[a]))
        o_axes.append(o)
    valid = (ok_axes[0][:, None, None, :] & ok_axes[1][None, :, None, :] & ok_axes[2][None, None, :, :]).reshape(
        num_k, v
    )
    _, in_rows, ks, counts = _k_major(valid)  # pairs (input row, offset), k-major: the pair layout
    k_zyx = kernel_offsets(kernel_size, device).index_select(0, ks)  # (P, 3)
    out_key = idx[:, 0].index_select(0, in_rows)
    for a in range(3):
        out_key = out_key * out_shape[a] + o_axes[a].view(-1).index_select(0, k_zyx[:, a] * v + in_rows)
    sorted_keys, by_out = torch.sort(out_key, stable=True)  # pair-layout rows grouped by output site
    first = torch.ones_like(sorted_keys, dtype=torch.bool)
    if sorted_keys.numel() > 1:
        torch.ne(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    out_keys = torch.masked_select(sorted_keys, first)
    group = torch.cumsum(first, 0) - 1  # output row of each sorted pair
    out_rows = torch.empty_like(group).scatter_(0, by_out, group)
    starts = first.nonzero().squeeze(1)
    out_offsets = torch.cat((starts, starts.new_tensor([sorted_keys.numel()])))
    blocks, start = [], 0
    for k, n in enumerate(counts):
        if n:
            blocks.append((k, start, start + n))
            start += n
    return IndicePairs(
        kind="conv",
        in_indices=indices,
        out_indices=keys_to_indices(out_keys, out_shape),
        in_shape=tuple(int(s) for s in spatial_shape),
        out_shape=out_shape,
        kernel_size=kernel_size,
        stride=stride,
        padding=padding,
        dilation=dilation,
        in_idx=_split(in_rows, counts),
        out_idx=_split(out_rows, counts),
        blocks=tuple(blocks),
        out_bags=(by_out, out_offsets),
        in_bags=_bags(in_rows, v),
    )
