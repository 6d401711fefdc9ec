"""nsmae.models.layers: one meaning of norm_cfg / act_cfg (None: no layer), ConvModule's mmcv layout."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from nsmae.errors import ConfigError
from nsmae.models.heads.utils import merge_cfg
from nsmae.models.layers import BN1D_MMDET3D, BN2D_MMDET3D, ConvModule, build_activation, build_norm


def test_build_norm_none_is_no_layer_and_dicts_set_the_arguments():
    assert build_norm(None, 8, "t") is None
    bn = build_norm(BN2D_MMDET3D, 8, "t")
    assert type(bn) is nn.BatchNorm2d and (bn.eps, bn.momentum) == (1e-3, 0.01)
    bn1 = build_norm(BN1D_MMDET3D, 8, "t", dims=1)
    assert type(bn1) is nn.BatchNorm1d and (bn1.eps, bn1.momentum) == (1e-3, 0.01)
    plain = build_norm(dict(type="BN2d"), 8, "t")
    assert (plain.eps, plain.momentum) == (1e-5, 0.1)
    frozen = build_norm(dict(type="SyncBN", requires_grad=False), 8, "t")
    assert type(frozen) is nn.BatchNorm2d and not any(p.requires_grad for p in frozen.parameters())
    gn = build_norm(dict(type="GN", num_groups=4), 8, "t", group_norm=True)
    assert isinstance(gn, nn.GroupNorm) and gn.num_groups == 4


def test_build_norm_errors_name_the_module():
    with pytest.raises(ConfigError, match="SECOND: norm_cfg type must be 'BN'"):
        build_norm(dict(type="GN", num_groups=4), 8, "SECOND")  # GroupNorm only where the module allows it
    with pytest.raises(ConfigError, match="x: norm_cfg type must be 'BN1d'"):
        build_norm(dict(type="BN2d"), 8, "x", dims=1)
    with pytest.raises(ConfigError, match=r"got also \['affine_'\]"):
        build_norm(dict(type="BN", affine_=False), 8, "x")
    with pytest.raises(ConfigError, match="num_groups dividing 8"):
        build_norm(dict(type="GN", num_groups=3), 8, "x", group_norm=True)
    with pytest.raises(ConfigError, match="act_cfg type must be one of"):
        build_activation(dict(type="Tanh"), "x")


def test_conv_module_layout_follows_mmcv():
    with_bn = ConvModule(3, 8, 3, padding=1, norm_cfg=dict(type="BN2d"), act_cfg=dict(type="ReLU", inplace=True))
    assert sorted(with_bn.state_dict()) == ["bn.bias", "bn.num_batches_tracked", "bn.running_mean",
                                            "bn.running_var", "bn.weight", "conv.weight"]
    assert with_bn.activate.inplace
    bare = ConvModule(3, 8, 1)  # norm_cfg=None, act_cfg=None: a conv with a bias, nothing else
    assert sorted(bare.state_dict()) == ["conv.bias", "conv.weight"] and bare.activate is None
    x = torch.randn(2, 3, 5, 5)
    torch.testing.assert_close(bare(x), bare.conv(x))
    gn = ConvModule(3, 8, 1, norm_cfg=dict(type="GN", num_groups=2), act_cfg=dict(type="LeakyReLU",
                                                                                  negative_slope=0.2))
    assert hasattr(gn, "gn") and gn.activate.negative_slope == 0.2


def test_merge_cfg_one_nested_level_and_named_errors():
    defaults = {"a": 1, "sub": {"x": 1.0, "y": 2.0}}
    out = merge_cfg(defaults, {"a": 2, "sub": {"y": 3.0}}, "train_cfg", "SomeHead")
    assert out == {"a": 2, "sub": {"x": 1.0, "y": 3.0}} and defaults["sub"] == {"x": 1.0, "y": 2.0}
    assert merge_cfg(defaults, None, "train_cfg", "SomeHead") == defaults
    with pytest.raises(ConfigError, match=r"SomeHead: unknown train_cfg keys \['b'\]"):
        merge_cfg(defaults, {"b": 1}, "train_cfg", "SomeHead")
    with pytest.raises(ConfigError, match=r"SomeHead: unknown train_cfg.sub keys \['z'\]"):
        merge_cfg(defaults, {"sub": {"z": 1}}, "train_cfg", "SomeHead")
    with pytest.raises(ConfigError, match="SomeHead: train_cfg.sub must be a dict"):
        merge_cfg(defaults, {"sub": 3}, "train_cfg", "SomeHead")
    with pytest.raises(ConfigError, match="SomeHead: test_cfg must be a dict"):
        merge_cfg(defaults, [1], "test_cfg", "SomeHead")
