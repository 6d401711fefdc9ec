"""ConvFuser and ConcatFuser: shapes, channel order, a float64 conv reference, errors, freezing."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nsmae.errors import ConfigError, NsmaeError
from nsmae.models.fusers import ConcatFuser, ConvFuser
from nsmae.registry import MODELS


def test_concat_fuser_keeps_list_order():
    cam, lidar = torch.randn(2, 3, 5, 4), torch.randn(2, 2, 5, 4)
    out = MODELS.build(dict(type="ConcatFuser", in_channels=[3, 2]))([cam, lidar])
    assert out.shape == (2, 5, 5, 4)
    assert torch.equal(out[:, :3], cam) and torch.equal(out[:, 3:], lidar)
    assert ConcatFuser()([lidar]).shape == (2, 2, 5, 4)


def test_conv_fuser_is_conv_bn_relu_of_the_concatenation():
    gen = torch.Generator().manual_seed(0)
    fuser = MODELS.build(dict(type="ConvFuser", in_channels=[3, 2], out_channels=4)).double().eval()
    with torch.no_grad():
        fuser.bn.running_mean.uniform_(-0.5, 0.5, generator=gen)
        fuser.bn.running_var.uniform_(0.5, 2.0, generator=gen)
    cam = torch.randn(2, 3, 6, 5, dtype=torch.float64, generator=gen)
    lidar = torch.randn(2, 2, 6, 5, dtype=torch.float64, generator=gen)
    out = fuser([cam, lidar])
    assert out.shape == (2, 4, 6, 5) and fuser.out_channels == 4
    bn = fuser.bn
    h = F.conv2d(torch.cat([cam, lidar], 1), fuser.conv.weight, padding=1)
    ref = torch.relu((h - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
                     * bn.weight[:, None, None] + bn.bias[:, None, None])
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    assert fuser.conv.bias is None and fuser.conv.kernel_size == (3, 3)


def test_frozen_fuser_is_unchanged_by_an_optimizer_step():
    fuser = ConvFuser([2, 2], 3, frozen=True).train()
    before = {k: v.clone() for k, v in fuser.state_dict().items()}
    cam = torch.randn(1, 2, 4, 4, requires_grad=True)
    opt = torch.optim.AdamW([*fuser.parameters(), cam], lr=0.1, weight_decay=0.1)
    fuser([cam, torch.randn(1, 2, 4, 4)]).square().mean().backward()
    opt.step()
    assert all(not p.requires_grad for p in fuser.parameters()) and not fuser.bn.training
    for k, v in fuser.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_errors():
    with pytest.raises(ConfigError, match="in_channels must be a list of positive ints"):
        ConvFuser(5, 3)
    fuser = ConvFuser([3, 2], 4)
    with pytest.raises(ValueError, match="same B, Y and X") as err:
        fuser([torch.zeros(1, 3, 4, 4), torch.zeros(1, 2, 4, 5)])
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match=r"expected channels \[3, 2\]"):
        fuser([torch.zeros(1, 2, 4, 4), torch.zeros(1, 3, 4, 4)])
    with pytest.raises(TypeError, match="non-empty list"):
        ConcatFuser()(torch.zeros(1, 2, 4, 4))
