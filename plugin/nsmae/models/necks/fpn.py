"""Image necks: the feature pyramid network (``FPN``) and BEVFusion's ``GeneralizedLSSFPN``.

Both take the encoder's tuple of feature maps (finest first) and return a tuple of maps with
``out_channels`` channels each. Sub-module names follow mmdetection's (``lateral_convs.{i}.conv``,
``fpn_convs.{i}.bn``, ...) so that mmdetection / BEVFusion neck weights load after stripping the
checkpoint's prefix (``neck.`` / ``encoders.camera.neck.``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.models.layers import BN2D_TORCH, RELU, ConvModule
from nsmae.registry import MODELS

__all__ = ["FPN", "GeneralizedLSSFPN"]


def _upsample(x: Tensor, like: Tensor, cfg: dict) -> Tensor:
    """``F.interpolate`` with ``cfg``; to ``like``'s size unless ``cfg`` fixes a ``scale_factor`` (as mmdet)."""
    if "scale_factor" in cfg:
        return F.interpolate(x, **cfg)
    return F.interpolate(x, size=like.shape[2:], **cfg)


def _check_in_channels(name: str, in_channels) -> list[int]:
    if isinstance(in_channels, int) or not isinstance(in_channels, Sequence) or not in_channels:
        raise ConfigError(f"{name}: in_channels must be a non-empty list of ints (one per input level), got "
                          f"{in_channels!r}")
    return [int(c) for c in in_channels]


def _check_inputs(name: str, inputs: Sequence[Tensor], in_channels: list[int]) -> None:
    if len(inputs) != len(in_channels):
        raise ConfigError(f"{name}: got {len(inputs)} input maps, but in_channels={in_channels} names "
                          f"{len(in_channels)} levels")
    got = [int(x.shape[1]) for x in inputs]
    if got != in_channels:
        raise ConfigError(f"{name}: input channels {got} do not match in_channels={in_channels}")


@MODELS.register_module()
class FPN(nn.Module):
    """Feature pyramid network (Lin et al. 2017), as mmdetection's ``FPN``.

    1x1 lateral convs on levels ``start_level..end_level``, a top-down path (coarser level
    upsampled with ``upsample_cfg`` and added to the finer), a 3x3 conv per level, and
    ``num_outs - used levels`` extra coarser outputs: stride-2 max pooling of the last output, or
    stride-2 3x3 convs when ``add_extra_convs`` is ``'on_input'`` (on the last used input),
    ``'on_lateral'`` or ``'on_output'`` (``True`` means ``'on_input'``).

    Args:
        in_channels: channels of each input level (finest first).
        out_channels: channels of every output.
        num_outs: number of outputs.
        start_level, end_level: the input levels used (``end_level=-1``: through the last).
        add_extra_convs: see above.
        relu_before_extra_convs: ReLU before each extra conv but the first.
        norm_cfg, act_cfg: for every conv (:class:`~nsmae.models.layers.ConvModule`; mmdetection's default:
            None, no norm and no activation).
        upsample_cfg: ``F.interpolate`` arguments of the top-down path (default nearest, size-matched).
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int, start_level: int = 0,
                 end_level: int = -1, add_extra_convs: bool | str = False, relu_before_extra_convs: bool = False,
                 norm_cfg: Mapping | None = None, act_cfg: Mapping | None = None,
                 upsample_cfg: Mapping | None = None):
        super().__init__()
        self.in_channels = _check_in_channels("FPN", in_channels)
        num_ins = len(self.in_channels)
        end = num_ins if end_level == -1 else int(end_level)
        if not 0 <= start_level < end <= num_ins:
            raise ConfigError(f"FPN: need 0 <= start_level < end_level <= {num_ins}, got start_level="
                              f"{start_level}, end_level={end_level}")
        used = end - start_level
        if num_outs < used:
            raise ConfigError(f"FPN: num_outs={num_outs} is fewer than the {used} levels used")
        if add_extra_convs is True:
            add_extra_convs = "on_input"
        if add_extra_convs not in (False, "on_input", "on_lateral", "on_output"):
            raise ConfigError(f"FPN: add_extra_convs must be False, True, 'on_input', 'on_lateral' or "
                              f"'on_output', got {add_extra_convs!r}")
        self.out_channels = out_channels
        self.num_outs = num_outs
        self.start_level, self.end_level = start_level, end
        self.add_extra_convs = add_extra_convs
        self.relu_before_extra_convs = relu_before_extra_convs
        self.upsample_cfg = dict(upsample_cfg or {"mode": "nearest"})
        self.lateral_convs = nn.ModuleList(
            ConvModule(self.in_channels[i], out_channels, 1, norm_cfg=norm_cfg, act_cfg=act_cfg, where="FPN")
            for i in range(start_level, end)
        )
        self.fpn_convs = nn.ModuleList(
            ConvModule(out_channels, out_channels, 3, padding=1, norm_cfg=norm_cfg, act_cfg=act_cfg, where="FPN")
            for _ in range(start_level, end)
        )
        if add_extra_convs:
            for i in range(num_outs - used):
                in_ch = self.in_channels[end - 1] if i == 0 and add_extra_convs == "on_input" else out_channels
                self.fpn_convs.append(ConvModule(in_ch, out_channels, 3, stride=2, padding=1, norm_cfg=norm_cfg,
                                                 act_cfg=act_cfg, where="FPN"))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):  # mmdet's FPN uses xavier-uniform
                nn.init.xavier_uniform_(m.weight)

    def forward(self, inputs: Sequence[Tensor]) -> tuple[Tensor, ...]:
        """``inputs``: one ``(B, in_channels[i], H_i, W_i)`` map per level (finest first) -> ``num_outs``
        maps ``(B, out_channels, H_j, W_j)``, finest first (level ``start_level`` at full size)."""
        _check_inputs("FPN", inputs, self.in_channels)
        laterals = [conv(inputs[i + self.start_level]) for i, conv in enumerate(self.lateral_convs)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + _upsample(laterals[i], laterals[i - 1], self.upsample_cfg)
        used = len(laterals)
        outs = [self.fpn_convs[i](laterals[i]) for i in range(used)]
        if self.num_outs > used:
            if not self.add_extra_convs:
                for _ in range(self.num_outs - used):
                    outs.append(F.max_pool2d(outs[-1], 1, stride=2))
            else:
                source = {"on_input": inputs[self.end_level - 1], "on_lateral": laterals[-1],
                          "on_output": outs[-1]}[self.add_extra_convs]
                outs.append(self.fpn_convs[used](source))
                for i in range(used + 1, self.num_outs):
                    x = F.relu(outs[-1]) if self.relu_before_extra_convs else outs[-1]
                    outs.append(self.fpn_convs[i](x))
        return tuple(outs)


@MODELS.register_module()
class GeneralizedLSSFPN(nn.Module):
    """BEVFusion's camera neck: a top-down path that upsamples the coarser level, CONCATENATES it with
    the finer one, and fuses them with a 1x1 then a 3x3 conv-BN-ReLU.

    With ``L`` input levels it returns ``L - 1`` maps (the coarsest level only feeds the next finer
    one), all with ``out_channels``; BEVFusion's Swin-T setting (``in_channels=[192, 384, 768]``,
    ``out_channels=256``) gives maps at strides 8 and 16, and its LSS uses the first (stride 8).
    ``num_outs`` is accepted for config compatibility with BEVFusion (which ignores it too) but must
    be at least ``L - 1``.

    Args:
        in_channels: channels of each input level (finest first).
        out_channels: channels of every output.
        num_outs: see above.
        start_level: the first input level used; end_level: one past the last (-1: all).
        no_norm_on_lateral: no norm on the 1x1 convs.
        norm_cfg, act_cfg: norm / activation of every conv (:class:`~nsmae.models.layers.ConvModule`; default
            BatchNorm2d and ReLU; None: none).
        upsample_cfg: ``F.interpolate`` arguments (bilinear, align_corners=True, as BEVFusion).
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int, start_level: int = 0,
                 end_level: int = -1, no_norm_on_lateral: bool = False,
                 norm_cfg: Mapping | None = BN2D_TORCH, act_cfg: Mapping | None = RELU,
                 upsample_cfg: Mapping | None = None):
        super().__init__()
        self.in_channels = _check_in_channels("GeneralizedLSSFPN", in_channels)
        num_ins = len(self.in_channels)
        end = num_ins if end_level == -1 else int(end_level)
        if not 0 <= start_level < end - 1 or end > num_ins:
            raise ConfigError(f"GeneralizedLSSFPN: need 0 <= start_level < end_level - 1 and end_level <= "
                              f"{num_ins} (at least two levels), got start_level={start_level}, "
                              f"end_level={end_level}")
        if num_outs < end - start_level - 1:
            raise ConfigError(f"GeneralizedLSSFPN: num_outs={num_outs} is fewer than the "
                              f"{end - start_level - 1} maps it returns")
        self.out_channels = out_channels
        self.start_level, self.end_level = start_level, end
        self.upsample_cfg = dict(upsample_cfg or {"mode": "bilinear", "align_corners": True})
        self.lateral_convs = nn.ModuleList()
        self.fpn_convs = nn.ModuleList()
        for i in range(start_level, end - 1):
            coarser = self.in_channels[i + 1] if i == end - 2 else out_channels
            self.lateral_convs.append(ConvModule(self.in_channels[i] + coarser, out_channels, 1,
                                                 norm_cfg=None if no_norm_on_lateral else norm_cfg,
                                                 act_cfg=act_cfg, where="GeneralizedLSSFPN"))
            self.fpn_convs.append(ConvModule(out_channels, out_channels, 3, padding=1, norm_cfg=norm_cfg,
                                             act_cfg=act_cfg, where="GeneralizedLSSFPN"))

    def forward(self, inputs: Sequence[Tensor]) -> tuple[Tensor, ...]:
        """``inputs``: one ``(B, in_channels[i], H_i, W_i)`` map per level (finest first) ->
        ``end_level - start_level - 1`` maps ``(B, out_channels, H_j, W_j)`` at the sizes of input
        levels ``start_level .. end_level - 2``."""
        _check_inputs("GeneralizedLSSFPN", inputs, self.in_channels)
        feats = list(inputs[self.start_level:self.end_level])
        for i in range(len(feats) - 2, -1, -1):
            up = _upsample(feats[i + 1], feats[i], self.upsample_cfg)
            x = torch.cat([feats[i], up], dim=1)  # (B, C_i + C_coarser, H_i, W_i)
            feats[i] = self.fpn_convs[i](self.lateral_convs[i](x))
        return tuple(feats[:-1])
