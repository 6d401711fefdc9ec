"""SECOND and SECONDFPN: shapes of the reference layouts, the deconv against an einsum reference, freezing."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.backbones import SECOND, SECONDFPN
from nsmae.registry import MODELS


def test_second_block_strides_and_channels():
    net = MODELS.build(dict(type="SECOND", in_channels=6, out_channels=[4, 5, 7], layer_nums=[1, 2, 1],
                            layer_strides=[2, 2, 2])).eval()
    outs = net(torch.randn(2, 6, 24, 20))
    assert [tuple(o.shape) for o in outs] == [(2, 4, 12, 10), (2, 5, 6, 5), (2, 7, 3, 3)]
    assert len(net.blocks[1]) == 3 * (1 + 2)  # (conv, bn, relu) x (first + layer_nums)


def test_second_equals_its_conv_stack_in_float64():
    """Block 0 is conv(stride) -> BN -> ReLU -> conv -> BN -> ReLU; written out with F.conv2d."""
    gen = torch.Generator().manual_seed(0)
    net = SECOND(3, out_channels=(4,), layer_nums=(1,), layer_strides=(2,)).double().eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3, generator=gen)
                m.running_var.uniform_(0.5, 2.0, generator=gen)
    x = torch.randn(1, 3, 9, 8, dtype=torch.float64, generator=gen)
    conv1, bn1, _, conv2, bn2, _ = net.blocks[0]

    def bn(h, m):
        return (h - m.running_mean[:, None, None]) / torch.sqrt(m.running_var[:, None, None] + m.eps) \
            * m.weight[:, None, None] + m.bias[:, None, None]

    h = torch.relu(bn(F.conv2d(x, conv1.weight, stride=2, padding=1), bn1))
    ref = torch.relu(bn(F.conv2d(h, conv2.weight, padding=1), bn2))
    assert bn1.eps == 1e-3 and bn1.momentum == 0.01
    torch.testing.assert_close(net(x)[0], ref, rtol=1e-12, atol=1e-12)


def test_second_fpn_deconv_matches_einsum_reference():
    gen = torch.Generator().manual_seed(1)
    fpn = SECONDFPN(in_channels=(3, 2), out_channels=(4, 5), upsample_strides=(1, 2)).double().eval()
    a = torch.randn(2, 3, 6, 4, dtype=torch.float64, generator=gen)
    b = torch.randn(2, 2, 3, 2, dtype=torch.float64, generator=gen)
    out = fpn([a, b])
    assert out.shape == (2, 9, 6, 4) and fpn.out_channels == 9
    w0 = fpn.deblocks[0][0].weight  # (3, 4, 1, 1) transposed conv, stride 1
    w1 = fpn.deblocks[1][0].weight  # (2, 5, 2, 2) kernel = stride = 2: each cell becomes a 2 x 2 block
    up0 = torch.einsum("bcyx,co->boyx", a, w0[:, :, 0, 0])
    up1 = torch.einsum("bcyx,coij->boyixj", b, w1).reshape(2, 5, 6, 4)
    scale = 1 / (1 + 1e-3) ** 0.5  # fresh BatchNorm in eval mode: (x - 0) / sqrt(1 + eps)
    torch.testing.assert_close(out, torch.relu(torch.cat([up0, up1], 1) * scale), rtol=1e-12, atol=1e-12)


def test_bevfusion_neck_layout_and_downsampling():
    # BEVFusion nuScenes: SECOND(256 -> (128, 256), strides (1, 2)) + SECONDFPN(strides (1, 2), conv for 1).
    second = SECOND(8, out_channels=(4, 6), layer_nums=(1, 1), layer_strides=(1, 2))
    fpn = SECONDFPN(in_channels=(4, 6), out_channels=(5, 5), upsample_strides=(1, 2), use_conv_for_no_stride=True)
    assert isinstance(fpn.deblocks[0][0], torch.nn.Conv2d)
    assert fpn(second(torch.randn(1, 8, 18, 18))).shape == (1, 10, 18, 18)
    down = SECONDFPN(in_channels=(4, 6), out_channels=(3, 3), upsample_strides=(0.5, 1))
    assert isinstance(down.deblocks[0][0], torch.nn.Conv2d) and down.deblocks[0][0].stride == (2, 2)
    assert down([torch.randn(1, 4, 8, 8), torch.randn(1, 6, 4, 4)]).shape == (1, 6, 4, 4)


def test_frozen_backbone_and_neck_are_unchanged_by_an_optimizer_step():
    second = SECOND(3, out_channels=(4, 4), layer_nums=(1, 1), layer_strides=(1, 2), frozen=True)
    fpn = SECONDFPN(in_channels=(4, 4), out_channels=(2, 2), upsample_strides=(1, 2))
    fpn.freeze()
    head = torch.nn.Conv2d(4, 1, 1)
    model = torch.nn.ModuleList([second, fpn, head]).train()
    assert not any(p.requires_grad for p in [*second.parameters(), *fpn.parameters()])
    before = [{k: v.clone() for k, v in m.state_dict().items()} for m in (second, fpn)]
    opt = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.1)
    x = torch.randn(2, 3, 8, 8, requires_grad=True)  # a trainable input upstream: gradients flow through
    head(fpn(second(x))).square().mean().backward()
    opt.step()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for m, state in zip((second, fpn), before):
        for k, v in m.state_dict().items():
            assert torch.equal(v, state[k]), k


def test_errors():
    with pytest.raises(ConfigError, match="one entry per block"):
        SECOND(4, out_channels=(4, 4), layer_nums=(1,), layer_strides=(2, 2))
    with pytest.raises(ConfigError, match="norm_cfg type must be 'BN'"):
        SECOND(4, norm_cfg=dict(type="GN"))
    with pytest.raises(ConfigError, match="must be 1 / integer"):
        SECONDFPN(in_channels=(4,), out_channels=(4,), upsample_strides=(0.3,))
    with pytest.raises(ValueError, match=r"expected a \(B, 4, Y, X\) BEV map") as err:
        SECOND(4)(torch.zeros(1, 3, 8, 8))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    fpn = SECONDFPN(in_channels=(2, 2), out_channels=(2, 2), upsample_strides=(1, 2))
    with pytest.raises(DataError, match="the resampled maps differ in size"):
        fpn([torch.zeros(1, 2, 9, 9), torch.zeros(1, 2, 5, 5)])
