"""TinyConvEncoder: multi-scale shapes, config building, errors."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import ConfigError
from nsmae.models.encoders import TinyConvEncoder
from nsmae.registry import MODELS


def test_shapes_strides_and_gradients():
    model = MODELS.build(dict(type="TinyConvEncoder", in_channels=3, channels=(8, 16, 24)))
    assert model.out_channels == [8, 16, 24] and model.out_strides == [4, 8, 16]
    outs = model(torch.randn(2, 3, 32, 88))
    assert [tuple(o.shape) for o in outs] == [(2, 8, 8, 22), (2, 16, 4, 11), (2, 24, 2, 6)]  # ceil(11 / 2) = 6
    sum(o.mean() for o in outs).backward()
    assert all(p.grad is not None for p in model.parameters())


def test_out_indices_subset():
    model = TinyConvEncoder(channels=(8, 16, 32), out_indices=(1,))
    assert model.out_channels == [16] and model.out_strides == [8] and len(model.stages) == 2
    (out,) = model(torch.randn(1, 3, 16, 16))
    assert out.shape == (1, 16, 2, 2)


def test_errors():
    with pytest.raises(ConfigError, match=r"out_indices must be increasing stage indices in 0..2, got \(3,\)"):
        TinyConvEncoder(out_indices=(3,))
    with pytest.raises(ConfigError, match=r"channels must be positive ints"):
        TinyConvEncoder(channels=())
