"""ResNet-18/34/50 image encoder (He et al. 2016), written in-house (no torchvision).

Parameter names are torchvision's (and mmdetection's ``ResNet(style='pytorch')``, which uses the same
ones): ``conv1``, ``bn1``, ``layer{1..4}.{block}.conv{1,2[,3]}`` / ``bn{1,2[,3]}`` and
``layer{i}.0.downsample.{0,1}`` (the projection conv and its BN). A torchvision ImageNet state dict
therefore loads as it is once its classifier is dropped::

    sd = torch.load('resnet50.pth', weights_only=True)
    encoder.load_state_dict({k: v for k, v in sd.items() if not k.startswith('fc.')})

(with ``out_indices`` ending before stage 3 the later stages are not built: keep only the keys of
``encoder.state_dict()``). An mmdetection / BEVFusion detector checkpoint loads the same way after
stripping its prefix (``backbone.`` or ``encoders.camera.backbone.``). Bottlenecks put the stride on the 3x3 conv
(torchvision v1.5, mmdet
``style='pytorch'``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn as nn
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.registry import MODELS

__all__ = ["ResNet", "BasicBlock", "Bottleneck"]


def _conv3x3(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN layers with an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(in_ch, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand (x4) conv-BN layers with a shortcut."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


_ARCH = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}


@MODELS.register_module()
class ResNet(nn.Module):
    """ResNet image encoder returning the feature maps of the chosen stages.

    Stage ``i`` (``layer{i+1}``) has stride ``4 * 2**i`` (4, 8, 16, 32) and ``64 * 2**i`` channels
    times the block expansion (1 for depth 18/34, 4 for 50/101): ResNet-50 gives 256, 512, 1024, 2048.

    Args:
        depth: 18, 34, 50 or 101.
        in_channels: input image channels.
        out_indices: which stages (0..3) to return, in increasing order.
        frozen_stages: freeze (``requires_grad = False`` and BN in eval mode) the stem (``0``) and
            stages ``1..frozen_stages`` (mmdet's meaning); -1 freezes nothing. At most the number of
            built stages (``out_indices[-1] + 1``).
        norm_eval: keep every BN layer in eval mode (running statistics frozen) while training, as
            detectors fine-tuned with small batches do.
        zero_init_residual: zero the last BN of each block so that blocks start as identities.

    Attributes:
        out_channels: channels of each returned map; ``out_strides``: their strides.
    """

    def __init__(
        self,
        depth: int = 50,
        in_channels: int = 3,
        out_indices: Sequence[int] = (1, 2, 3),
        frozen_stages: int = -1,
        norm_eval: bool = False,
        zero_init_residual: bool = False,
    ):
        super().__init__()
        if depth not in _ARCH:
            raise ConfigError(f"ResNet: depth must be one of {sorted(_ARCH)}, got {depth!r}")
        out_indices = tuple(int(i) for i in out_indices)
        if not out_indices or any(i not in range(4) for i in out_indices) or list(out_indices) != sorted(
            set(out_indices)
        ):
            raise ConfigError(f"ResNet: out_indices must be increasing stage indices in 0..3, got {out_indices!r}")
        if frozen_stages not in range(-1, 5):
            raise ConfigError(f"ResNet: frozen_stages must be in -1..4, got {frozen_stages!r}")
        if frozen_stages > out_indices[-1] + 1:
            raise ConfigError(
                f"ResNet: frozen_stages={frozen_stages} exceeds the {out_indices[-1] + 1} stages built "
                f"for out_indices={out_indices!r}"
            )
        block, layers = _ARCH[depth]
        self.depth = depth
        self.out_indices = out_indices
        self.frozen_stages = frozen_stages
        self.norm_eval = norm_eval

        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = 64
        stage_channels = []
        # Stages after the last out index are not built: they would hold parameters that never get a
        # gradient (which DistributedDataParallel rejects).
        for i, num_blocks in enumerate(layers[: out_indices[-1] + 1]):
            planes = 64 * 2**i
            stride = 1 if i == 0 else 2
            downsample = None
            if stride != 1 or in_ch != planes * block.expansion:
                downsample = nn.Sequential(
                    nn.Conv2d(in_ch, planes * block.expansion, 1, stride=stride, bias=False),
                    nn.BatchNorm2d(planes * block.expansion),
                )
            blocks = [block(in_ch, planes, stride, downsample)]
            in_ch = planes * block.expansion
            blocks += [block(in_ch, planes) for _ in range(1, num_blocks)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            stage_channels.append(in_ch)
        self.out_channels = [stage_channels[i] for i in out_indices]
        self.out_strides = [4 * 2**i for i in out_indices]

        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:
            for m in self.modules():
                if isinstance(m, Bottleneck):
                    nn.init.zeros_(m.bn3.weight)
                elif isinstance(m, BasicBlock):
                    nn.init.zeros_(m.bn2.weight)
        self._freeze_stages()

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        mods: list[nn.Module] = [self.conv1, self.bn1]
        mods += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        return mods

    def _freeze_stages(self) -> None:
        for m in self._frozen_modules():
            m.eval()
            for p in m.parameters():
                p.requires_grad = False

    def train(self, mode: bool = True) -> ResNet:
        """Set train mode, keeping frozen stages (and every BN when ``norm_eval``) in eval mode."""
        super().train(mode)
        self._freeze_stages()
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        """``x`` ``(B, C_in, H, W)`` -> a tuple with one ``(B, C_i, H / s_i, W / s_i)`` map per out index
        (sizes rounded up: each strided layer maps ``n`` to ``ceil(n / 2)``)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(self.out_indices[-1] + 1):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in self.out_indices:
                outs.append(x)
        return tuple(outs)
