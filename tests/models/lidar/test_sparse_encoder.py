"""SparseEncoder: shapes, the receptive field of one voxel (hand-worked), a masked dense float64 reference, freezing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nsmae.errors import ConfigError, NsmaeError
from nsmae.models.lidar import SparseBasicBlock, SparseConvModule, SparseEncoder
from nsmae.registry import MODELS
from nsmae.structures import Geometry

DT = torch.float64
# BEVFusion's nuScenes layout (paddings in our (z, y, x) order), with few channels to stay fast.
SMALL_BEVFUSION = dict(
    base_channels=4,
    output_channels=3,
    encoder_channels=((4, 4, 5), (5, 5, 6), (6, 6, 7), (7, 7)),
    encoder_paddings=((0, 0, 1), (0, 0, 1), (0, 0, (0, 1, 1)), (0, 0)),
    block_type="basicblock",
)
#: The paper geometries: SECOND on KITTI (0.05 x 0.05 x 0.1 m) and BEVFusion on nuScenes (0.075 x 0.075 x 0.2 m).
KITTI_SECOND = Geometry([0, -40, -3, 70.4, 40, 1], [0.05, 0.05, 0.1])  # sparse_shape (41, 1600, 1408)
NUSCENES_BEVFUSION = Geometry([-54, -54, -5, 54, 54, 3], [0.075, 0.075, 0.2])  # sparse_shape (41, 1440, 1440)


def _grid(sparse_shape) -> Geometry:
    """A 1 m geometry whose sparse encoder grid is ``sparse_shape`` ``(Z + 1, Y, X)``."""
    z1, y, x = sparse_shape
    return Geometry([0, 0, 0, x, y, z1 - 1], [1, 1, 1])


def _randomise_norms(model, gen):
    """Non-trivial eval-mode BatchNorm: random running stats and affine parameters."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.1)


# ------------------------------------------------------------------ masked dense reference (float64)
def _bn(x, bn):
    shape = (1, -1, 1, 1, 1)
    return (x - bn.running_mean.view(shape)) / torch.sqrt(bn.running_var.view(shape) + bn.eps) * bn.weight.view(
        shape
    ) + bn.bias.view(shape)


def _dense_conv(x, mask, conv):
    """A sparse conv as dense conv3d + the mask of its output sites: (B, C, Z, Y, X), (B, 1, Z, Y, X)."""
    w = conv.weight.permute(0, 4, 1, 2, 3)  # (O, I, kz, ky, kx)
    if type(conv).__name__ == "SubMConv3d":
        pad = tuple((k - 1) // 2 for k in conv.kernel_size)
        return F.conv3d(x, w, conv.bias, padding=pad) * mask, mask
    kw = dict(stride=conv.stride, padding=conv.padding)
    new_mask = (F.conv3d(mask, torch.ones(1, 1, *conv.kernel_size, dtype=x.dtype), **kw) > 0).to(x.dtype)
    return F.conv3d(x, w, conv.bias, **kw) * new_mask, new_mask


def _dense_module(m, x, mask):
    if isinstance(m, SparseBasicBlock):
        h, mask = _dense_conv(x, mask, m.conv1)
        h = torch.relu(_bn(h, m.bn1)) * mask
        h, mask = _dense_conv(h, mask, m.conv2)
        return torch.relu(_bn(h, m.bn2) + x) * mask, mask
    assert isinstance(m, SparseConvModule)
    for step in m.order:
        if step == "conv":
            x, mask = _dense_conv(x, mask, m.conv)
        elif step == "norm":
            x = _bn(x, m.norm) * mask
        else:
            x = torch.relu(x)
    return x, mask


def _dense_encoder(enc, feats, coords, batch_size):
    z, y, x = enc.sparse_shape
    grid = torch.zeros(batch_size, z, y, x, feats.shape[1], dtype=feats.dtype)
    grid[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    grid = grid.permute(0, 4, 1, 2, 3)
    mask = (grid.abs().sum(1, keepdim=True) > 0).to(feats.dtype)
    modules = [enc.conv_input] + [b for stage in enc.encoder_layers for b in stage] + [enc.conv_out]
    for m in modules:
        grid, mask = _dense_module(m, grid, mask)
    b, c, zz, yy, xx = grid.shape
    return grid.reshape(b, c * zz, yy, xx)


@pytest.mark.parametrize(
    "block_type, order",
    [("basicblock", ("conv", "norm", "act")), ("conv_module", ("conv", "norm", "act")),
     ("conv_module", ("norm", "act", "conv"))],
)
def test_encoder_equals_masked_dense_network(block_type, order):
    gen = torch.Generator().manual_seed(0)
    shape = (41, 16, 12)
    if block_type == "basicblock":
        enc = SparseEncoder(4, _grid(shape), order=order, **SMALL_BEVFUSION)
    else:
        enc = SparseEncoder(4, _grid(shape), order=order, base_channels=4, output_channels=3,
                            encoder_channels=((4,), (5, 5), (6, 6), (6, 6)),
                            encoder_paddings=((1,), (1, 1), (1, 1), ((0, 1, 1), 1)))
    assert enc.sparse_shape == shape
    enc = enc.to(DT).eval()
    with torch.no_grad():
        _randomise_norms(enc, gen)
    occupied = torch.rand(2, *shape, generator=gen) < 0.02
    coords = occupied.nonzero()
    coords = coords[torch.randperm(len(coords), generator=gen)]
    feats = torch.randn(len(coords), 4, dtype=DT, generator=gen)
    out = enc(feats, coords, 2)
    with torch.no_grad():
        ref = _dense_encoder(enc, feats, coords, 2)
    assert out.shape == ref.shape == (2, 3 * enc.output_shape[0], 2, 2)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


# ------------------------------------------------------------------------------- shapes
def test_output_shapes_of_the_reference_layouts():
    # mmdet3d SECOND (KITTI) layout: z 41 -> 21 -> 11 -> 5 -> 2, stride 8 in y and x.
    second = SparseEncoder(4, KITTI_SECOND)
    assert second.sparse_shape == (41, 1600, 1408)
    assert second.output_shape == (2, 200, 176) and second.out_channels == 256
    # BEVFusion nuScenes layout at 0.075 m: e_L^BEV is (B, 256, 180, 180).
    bevfusion = SparseEncoder(
        5, NUSCENES_BEVFUSION, base_channels=16, output_channels=128, block_type="basicblock",
        encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128)),
        encoder_paddings=SMALL_BEVFUSION["encoder_paddings"],
    )
    assert bevfusion.sparse_shape == (41, 1440, 1440)
    assert bevfusion.output_shape == (2, 180, 180) and bevfusion.out_channels == 256
    built = MODELS.build(dict(type="SparseEncoder", in_channels=4, **SMALL_BEVFUSION),
                         context={"geometry": dict(point_cloud_range=[0, 0, 0, 48, 64, 40], voxel_size=[1, 1, 1])})
    assert built.sparse_shape == (41, 64, 48)
    coords = torch.tensor([[0, 3, 10, 7], [1, 40, 63, 47], [1, 0, 0, 0]])
    bev = built(torch.randn(3, 4), coords.int(), 2)
    assert bev.shape == (2, built.out_channels, 8, 6) and built.out_channels == 3 * 2


def test_single_voxel_reaches_only_its_receptive_field():
    """One voxel at (z, y, x) = (20, 13, 20) in a 41 x 32 x 32 grid, worked by hand.

    A strided 3x3x3 conv (stride 2, padding p) sends input i to outputs o with 2 o = i + p - k, k in {0, 1, 2}:
      y: 13 -> {6, 7} -> {3, 4} -> {1, 2}          (p = 1, 1, 1)
      x: 20 -> {10} -> {5} -> {2, 3}               (p = 1, 1, 1)
      z: 20 -> {10} -> {5} -> {2} (p = 1, 1, 0), then conv_out (k 3, s 2, p 0): {0, 1}.
    So e_L^BEV is non-zero exactly at rows y in {1, 2} x columns x in {2, 3}, in both z-channel blocks.
    """
    enc = SparseEncoder(2, _grid((41, 32, 32)), **SMALL_BEVFUSION).eval()
    with torch.no_grad():
        for p in enc.parameters():  # positive weights and features: every active output is > 0
            p.copy_(p.abs() + 0.01)
    bev = enc(torch.ones(1, 2), torch.tensor([[0, 20, 13, 20]]), 1)
    assert bev.shape == (1, 3 * 2, 4, 4)
    nonzero = {(y, x) for y, x in (bev[0].abs().sum(0) > 0).nonzero().tolist()}
    assert nonzero == {(1, 2), (1, 3), (2, 2), (2, 3)}
    assert (bev[0, :, 1:3, 2:4] > 0).all()  # both z' blocks (channels c * 2 + z') are reached


def test_samples_of_a_batch_do_not_mix():
    gen = torch.Generator().manual_seed(1)
    enc = SparseEncoder(3, _grid((41, 24, 24)), **SMALL_BEVFUSION).eval()
    coords = torch.cat([(torch.rand(2, 41, 24, 24, generator=gen) < 0.03).nonzero()])
    feats = torch.randn(len(coords), 3, generator=gen)
    both = enc(feats, coords, 2)
    first = coords[:, 0] == 0
    alone = enc(feats[first], coords[first], 1)
    torch.testing.assert_close(both[:1], alone)


NUSCENES = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"


@pytest.mark.skipif(not NUSCENES.is_dir(), reason="shared nuScenes sample not present")
def test_real_nuscenes_sweep_at_the_paper_geometry():
    """The real LIDAR_TOP sweep at 0.075 x 0.075 x 0.2 m in x, y in [-54, 54], z in [-5, 3] (grid 41 x 1440 x 1440).

    Stride-8 downsampling by three k3 s2 p1 convs reaches floor(i / 8) from every input i and nothing
    further than one cell from it, so the non-zero BEV cells contain every 0.6 m cell with a point and lie
    within one cell of such a cell.
    """
    (path,) = NUSCENES.glob("*LIDAR_TOP*.pcd.bin")
    pts = torch.from_numpy(np.fromfile(path, dtype=np.float32).reshape(-1, 5))
    lo, vs = torch.tensor([-54.0, -54.0, -5.0]), torch.tensor([0.075, 0.075, 0.2])
    cell = ((pts[:, :3] - lo) / vs).floor().long()  # (P, 3) x, y, z
    keep = ((cell >= 0) & (cell < torch.tensor([1440, 1440, 40]))).all(1)
    cell, pts = cell[keep], pts[keep]
    keys, inverse = torch.unique((cell[:, 2] * 1440 + cell[:, 1]) * 1440 + cell[:, 0], return_inverse=True)
    feats = torch.zeros(len(keys), 4).index_add_(0, inverse, pts[:, :4])
    feats /= torch.bincount(inverse, minlength=len(keys)).unsqueeze(1)  # mean VFE
    coords = torch.stack([torch.zeros_like(keys), keys // 1440**2, keys // 1440 % 1440, keys % 1440], 1)
    assert len(keys) > 15000

    enc = SparseEncoder(4, NUSCENES_BEVFUSION, **SMALL_BEVFUSION).eval()
    with torch.no_grad():
        for p in enc.parameters():
            p.copy_(p.abs() + 0.01)
        feats = feats.abs() + 0.01  # positive inputs and weights: every reached cell is > 0
        bev = enc(feats, coords, 1)
    assert bev.shape == (1, 3 * 2, 180, 180) and torch.isfinite(bev).all()
    active = bev[0].sum(0) > 0
    occupied = torch.zeros(180, 180, dtype=torch.bool)
    occupied[coords[:, 2] // 8, coords[:, 3] // 8] = True
    assert active[occupied].all()
    near = F.max_pool2d(occupied[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
    assert not active[~near].any()
    assert active.sum() > occupied.sum()  # the ring of neighbours is reached too


# ------------------------------------------------------------------------------- freezing, errors
def test_frozen_encoder_is_unchanged_by_an_optimizer_step():
    gen = torch.Generator().manual_seed(2)
    enc = SparseEncoder(3, _grid((41, 16, 16)), **SMALL_BEVFUSION, frozen=True)
    head = torch.nn.Conv2d(enc.out_channels, 1, 1)
    model = torch.nn.ModuleDict(dict(enc=enc, head=head)).train()
    assert all(not p.requires_grad for p in enc.parameters())
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    head_before = head.weight.clone()
    opt = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.1)
    coords = (torch.rand(1, 41, 16, 16, generator=gen) < 0.05).nonzero()
    loss = head(enc(torch.randn(len(coords), 3, generator=gen), coords, 1)).square().mean()
    loss.backward()
    opt.step()
    for k, v in enc.state_dict().items():  # parameters and BatchNorm running statistics
        assert torch.equal(v, before[k]), k
    assert not torch.equal(head.weight, head_before)

    unfrozen = SparseEncoder(3, _grid((41, 16, 16)), **SMALL_BEVFUSION)
    assert all(p.requires_grad for p in unfrozen.parameters())
    unfrozen.freeze()
    assert all(not p.requires_grad for p in unfrozen.parameters()) and not unfrozen.train().conv_out.norm.training


def test_encoder_errors():
    grid = _grid((41, 16, 16))
    with pytest.raises(ConfigError, match="SparseEncoder needs a geometry"):
        SparseEncoder(4)
    with pytest.raises(ConfigError, match="block_type must be"):
        SparseEncoder(4, grid, block_type="resnet")
    with pytest.raises(ConfigError, match="encoder_paddings must have one entry per layer"):
        SparseEncoder(4, grid, encoder_paddings=((1,), (1, 1, 1)))
    with pytest.raises(ConfigError, match="identity shortcut needs in_channels == out_channels"):
        SparseEncoder(4, grid, base_channels=8, encoder_channels=((4, 4, 5), (5, 5, 6), (6, 6, 7), (7, 7)),
                      encoder_paddings=SMALL_BEVFUSION["encoder_paddings"], block_type="basicblock")
    with pytest.raises(ConfigError, match="norm_cfg type must be 'BN1d'"):
        SparseEncoder(4, grid, norm_cfg=dict(type="GN"))
    enc = SparseEncoder(4, grid, **SMALL_BEVFUSION)
    with pytest.raises(ValueError, match=r"voxel_features must be \(V, 4\)") as err:
        enc(torch.zeros(2, 5), torch.zeros(2, 4, dtype=torch.long), 1)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match=r"y coordinates span \[16, 16\] but must lie in \[0, 15\]"):
        enc(torch.zeros(1, 4), torch.tensor([[0, 0, 16, 0]]), 1)
    with pytest.raises(ValueError, match=r"b coordinates span \[1, 1\]"):
        enc(torch.zeros(1, 4), torch.tensor([[1, 0, 0, 0]]), 1)
