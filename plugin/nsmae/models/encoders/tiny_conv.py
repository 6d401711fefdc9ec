"""A tiny strided conv image encoder for CPU configs and tests.

A stride-2 stem conv, then one stage per entry of ``channels``: a stride-2 3x3 conv and a 3x3 conv,
each followed by BN and ReLU. Stage ``i`` has stride ``4 * 2**i`` (4, 8, 16 by default) like the
first stages of a ResNet, so the same necks and view-transform settings fit it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn as nn
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.registry import MODELS

__all__ = ["TinyConvEncoder"]


def _conv_bn_relu(in_ch: int, out_ch: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
    )


@MODELS.register_module()
class TinyConvEncoder(nn.Module):
    """Multi-scale conv features at a fraction of a ResNet's cost.

    Args:
        in_channels: input image channels.
        channels: output channels of each stage (the stem has ``channels[0] // 2``, at least 8).
        out_indices: which stages to return, increasing; None returns all.

    Attributes:
        out_channels, out_strides: channels and strides of the returned maps.
    """

    def __init__(self, in_channels: int = 3, channels: Sequence[int] = (16, 32, 64),
                 out_indices: Sequence[int] | None = None):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if not channels or any(c < 1 for c in channels):
            raise ConfigError(f"TinyConvEncoder: channels must be positive ints, got {channels!r}")
        out_indices = tuple(range(len(channels))) if out_indices is None else tuple(int(i) for i in out_indices)
        if not out_indices or any(i not in range(len(channels)) for i in out_indices) or list(
            out_indices
        ) != sorted(set(out_indices)):
            raise ConfigError(
                f"TinyConvEncoder: out_indices must be increasing stage indices in 0..{len(channels) - 1}, "
                f"got {out_indices!r}"
            )
        self.out_indices = out_indices
        stem = max(8, channels[0] // 2)
        self.stem = _conv_bn_relu(in_channels, stem, 2)
        self.stages = nn.ModuleList()
        prev = stem
        for c in channels[: out_indices[-1] + 1]:
            self.stages.append(nn.Sequential(_conv_bn_relu(prev, c, 2), _conv_bn_relu(c, c, 1)))
            prev = c
        self.out_channels = [channels[i] for i in out_indices]
        self.out_strides = [4 * 2**i for i in out_indices]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        """``x`` ``(B, C_in, H, W)`` -> one ``(B, C_i, ceil(H / s_i), ceil(W / s_i))`` map per out index."""
        x = self.stem(x)
        outs = []
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i in self.out_indices:
                outs.append(x)
        return tuple(outs)
