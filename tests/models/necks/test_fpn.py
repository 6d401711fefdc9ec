"""FPN and GeneralizedLSSFPN: shapes, BEVFusion's parameter layout, and a float64 functional reference."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nsmae.errors import BuildError, ConfigError
from nsmae.models.necks import FPN, GeneralizedLSSFPN
from nsmae.registry import MODELS


def _pyramid(channels, size=(32, 88), batch=2, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    return [torch.randn(batch, c, -(-size[0] // 2**i), -(-size[1] // 2**i), generator=g, dtype=dtype)
            for i, c in enumerate(channels)]


def _bn_eval(x, bn):
    return (x - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps) * \
        bn.weight[:, None, None] + bn.bias[:, None, None]


def test_generalized_lss_fpn_bevfusion_layout_and_shapes():
    neck = MODELS.build(dict(type="GeneralizedLSSFPN", in_channels=[192, 384, 768], out_channels=256, num_outs=3,
                             start_level=0, norm_cfg=dict(type="BN2d", requires_grad=True),
                             act_cfg=dict(type="ReLU", inplace=True),
                             upsample_cfg=dict(mode="bilinear", align_corners=False)))
    sd = neck.state_dict()
    # BEVFusion's Swin-T checkpoints: level 0 fuses 192 + 256, level 1 fuses 384 + 768 channels
    assert tuple(sd["lateral_convs.0.conv.weight"].shape) == (256, 192 + 256, 1, 1)
    assert tuple(sd["lateral_convs.1.conv.weight"].shape) == (256, 384 + 768, 1, 1)
    assert tuple(sd["fpn_convs.1.conv.weight"].shape) == (256, 256, 3, 3)
    assert "fpn_convs.0.bn.running_var" in sd and "lateral_convs.0.conv.bias" not in sd  # no bias before BN
    outs = neck.eval()(_pyramid([192, 384, 768], size=(32, 88), batch=1))
    assert [tuple(o.shape) for o in outs] == [(1, 256, 32, 88), (1, 256, 16, 44)]


def test_generalized_lss_fpn_matches_functional_reference():
    torch.manual_seed(0)
    neck = GeneralizedLSSFPN([4, 6, 8], 5, 3).double()
    for m in neck.modules():  # non-trivial BN statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    neck.eval()
    x = _pyramid([4, 6, 8], size=(9, 13), dtype=torch.float64)

    def block(i, inp):
        lat, fpn = neck.lateral_convs[i], neck.fpn_convs[i]
        y = F.relu(_bn_eval(F.conv2d(inp, lat.conv.weight), lat.bn))
        return F.relu(_bn_eval(F.conv2d(y, fpn.conv.weight, padding=1), fpn.bn))

    up = lambda t, ref: F.interpolate(t, size=ref.shape[2:], mode="bilinear", align_corners=True)  # noqa: E731
    level1 = block(1, torch.cat([x[1], up(x[2], x[1])], 1))
    level0 = block(0, torch.cat([x[0], up(level1, x[0])], 1))
    out = neck(x)
    torch.testing.assert_close(out[1], level1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out[0], level0, rtol=1e-12, atol=1e-12)


def test_fpn_matches_functional_reference_with_maxpool_extra_level():
    torch.manual_seed(1)
    neck = FPN([4, 6, 8], 5, num_outs=4).double().eval()
    x = _pyramid([4, 6, 8], size=(16, 24), dtype=torch.float64)
    lat = [F.conv2d(x[i], neck.lateral_convs[i].conv.weight, neck.lateral_convs[i].conv.bias) for i in range(3)]
    lat[1] = lat[1] + F.interpolate(lat[2], size=lat[1].shape[2:], mode="nearest")
    lat[0] = lat[0] + F.interpolate(lat[1], size=lat[0].shape[2:], mode="nearest")
    ref = [F.conv2d(lat[i], neck.fpn_convs[i].conv.weight, neck.fpn_convs[i].conv.bias, padding=1) for i in range(3)]
    ref.append(ref[-1][:, :, ::2, ::2])  # max_pool2d with kernel 1, stride 2
    out = neck(x)
    assert len(out) == 4
    for o, r in zip(out, ref):
        torch.testing.assert_close(o, r, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", ["on_input", "on_lateral", "on_output"])
def test_fpn_extra_convs_shapes(mode):
    neck = FPN([8, 16, 32, 64], 12, num_outs=5, start_level=1, add_extra_convs=mode, relu_before_extra_convs=True)
    outs = neck(_pyramid([8, 16, 32, 64], size=(64, 64)))
    assert [tuple(o.shape) for o in outs] == [(2, 12, 32, 32), (2, 12, 16, 16), (2, 12, 8, 8), (2, 12, 4, 4),
                                              (2, 12, 2, 2)]


def test_fpn_upsample_with_a_fixed_scale_factor():
    neck = FPN([4, 6], 5, num_outs=2, upsample_cfg=dict(mode="nearest", scale_factor=2)).eval()
    outs = neck(_pyramid([4, 6], size=(16, 24)))
    assert [tuple(o.shape) for o in outs] == [(2, 5, 16, 24), (2, 5, 8, 12)]


def test_errors():
    with pytest.raises(ConfigError, match=r"got 2 input maps, but in_channels=\[4, 6, 8\] names 3 levels"):
        GeneralizedLSSFPN([4, 6, 8], 5, 3)(_pyramid([4, 6]))
    with pytest.raises(ConfigError, match=r"input channels \[4, 7, 8\] do not match in_channels=\[4, 6, 8\]"):
        FPN([4, 6, 8], 5, 3)(_pyramid([4, 7, 8]))
    with pytest.raises(BuildError, match=r"in_channels must be a non-empty list of ints"):
        MODELS.build(dict(type="FPN", in_channels=256, out_channels=5, num_outs=1))
    with pytest.raises(ConfigError, match=r"norm_cfg type must be .BN., .BN2d., .SyncBN. or .GN."):
        GeneralizedLSSFPN([4, 6], 5, 1, norm_cfg=dict(type="LayerNorm"))
    with pytest.raises(ConfigError, match=r"num_outs=2 is fewer than the 3 levels used"):
        FPN([4, 6, 8], 5, num_outs=2)
    with pytest.raises(ConfigError, match=r"at least two levels"):
        GeneralizedLSSFPN([4], 5, 1)
