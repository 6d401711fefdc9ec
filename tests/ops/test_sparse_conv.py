"""Sparse 3D conv against dense ``conv3d`` / ``conv_transpose3d`` on the densified input (float64)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nsmae.errors import ConfigError, NsmaeError
from nsmae.ops.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    build_conv_pairs,
    conv_output_shape,
    sparse_conv,
)

DT = torch.float64


def _random_sites(batch_size, shape, density, gen):
    """Unique random sites (V, 4) (b, z, y, x), shuffled so that row order carries no structure."""
    occupied = torch.rand((batch_size, *shape), generator=gen) < density
    sites = occupied.nonzero()
    return sites[torch.randperm(sites.shape[0], generator=gen)]


def _densify(features, sites, batch_size, shape):
    """(B, C, Z, Y, X) grid written element by element through advanced indexing (independent of SparseTensor)."""
    grid = torch.zeros(batch_size, features.shape[1], *shape, dtype=features.dtype)
    b, z, y, x = sites.unbind(1)
    grid = grid.permute(0, 2, 3, 4, 1).clone()
    grid[b, z, y, x] = features
    return grid.permute(0, 4, 1, 2, 3)


def _read(grid, sites):
    """Rows of the dense (B, C, Z, Y, X) grid at sites (V, 4)."""
    b, z, y, x = sites.unbind(1)
    return grid.permute(0, 2, 3, 4, 1)[b, z, y, x]


def _torch_weight(layer):
    return layer.weight.permute(0, 4, 1, 2, 3)  # (O, I, kz, ky, kx) for F.conv3d


def _site_set(sites):
    return {tuple(r) for r in sites.tolist()}


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


# ------------------------------------------------------------------------------- submanifold
@pytest.mark.parametrize(
    "kernel_size, dilation, bias",
    [(3, 1, True), ((3, 1, 5), 1, False), (3, (2, 1, 2), True), (1, 1, True)],
)
def test_submanifold_equals_dense_conv_at_active_sites(gen, kernel_size, dilation, bias):
    shape, bsz = (5, 7, 6), 2
    sites = _random_sites(bsz, shape, 0.3, gen)
    feats = torch.randn(sites.shape[0], 3, dtype=DT, generator=gen)
    layer = SubMConv3d(3, 4, kernel_size, dilation=dilation, bias=bias).to(DT)
    out = layer(SparseTensor(feats, sites.int(), shape, bsz))
    assert out.indices is not None and torch.equal(out.indices, sites)
    assert out.spatial_shape == shape and out.features.shape == (sites.shape[0], 4)

    ks = layer.kernel_size
    dil = layer.dilation
    pad = tuple(d * (k - 1) // 2 for k, d in zip(ks, dil))
    dense = F.conv3d(_densify(feats, sites, bsz, shape), _torch_weight(layer), layer.bias, padding=pad, dilation=dil)
    torch.testing.assert_close(out.features, _read(dense, sites), rtol=1e-12, atol=1e-12)


def test_submanifold_hand_worked_neighbours():
    """Two sites one step apart along x with an all-ones 3x3x3 kernel: each sees both features."""
    sites = torch.tensor([[0, 1, 1, 1], [0, 1, 1, 2], [0, 0, 0, 0]])
    feats = torch.tensor([[1.0], [10.0], [100.0]], dtype=DT)
    layer = SubMConv3d(1, 1, 3, bias=False).to(DT)
    with torch.no_grad():
        layer.weight.fill_(1.0)
    out = layer(SparseTensor(feats, sites, (3, 3, 3), 1))
    # (0, 0, 0) is a diagonal neighbour of (1, 1, 1) but not of (1, 1, 2).
    assert out.features.squeeze(1).tolist() == [111.0, 11.0, 101.0]


# ------------------------------------------------------------------------------------ strided
@pytest.mark.parametrize(
    "kernel_size, stride, padding, dilation",
    [
        (3, 2, 1, 1),
        (3, 2, (0, 1, 1), 1),  # SECOND's last stage
        ((3, 1, 1), (2, 1, 1), 0, 1),  # SECOND's conv_out along z
        (2, 2, 0, 1),
        (3, 1, 0, 2),
        ((1, 3, 3), (1, 3, 2), (0, 2, 1), 1),
    ],
)
def test_strided_equals_dense_conv(gen, kernel_size, stride, padding, dilation):
    shape, bsz = (7, 9, 8), 2
    sites = _random_sites(bsz, shape, 0.15, gen)
    feats = torch.randn(sites.shape[0], 3, dtype=DT, generator=gen)
    layer = SparseConv3d(3, 5, kernel_size, stride=stride, padding=padding, dilation=dilation).to(DT)
    out = layer(SparseTensor(feats, sites, shape, bsz))

    kw = dict(stride=layer.stride, padding=layer.padding, dilation=layer.dilation)
    grid = _densify(feats, sites, bsz, shape)
    dense = F.conv3d(grid, _torch_weight(layer), layer.bias, **kw)
    assert out.spatial_shape == tuple(dense.shape[2:])
    # Output sites: where the dense output receives any active input (an all-ones kernel on occupancy).
    occupancy = _densify(torch.ones(sites.shape[0], 1, dtype=DT), sites, bsz, shape)
    reach = F.conv3d(occupancy, torch.ones(1, 1, *layer.kernel_size, dtype=DT), **kw)[:, 0]
    assert _site_set(out.indices) == _site_set(reach.nonzero())
    assert out.indices.shape[0] == len(_site_set(out.indices))
    torch.testing.assert_close(out.features, _read(dense, out.indices), rtol=1e-12, atol=1e-12)


def test_output_shape_formula():
    assert conv_output_shape((41, 1440, 1440), (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1)) == (21, 720, 720)
    assert conv_output_shape((11, 360, 360), (3, 3, 3), (2, 2, 2), (0, 1, 1), (1, 1, 1)) == (5, 180, 180)
    assert conv_output_shape((5, 180, 180), (3, 1, 1), (2, 1, 1), (0, 0, 0), (1, 1, 1)) == (2, 180, 180)
    with pytest.raises(ConfigError, match="empty output grid"):
        conv_output_shape((2, 4, 4), (3, 3, 3), (1, 1, 1), (0, 0, 0), (1, 1, 1))


# ------------------------------------------------------------------------------------ inverse
@pytest.mark.parametrize("kernel_size, stride, padding", [(3, 2, 1), (3, 2, (0, 1, 1)), (2, 2, 0)])
def test_inverse_equals_transposed_dense_conv_at_the_forward_input_sites(gen, kernel_size, stride, padding):
    shape, bsz = (7, 9, 8), 2
    sites = _random_sites(bsz, shape, 0.15, gen)
    x = SparseTensor(torch.randn(sites.shape[0], 3, dtype=DT, generator=gen), sites, shape, bsz)
    down = SparseConv3d(3, 4, kernel_size, stride=stride, padding=padding, indice_key="down").to(DT)
    up = SparseInverseConv3d(4, 2, kernel_size, indice_key="down").to(DT)
    mid = down(x)
    y = up(mid)
    assert y.indices is x.indices and y.spatial_shape == shape

    k, s, p = up.kernel_size, down.stride, down.padding
    size = [(o - 1) * st - 2 * pp + (kk - 1) + 1 for o, st, pp, kk in zip(mid.spatial_shape, s, p, k)]
    out_pad = [full - sz for full, sz in zip(shape, size)]
    w_t = up.weight.permute(4, 0, 1, 2, 3)  # (I, O, kz, ky, kx) for conv_transpose3d
    dense = F.conv_transpose3d(
        _densify(mid.features, mid.indices, bsz, mid.spatial_shape), w_t, up.bias,
        stride=s, padding=p, output_padding=out_pad,
    )
    assert tuple(dense.shape[2:]) == shape
    torch.testing.assert_close(y.features, _read(dense, sites), rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("kind", ["subm", "strided", "inverse"])
def test_gradients_match_dense_reference(gen, kind):
    shape, bsz = (5, 6, 7), 2
    sites = _random_sites(bsz, shape, 0.25, gen)
    feats = torch.randn(sites.shape[0], 3, dtype=DT, generator=gen, requires_grad=True)
    ref_feats = feats.detach().clone().requires_grad_(True)
    if kind == "subm":
        layer = SubMConv3d(3, 4, 3).to(DT)
        out = layer(SparseTensor(feats, sites, shape, bsz))
        dense = F.conv3d(_densify(ref_feats, sites, bsz, shape), _torch_weight(layer), layer.bias, padding=1)
        ref = _read(dense, sites)
        params = [layer.weight, layer.bias]
    elif kind == "strided":
        layer = SparseConv3d(3, 4, 3, stride=2, padding=1).to(DT)
        out = layer(SparseTensor(feats, sites, shape, bsz))
        dense = F.conv3d(_densify(ref_feats, sites, bsz, shape), _torch_weight(layer), layer.bias, stride=2, padding=1)
        ref = _read(dense, out.indices)
        params = [layer.weight, layer.bias]
    else:
        down = SparseConv3d(3, 4, 3, stride=2, padding=1, bias=False, indice_key="d").to(DT)
        up = SparseInverseConv3d(4, 3, 3, indice_key="d").to(DT)
        out = up(down(SparseTensor(feats, sites, shape, bsz)))
        mid = F.conv3d(_densify(ref_feats, sites, bsz, shape), _torch_weight(down), stride=2, padding=1)
        dense = F.conv_transpose3d(mid, up.weight.permute(4, 0, 1, 2, 3), up.bias, stride=2, padding=1,
                                   output_padding=[1 - (s % 2) for s in shape])
        # The sparse chain keeps only mid sites that an active input reached; elsewhere mid is exactly 0.
        ref = _read(dense, sites)
        params = [down.weight, up.weight, up.bias]
    cot = torch.randn(out.features.shape, dtype=DT, generator=gen)
    grads = torch.autograd.grad((out.features * cot).sum(), [feats, *params])
    ref_grads = torch.autograd.grad((ref * cot).sum(), [ref_feats, *params])
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)


def test_gradcheck_sparse_conv(gen):
    sites = _random_sites(1, (3, 4, 4), 0.4, gen)
    feats = torch.randn(sites.shape[0], 2, dtype=DT, generator=gen, requires_grad=True)
    weight = torch.randn(3, 3, 3, 3, 2, dtype=DT, generator=gen, requires_grad=True)
    pairs = build_conv_pairs(sites, (3, 4, 4), (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1))
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, pairs), (feats, weight))


# ------------------------------------------------------------------------------ caching, errors
def test_submanifold_layers_share_pairs_and_strided_outputs_keep_the_cache(gen):
    sites = _random_sites(1, (5, 6, 6), 0.3, gen)
    x = SparseTensor(torch.randn(sites.shape[0], 2, generator=gen), sites, (5, 6, 6), 1)
    a, b = SubMConv3d(2, 2, 3, indice_key="subm1"), SubMConv3d(2, 2, 3)
    y = b(a(x))
    assert y.indice_dict is x.indice_dict
    subm_entries = [v for k, v in x.indice_dict.items() if isinstance(k, tuple)]
    assert len(subm_entries) == 1 and x.indice_dict["subm1"] is subm_entries[0]
    z = SparseConv3d(2, 2, 3, stride=2, padding=1, indice_key="down")(y)
    assert z.indice_dict is x.indice_dict and "down" in x.indice_dict


def test_key_reuse_for_other_sites_or_geometry_is_an_error(gen):
    sites = _random_sites(1, (5, 6, 6), 0.3, gen)
    x = SparseTensor(torch.randn(sites.shape[0], 2, generator=gen), sites, (5, 6, 6), 1)
    y = SubMConv3d(2, 2, 3, indice_key="k")(x)
    with pytest.raises(ConfigError, match="indice_key 'k' already holds.*kernel_size"):
        SubMConv3d(2, 2, 5, indice_key="k")(y)
    down = SparseConv3d(2, 2, 3, stride=2, padding=1)(y)
    with pytest.raises(ConfigError, match="indice_key 'k' already holds.*other sites"):
        SubMConv3d(2, 2, 3, indice_key="k")(down)
    with pytest.raises(ConfigError, match="no SparseConv3d with indice_key 'nope'"):
        SparseInverseConv3d(2, 2, 3, indice_key="nope")(down)
    with pytest.raises(ConfigError, match="an inverse conv needs the key of a SparseConv3d"):
        SparseInverseConv3d(2, 2, 3, indice_key="k")(down)


def test_inverse_checks_kernel_and_sites(gen):
    sites = _random_sites(1, (5, 6, 6), 0.3, gen)
    x = SparseTensor(torch.randn(sites.shape[0], 2, generator=gen), sites, (5, 6, 6), 1)
    mid = SparseConv3d(2, 2, 3, stride=2, padding=1, indice_key="d")(x)
    with pytest.raises(ConfigError, match=r"kernel_size \(2, 2, 2\) differs"):
        SparseInverseConv3d(2, 2, 2, indice_key="d")(mid)
    with pytest.raises(ConfigError, match="must be on the output sites"):
        SparseInverseConv3d(2, 2, 3, indice_key="d")(x)
    with pytest.raises(ConfigError, match="needs the indice_key"):
        SparseInverseConv3d(2, 2, 3, indice_key=None)


def test_constructor_and_input_errors():
    with pytest.raises(ConfigError, match="odd kernel sizes"):
        SubMConv3d(2, 2, 2)
    with pytest.raises(ConfigError, match="stride must be 1"):
        SubMConv3d(2, 2, 3, stride=2)
    with pytest.raises(ConfigError, match="kernel_size must be an int or three ints"):
        SparseConv3d(2, 2, (3, 3))
    with pytest.raises(ConfigError, match="stride and dilation must be >= 1"):
        SparseConv3d(2, 2, 3, stride=0)
    sites = torch.tensor([[0, 0, 0, 0], [0, 1, 2, 3], [0, 1, 2, 3]])
    x = SparseTensor(torch.zeros(3, 2), sites, (2, 3, 4), 1)
    with pytest.raises(ValueError, match=r"site \(b, z, y, x\) = \(0, 1, 2, 3\) appears more than once") as err:
        SubMConv3d(2, 2, 3)(x)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match="expected 4 input channels"):
        SubMConv3d(4, 2, 3)(x)
    with pytest.raises(ValueError, match="features has 2 rows but indices has 3"):
        SparseTensor(torch.zeros(2, 2), sites, (2, 3, 4), 1)
    with pytest.raises(ValueError, match=r"indices must be a \(V, 4\)"):
        SparseTensor(torch.zeros(3, 2), sites[:, :3], (2, 3, 4), 1)
    with pytest.raises(ValueError, match="x coordinates span"):
        SparseTensor(torch.zeros(3, 2), sites, (2, 3, 3), 1).check_bounds()


def test_dense_and_empty_input():
    sites = torch.tensor([[1, 0, 2, 1], [0, 1, 0, 3]], dtype=torch.int32)
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    dense = SparseTensor(feats, sites, (2, 3, 4), 2).dense()
    expected = torch.zeros(2, 2, 2, 3, 4)
    expected[1, :, 0, 2, 1] = torch.tensor([1.0, 2.0])
    expected[0, :, 1, 0, 3] = torch.tensor([3.0, 4.0])
    assert torch.equal(dense, expected)

    empty = SparseTensor(torch.zeros(0, 2), torch.zeros(0, 4, dtype=torch.long), (4, 4, 4), 1)
    out = SparseConv3d(2, 3, 3, stride=2, padding=1)(SubMConv3d(2, 2, 3)(empty))
    assert out.features.shape == (0, 3) and out.spatial_shape == (2, 2, 2)
    assert out.dense().shape == (1, 3, 2, 2, 2)


def test_autocast_runs_in_the_features_dtype(gen):
    sites = _random_sites(1, (4, 5, 5), 0.3, gen)
    x = SparseTensor(torch.randn(sites.shape[0], 3, generator=gen), sites, (4, 5, 5), 1)
    layer = SparseConv3d(3, 2, 3, stride=2, padding=1)
    ref = layer(x).features
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x).features
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ref)
    out.sum().backward()
    assert layer.weight.grad.dtype == torch.float32


# ------------------------------------------------- gather-GEMM / segmented-sum paths (indices.blocks, bags)
def _layer_grads(layer, x_feats, sites, bsz, shape, cot_gen):
    out = layer(SparseTensor(x_feats, sites, shape, bsz))
    cot = torch.randn(out.features.shape, dtype=DT, generator=cot_gen)
    params = [p for p in (layer.weight, layer.bias) if p is not None]
    return out, cot, torch.autograd.grad((out.features * cot).sum(), [x_feats, *params])


@pytest.mark.parametrize(
    "kind, kernel_size, stride, padding, dilation",
    [
        ("subm", 3, 1, 0, 1),
        ("subm", (3, 1, 5), 1, 0, 1),
        ("subm", (5, 3, 3), 1, 0, (1, 2, 2)),
        ("subm", 1, 1, 0, 1),
        ("strided", 3, 2, 1, 1),
        ("strided", 3, 2, (0, 1, 1), 1),
        ("strided", (3, 1, 1), (2, 1, 1), 0, 1),
        ("strided", 2, 2, 0, 1),
        ("strided", 3, 1, 1, 2),
    ],
)
def test_forward_and_gradients_match_float64_dense_conv(gen, kind, kernel_size, stride, padding, dilation):
    """Forward and the gradients of features, weight and bias equal dense conv3d's (float64), batch of 2, sites in
    random row order, channels that differ in and out."""
    shape, bsz = (7, 8, 9), 2
    sites = _random_sites(bsz, shape, 0.3, gen)
    feats = torch.randn(sites.shape[0], 3, dtype=DT, generator=gen, requires_grad=True)
    ref_feats = feats.detach().clone().requires_grad_(True)
    if kind == "subm":
        layer = SubMConv3d(3, 5, kernel_size, dilation=dilation).to(DT)
        pad = tuple(d * (k - 1) // 2 for k, d in zip(layer.kernel_size, layer.dilation))
        kw = dict(padding=pad, dilation=layer.dilation)
    else:
        layer = SparseConv3d(3, 5, kernel_size, stride=stride, padding=padding, dilation=dilation).to(DT)
        kw = dict(stride=layer.stride, padding=layer.padding, dilation=layer.dilation)
    out, cot, grads = _layer_grads(layer, feats, sites, bsz, shape, gen)
    dense = F.conv3d(_densify(ref_feats, sites, bsz, shape), _torch_weight(layer), layer.bias, **kw)
    ref = _read(dense, out.indices)
    torch.testing.assert_close(out.features, ref, rtol=1e-12, atol=1e-12)
    ref_grads = torch.autograd.grad((ref * cot).sum(), [ref_feats, layer.weight, layer.bias])
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)


def _brute_pairs(sites, shape, kind, kernel_size, stride, padding, dilation, out_sites=None):
    """{(k, input row, output row)} by looping over sites and offsets in Python."""
    rows = {tuple(s): r for r, s in enumerate(sites.tolist())}
    out_rows = rows if out_sites is None else {tuple(s): r for r, s in enumerate(out_sites.tolist())}
    offs = [(a, b, c) for a in range(kernel_size[0]) for b in range(kernel_size[1]) for c in range(kernel_size[2])]
    pairs = set()
    for (b, *o), r_out in out_rows.items():
        for k, off in enumerate(offs):
            if kind == "subm":
                i = [oo + (kk - (ks - 1) // 2) * d for oo, kk, ks, d in zip(o, off, kernel_size, dilation)]
            else:
                i = [oo * s - p + kk * d for oo, kk, s, p, d in zip(o, off, stride, padding, dilation)]
            r_in = rows.get((b, *i))
            if r_in is not None:
                pairs.add((k, r_in, r_out))
    return pairs


@pytest.mark.parametrize(
    "kind, kernel_size, stride, padding, dilation",
    [("subm", (3, 3, 3), (1, 1, 1), (0, 0, 0), (1, 1, 1)), ("subm", (3, 5, 3), (1, 1, 1), (0, 0, 0), (2, 1, 2)),
     ("strided", (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1)), ("strided", (2, 3, 1), (2, 1, 1), (0, 1, 0), (1, 1, 1))],
)
def test_pairs_blocks_and_bags_are_consistent(gen, kind, kernel_size, stride, padding, dilation):
    """The per-offset pairs equal a brute-force search; the blocks tile the pair layout in the order of in_idx;
    each output (input) bag holds exactly the layout rows of the pairs into (out of) that row."""
    from nsmae.ops.sparse import build_submanifold_pairs

    shape, bsz = (5, 6, 7), 2
    sites = _random_sites(bsz, shape, 0.35, gen)
    if kind == "subm":
        pairs = build_submanifold_pairs(sites, shape, kernel_size, dilation)
        brute = _brute_pairs(sites, shape, kind, kernel_size, stride, padding, dilation)
    else:
        pairs = build_conv_pairs(sites, shape, kernel_size, stride, padding, dilation)
        brute = _brute_pairs(sites, shape, kind, kernel_size, stride, padding, dilation, pairs.out_indices)
    got = {(k, i, o) for k, (ii, oo) in enumerate(zip(pairs.in_idx, pairs.out_idx))
           for i, o in zip(ii.tolist(), oo.tolist())}
    assert got == brute and sum(t.numel() for t in pairs.in_idx) == len(brute)
    for ii, oo in zip(pairs.in_idx, pairs.out_idx):  # one pair per row and offset, on either side
        assert ii.unique().numel() == ii.numel() and oo.unique().numel() == oo.numel()

    layout = {}  # pair-layout row -> (k, input row, output row)
    for k, start, stop in pairs.blocks:
        assert k != pairs.identity_offset and stop - start == pairs.in_idx[k].numel() > 0
        for j, (i, o) in enumerate(zip(pairs.in_idx[k].tolist(), pairs.out_idx[k].tolist())):
            layout[start + j] = (k, i, o)
    mid = pairs.identity_offset
    assert len(layout) == len(brute) - (pairs.num_in if mid is not None else 0)
    assert sorted(layout) == list(range(len(layout)))
    for bags, side, num in ((pairs.out_bags, 2, pairs.num_out), (pairs.in_bags, 1, pairs.num_in)):
        rows, offsets = bags
        assert offsets.shape == (num + 1,) and offsets[0] == 0 and offsets[-1] == rows.numel() == len(layout)
        for r in range(num):
            bag = rows[offsets[r]:offsets[r + 1]].tolist()
            assert sorted(bag) == sorted(p for p, entry in layout.items() if entry[side] == r)


def test_pairs_without_bags_and_repeated_workspace_use(gen):
    """IndicePairs built by hand (no blocks / bags) get them from ensure_bags; layers of growing and shrinking sizes
    one after the other (the reused scratch buffers) and after release_workspace give the same results."""
    from nsmae.ops.sparse.conv import release_workspace
    from nsmae.ops.sparse.indices import IndicePairs

    sites = _random_sites(1, (5, 6, 6), 0.4, gen)
    feats = torch.randn(sites.shape[0], 2, dtype=DT, generator=gen)
    weight = torch.randn(3, 3, 3, 3, 2, dtype=DT, generator=gen)
    built = build_conv_pairs(sites, (5, 6, 6), (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1))
    bare = IndicePairs(**{f: getattr(built, f) for f in (
        "kind", "in_indices", "out_indices", "in_shape", "out_shape", "kernel_size", "stride", "padding",
        "dilation", "in_idx", "out_idx", "identity_offset")})
    ref = sparse_conv(feats, weight, built)
    torch.testing.assert_close(sparse_conv(feats, weight, bare), ref, rtol=1e-12, atol=1e-12)
    assert bare.blocks == built.blocks

    big = _random_sites(2, (6, 9, 9), 0.5, gen)
    wide = SubMConv3d(2, 6, 3).to(DT)
    small = SubMConv3d(2, 4, 3).to(DT)
    xs = SparseTensor(feats, sites, (5, 6, 6), 1)
    xb = SparseTensor(torch.randn(big.shape[0], 2, dtype=DT, generator=gen), big, (6, 9, 9), 2)
    first = small(xs).features
    wide(xb)
    torch.testing.assert_close(small(xs).features, first, rtol=0, atol=0)
    release_workspace()
    torch.testing.assert_close(small(xs).features, first, rtol=0, atol=0)


def test_row_order_does_not_change_the_result(gen):
    """Permuting the input rows permutes the subm output rows and leaves the strided output (sorted sites) as is."""
    shape = (6, 7, 8)
    sites = _random_sites(2, shape, 0.3, gen)
    feats = torch.randn(sites.shape[0], 3, dtype=DT, generator=gen)
    order = torch.argsort(sites[:, 0] * 10**6 + sites[:, 1] * 10**4 + sites[:, 2] * 100 + sites[:, 3])
    subm = SubMConv3d(3, 2, 3).to(DT)
    down = SparseConv3d(3, 2, 3, stride=2, padding=1).to(DT)
    a = SparseTensor(feats, sites, shape, 2)
    b = SparseTensor(feats[order], sites[order], shape, 2)
    torch.testing.assert_close(subm(b).features, subm(a).features[order], rtol=1e-12, atol=1e-12)
    da, db = down(a), down(b)
    assert torch.equal(da.indices, db.indices)
    torch.testing.assert_close(db.features, da.features, rtol=1e-12, atol=1e-12)


def test_isolated_sites_and_dense_grid(gen):
    """Subm on sites with no neighbours is the centre matmul alone; on a full grid every offset has pairs."""
    sites = torch.tensor([[0, 0, 0, 0], [0, 2, 2, 2], [1, 0, 0, 0]])
    feats = torch.randn(3, 2, dtype=DT, generator=gen)
    layer = SubMConv3d(2, 3, 3, bias=False).to(DT)
    out = layer(SparseTensor(feats, sites, (3, 3, 3), 2))
    torch.testing.assert_close(out.features, feats @ layer.weight[:, 1, 1, 1, :].t(), rtol=1e-12, atol=1e-12)

    shape = (3, 4, 3)
    full = torch.ones(1, *shape).nonzero()
    x = torch.randn(full.shape[0], 2, dtype=DT, generator=gen, requires_grad=True)
    out, cot, grads = _layer_grads(layer, x, full, 1, shape, gen)
    assert len(out.indice_dict) and all(t.numel() for t in next(iter(out.indice_dict.values())).in_idx)
    dense = F.conv3d(_densify(x, full, 1, shape), _torch_weight(layer), padding=1)
    ref = _read(dense, full)
    torch.testing.assert_close(out.features, ref, rtol=1e-12, atol=1e-12)
    ref_grads = torch.autograd.grad((ref * cot).sum(), [x, layer.weight])
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)
