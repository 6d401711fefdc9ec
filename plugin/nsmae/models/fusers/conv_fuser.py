"""Fusers of BEV maps from several modalities: ``ConvFuser`` (BEVFusion) and ``ConcatFuser``.

Both take a list of BEV maps ``(B, C_i, Y, X)`` on the same grid (rows along y,
columns along x, origin at (x_min, y_min)), e.g. ``[e_I^BEV, e_L^BEV]``, and
concatenate them along channels in list order; ``ConvFuser`` then mixes them
with a 3x3 conv + BatchNorm2d + ReLU, as BEVFusion does
(``in_channels=[80, 256], out_channels=256`` on nuScenes).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.registry import MODELS

__all__ = ["ConcatFuser", "ConvFuser"]


def _concat(inputs: Sequence[Tensor], in_channels: tuple[int, ...] | None, who: str) -> Tensor:
    if isinstance(inputs, Tensor):
        raise TypeError(f"{who}: expected a non-empty list of (B, C_i, Y, X) BEV maps, got {type(inputs).__name__}")
    if not inputs:
        raise ValueError(f"{who}: expected a non-empty list of (B, C_i, Y, X) BEV maps, got {type(inputs).__name__}")
    shapes = [tuple(x.shape) for x in inputs]
    if any(len(s) != 4 for s in shapes) or len({(s[0],) + s[2:] for s in shapes}) != 1:
        raise ValueError(f"{who}: the BEV maps must be (B, C_i, Y, X) with the same B, Y and X, got {shapes}")
    if in_channels is not None and tuple(s[1] for s in shapes) != in_channels:
        raise ValueError(f"{who}: expected channels {list(in_channels)}, got maps of shapes {shapes}")
    return torch.cat(list(inputs), dim=1)  # (B, sum C_i, Y, X)


@MODELS.register_module()
class ConcatFuser(nn.Module):
    """Channel concatenation ``[x_0; x_1; ...]`` (the paper's fusion for BEVDet / VFF-style models).

    Args:
        in_channels: channels of each input, checked when given; None accepts any.
    """

    def __init__(self, in_channels: Sequence[int] | None = None):
        super().__init__()
        self.in_channels = None if in_channels is None else tuple(int(c) for c in in_channels)
        self.out_channels = None if in_channels is None else sum(self.in_channels)

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        """List of (B, C_i, Y, X) -> (B, sum C_i, Y, X)."""
        return _concat(inputs, self.in_channels, "ConcatFuser")


@MODELS.register_module()
class ConvFuser(FreezeMixin, nn.Module):
    """BEVFusion's fuser: concatenate, then 3x3 conv (no bias) + BatchNorm2d + ReLU.

    Args:
        in_channels: channels of each input map, in list order.
        out_channels: channels of the fused map.
        frozen: freeze all parameters and norm statistics.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, frozen: bool = False):
        super().__init__()
        if isinstance(in_channels, int) or not in_channels or min(int(c) for c in in_channels) < 1:
            raise ConfigError(f"ConvFuser: in_channels must be a list of positive ints, got {in_channels!r}")
        self.in_channels = tuple(int(c) for c in in_channels)
        self.out_channels = int(out_channels)
        self.conv = nn.Conv2d(sum(self.in_channels), self.out_channels, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(self.out_channels)
        self.act = nn.ReLU(inplace=True)
        if frozen:
            self.freeze()

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        """List of (B, C_i, Y, X) -> (B, out_channels, Y, X)."""
        return self.act(self.bn(self.conv(_concat(inputs, self.in_channels, "ConvFuser"))))
