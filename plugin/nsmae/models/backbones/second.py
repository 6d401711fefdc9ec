"""``SECOND``: the BEV backbone of SECOND / CenterPoint / BEVFusion (mmdetection3d's layout).

A stack of blocks on a BEV map ``(B, C, Y, X)`` (rows along y, columns along x);
block i is a 3x3 conv with stride ``layer_strides[i]`` followed by
``layer_nums[i]`` 3x3 convs, each conv + BatchNorm2d + ReLU. It returns every
block's output, for :class:`~nsmae.models.backbones.second_fpn.SECONDFPN` to
merge. BEVFusion nuScenes: ``in_channels=256, out_channels=(128, 256),
layer_nums=(5, 5), layer_strides=(1, 2)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.models.layers import BN2D_MMDET3D, build_norm
from nsmae.registry import MODELS

__all__ = ["SECOND", "make_norm2d"]

def make_norm2d(norm_cfg: Mapping | None, channels: int, who: str) -> nn.Module:
    """BatchNorm2d from ``dict(type='BN' | 'BN2d', eps=..., momentum=...)``; nn.Identity for None (no norm)."""
    norm = build_norm(norm_cfg, channels, who, dims=2)
    return nn.Identity() if norm is None else norm


@MODELS.register_module()
class SECOND(FreezeMixin, nn.Module):
    """Strided conv blocks over a BEV map.

    Args:
        in_channels: C of the input BEV map.
        out_channels: output channels of each block.
        layer_nums: number of extra stride-1 3x3 convs in each block.
        layer_strides: stride of each block's first conv.
        norm_cfg: ``dict(type='BN', eps=1e-3, momentum=0.01)`` by default; None: no norm.
        frozen: freeze all parameters and norm statistics.
    """

    def __init__(
        self,
        in_channels: int = 128,
        out_channels: Sequence[int] = (128, 128, 256),
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        norm_cfg: Mapping | None = BN2D_MMDET3D,
        frozen: bool = False,
    ):
        super().__init__()
        if not (len(out_channels) == len(layer_nums) == len(layer_strides)) or not out_channels:
            raise ConfigError(
                f"SECOND: out_channels, layer_nums and layer_strides need one entry per block, got "
                f"{list(out_channels)}, {list(layer_nums)}, {list(layer_strides)}"
            )
        self.in_channels = int(in_channels)
        self.out_channels = tuple(int(c) for c in out_channels)
        self.layer_strides = tuple(int(s) for s in layer_strides)
        self.blocks = nn.ModuleList()
        c_in = self.in_channels
        for c_out, num, stride in zip(self.out_channels, layer_nums, self.layer_strides):
            layers: list[nn.Module] = [
                nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
                make_norm2d(norm_cfg, c_out, "SECOND"),
                nn.ReLU(inplace=True),
            ]
            for _ in range(int(num)):
                layers += [
                    nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                    make_norm2d(norm_cfg, c_out, "SECOND"),
                    nn.ReLU(inplace=True),
                ]
            self.blocks.append(nn.Sequential(*layers))
            c_in = c_out
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        if frozen:
            self.freeze()

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        """Run the blocks.

        Args:
            x: (B, in_channels, Y, X) BEV map.

        Returns:
            One (B, out_channels[i], Y_i, X_i) map per block, ``Y_i = ceil(Y_{i-1} / layer_strides[i])``.
        """
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"SECOND: expected a (B, {self.in_channels}, Y, X) BEV map, got {tuple(x.shape)}")
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return tuple(outs)
