"""ResNet: shapes, torchvision parameter layout and counts, and freezing that really freezes."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import BuildError, ConfigError
from nsmae.models.encoders import ResNet
from nsmae.registry import MODELS

# torchvision's published parameter counts (resnet18/34/50, IMAGENET1K_V1) minus the classifier
# (fc: 512 * 1000 + 1000 for 18/34, 2048 * 1000 + 1000 for 50).
_TORCHVISION_PARAMS = {18: 11_689_512 - 513_000, 34: 21_797_672 - 513_000, 50: 25_557_032 - 2_049_000}


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_parameter_count_matches_torchvision(depth):
    model = ResNet(depth=depth, out_indices=(0, 1, 2, 3))
    assert sum(p.numel() for p in model.parameters()) == _TORCHVISION_PARAMS[depth]


def test_state_dict_uses_torchvision_names_and_shapes():
    sd18 = ResNet(depth=18, out_indices=(0, 1, 2, 3)).state_dict()
    expected18 = {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.running_mean": (64,),
        "layer1.0.conv1.weight": (64, 64, 3, 3),
        "layer1.1.bn2.weight": (64,),
        "layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "layer2.0.downsample.1.running_var": (128,),
        "layer4.1.conv2.weight": (512, 512, 3, 3),
    }
    for key, shape in expected18.items():
        assert tuple(sd18[key].shape) == shape, key
    sd50 = ResNet(depth=50, out_indices=(0, 1, 2, 3)).state_dict()
    expected50 = {
        "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.conv3.weight": (256, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer3.5.conv2.weight": (256, 256, 3, 3),  # the stride sits on the 3x3 conv (v1.5)
        "layer4.2.bn3.weight": (2048,),
    }
    for key, shape in expected50.items():
        assert tuple(sd50[key].shape) == shape, key
    assert not any(k.startswith("fc.") for k in sd50)


@pytest.mark.parametrize(("depth", "channels"), [(18, [64, 128, 256, 512]), (50, [256, 512, 1024, 2048])])
def test_output_shapes_and_strides(depth, channels):
    model = ResNet(depth=depth, out_indices=(0, 1, 2, 3)).eval()
    assert model.out_channels == channels
    assert model.out_strides == [4, 8, 16, 32]
    with torch.no_grad():
        outs = model(torch.randn(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(2, c, 64 // s, 96 // s) for c, s in zip(channels, [4, 8, 16, 32])]


def test_default_out_indices_and_stages_after_the_last_are_not_built():
    model = ResNet(depth=18)
    assert model.out_indices == (1, 2, 3) and model.out_strides == [8, 16, 32]
    short = ResNet(depth=18, out_indices=(0, 1))
    assert not hasattr(short, "layer3")
    outs = short(torch.randn(1, 3, 32, 32))
    assert [tuple(o.shape) for o in outs] == [(1, 64, 8, 8), (1, 128, 4, 4)]
    outs[1].sum().backward()
    assert all(p.grad is not None for p in short.parameters())  # nothing unused (DDP-safe)


def test_frozen_stages_really_freeze():
    torch.manual_seed(0)
    model = ResNet(depth=18, out_indices=(0, 1, 2, 3), frozen_stages=2)
    model.train()
    frozen_prefixes = ("conv1.", "bn1.", "layer1.", "layer2.")
    params = dict(model.named_parameters())
    for name, p in params.items():
        assert p.requires_grad == (not name.startswith(frozen_prefixes)), name
    buffers_before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.1)  # every parameter handed over
    for _ in range(2):
        opt.zero_grad()
        sum(o.square().mean() for o in model(torch.randn(2, 3, 64, 64))).backward()
        opt.step()
    after = model.state_dict()
    for name, value in after.items():
        changed = not torch.equal(value, buffers_before[name])
        if name.startswith(frozen_prefixes):
            # weights AND BatchNorm running statistics of frozen stages stay as they were
            assert not changed, name
        elif name.endswith(("weight", "bias", "running_mean")):
            assert changed, name
    # frozen BN layers are in eval mode even after model.train()
    assert not model.bn1.training and not model.layer2[0].bn1.training and model.layer3[0].bn1.training


def test_norm_eval_keeps_running_stats():
    model = ResNet(depth=18, out_indices=(0,), norm_eval=True).train()
    before = model.layer1[0].bn1.running_mean.clone()
    model(torch.randn(2, 3, 32, 32))
    assert torch.equal(before, model.layer1[0].bn1.running_mean)
    assert all(p.requires_grad for p in model.parameters())


def test_built_from_config_and_errors():
    model = MODELS.build(dict(type="ResNet", depth=34, out_indices=[3]))
    assert model.out_channels == [512]
    with pytest.raises(BuildError, match=r"depth must be one of \[18, 34, 50, 101\], got 20"):
        MODELS.build(dict(type="ResNet", depth=20))
    with pytest.raises(ConfigError, match=r"out_indices must be increasing stage indices in 0..3, got \(2, 1\)"):
        ResNet(out_indices=(2, 1))
    with pytest.raises(ConfigError, match=r"frozen_stages=3 exceeds the 2 stages built"):
        ResNet(out_indices=(0, 1), frozen_stages=3)
