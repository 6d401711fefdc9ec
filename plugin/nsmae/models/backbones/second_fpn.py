"""``SECONDFPN``: the BEV neck of SECOND / CenterPoint / BEVFusion (mmdetection3d's layout).

It lives beside the BEV backbone it serves (``models/backbones/``); the
camera necks (FPN, GeneralizedLSSFPN) are in ``models/necks/``.

Each input map i is brought to a common stride by a transposed conv with
kernel = stride = ``upsample_strides[i]`` (or, for a stride below 1, a conv with
kernel = stride = ``1 / upsample_strides[i]``; with ``use_conv_for_no_stride`` a
stride of 1 uses a 1x1 conv instead of a 1x1 transposed conv), + BatchNorm2d +
ReLU, and the results are concatenated along channels. BEV maps are
``(B, C, Y, X)``, rows along y and columns along x. BEVFusion nuScenes:
``in_channels=(128, 256), out_channels=(256, 256), upsample_strides=(1, 2),
use_conv_for_no_stride=True`` -> ``(B, 512, 180, 180)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.models.backbones.second import make_norm2d
from nsmae.models.layers import BN2D_MMDET3D
from nsmae.registry import MODELS

__all__ = ["SECONDFPN"]


@MODELS.register_module()
class SECONDFPN(FreezeMixin, nn.Module):
    """Upsample multi-stride BEV maps to one stride and concatenate them.

    Args:
        in_channels: channels of each input map.
        out_channels: channels of each map after its up/down-sampling.
        upsample_strides: the factor per map (> 1 upsamples, < 1 downsamples).
        norm_cfg: ``dict(type='BN', eps=1e-3, momentum=0.01)`` by default; None: no norm.
        use_conv_for_no_stride: a factor of 1 uses a 1x1 conv (else a 1x1 transposed conv).
        frozen: freeze all parameters and norm statistics.
    """

    def __init__(
        self,
        in_channels: Sequence[int] = (128, 128, 256),
        out_channels: Sequence[int] = (256, 256, 256),
        upsample_strides: Sequence[float] = (1, 2, 4),
        norm_cfg: Mapping | None = BN2D_MMDET3D,
        use_conv_for_no_stride: bool = False,
        frozen: bool = False,
    ):
        super().__init__()
        if not (len(in_channels) == len(out_channels) == len(upsample_strides)) or not in_channels:
            raise ConfigError(
                f"SECONDFPN: in_channels, out_channels and upsample_strides need one entry per input map, got "
                f"{list(in_channels)}, {list(out_channels)}, {list(upsample_strides)}"
            )
        self.in_channels = tuple(int(c) for c in in_channels)
        self.out_channels = int(sum(out_channels))
        self.deblocks = nn.ModuleList()
        for c_in, c_out, stride in zip(self.in_channels, out_channels, upsample_strides):
            if stride <= 0:
                raise ConfigError(f"SECONDFPN: upsample_strides must be positive, got {list(upsample_strides)}")
            if stride > 1 or (stride == 1 and not use_conv_for_no_stride):
                k = int(round(stride))
                if abs(k - stride) > 1e-6:
                    raise ConfigError(f"SECONDFPN: an upsample stride above 1 must be an integer, got {stride}")
                up: nn.Module = nn.ConvTranspose2d(c_in, c_out, k, stride=k, bias=False)
            else:
                k = int(round(1 / stride))
                if abs(k - 1 / stride) > 1e-6:
                    raise ConfigError(f"SECONDFPN: an upsample stride below 1 must be 1 / integer, got {stride}")
                up = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
            self.deblocks.append(nn.Sequential(up, make_norm2d(norm_cfg, c_out, "SECONDFPN"), nn.ReLU(inplace=True)))
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        if frozen:
            self.freeze()

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        """Merge the backbone's maps.

        Args:
            feats: one (B, in_channels[i], Y_i, X_i) map per input.

        Returns:
            (B, sum(out_channels), Y', X'), Y' = Y_i * upsample_strides[i] for every i.
        """
        if len(feats) != len(self.deblocks):
            raise ValueError(f"SECONDFPN: expected {len(self.deblocks)} input maps, got {len(feats)}")
        ups = [block(f) for block, f in zip(self.deblocks, feats)]
        if len({tuple(u.shape[2:]) for u in ups}) != 1:
            raise DataError(
                f"SECONDFPN: the resampled maps differ in size: {[tuple(u.shape[2:]) for u in ups]} from inputs "
                f"{[tuple(f.shape[2:]) for f in feats]}; the BEV grid must divide by the backbone strides"
            )
        return torch.cat(ups, dim=1) if len(ups) > 1 else ups[0]
