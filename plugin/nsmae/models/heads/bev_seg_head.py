"""BEV map segmentation head (BEVFusion's ``BEVSegmentationHead``): resample, convolve, one logit per layer.

(``conv_first=True``: convolve on the input grid, then resample, then the 1x1 classifier.)

The fused BEV features cover the detector's grid (``input_range``); the map classes are scored on
their own grid (BEVFusion: [-50, 50] m x [-50, 50] m at 0.5 m = 200 x 200). The head resamples the
features onto the centres of the output cells with ``grid_sample`` (bilinear, zeros outside the input
range: a cell the features do not cover gets no evidence), runs ``num_convs`` 3x3 conv-BN-ReLU layers
and a 1x1 classifier: (B, C, Y, X) logits, multi-label (the six layers overlap: a crossing lies on the
drivable area), rows along y and columns along x like every BEV map of nsmae.

Loss per layer, summed over layers as BEVFusion does (each term logged as ``loss_seg_<layer>``):
sigmoid focal loss (alpha 0.25, gamma 2, torchvision's ``sigmoid_focal_loss`` definition, mean over
the valid cells) or binary cross-entropy.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.layers import BN2D_MMDET3D, build_norm
from nsmae.registry import MODELS
from nsmae.structures import MAP_LAYERS, Geometry
from nsmae.typing import Tensor

__all__ = ["BEVSegHead", "sigmoid_focal_loss"]


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise sigmoid focal loss (Lin et al. 2017; torchvision's definition, no reduction).

    ``-alpha_t (1 - p_t)^gamma log(p_t)`` with ``p_t = p`` for positives, ``1 - p`` for negatives and
    ``alpha_t = alpha`` / ``1 - alpha`` (``alpha < 0`` disables the weighting).
    """
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * target + (1 - alpha) * (1 - target)) * loss
    return loss


@MODELS.register_module()
class BEVSegHead(nn.Module):
    """Multi-label BEV map segmentation on a grid resampled from the BEV features.

    Args:
        in_channels: channels of the input BEV map.
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector): the input map
            covers its BEV range; the output grid is its ``map_range`` (BEVFusion: [-50, -50, 50, 50]) at
            ``map_resolution`` (m).
        map_classes: the map layers, in channel order.
        channels: hidden channels of the conv layers.
        num_convs: 3x3 conv-BN-ReLU layers before the 1x1 classifier.
        loss: ``'focal'`` or ``'bce'``.
        loss_weight: weight of every layer's term.
        alpha, gamma: focal loss parameters.
        norm_cfg: norm of the conv layers (:func:`nsmae.models.layers.build_norm`; mmdet3d's BN, eps 1e-3,
            momentum 0.01, by default; None: no norm).
        conv_first: run the conv layers on the input map and resample their output onto the map grid (then the
            1x1 classifier), instead of BEVFusion's resample-then-convolve. Where the map grid is finer than the
            input (the tiny configs: 0.5 m from 1 m) the convs then cost (input cells / map cells) of the
            default: 4x fewer FLOPs there, and ``channels`` instead of ``in_channels`` resampled (the tiny configs:
            64 instead of 128).
    """

    def __init__(
        self,
        in_channels: int,
        geometry: Geometry | Mapping | None = None,
        map_classes: Sequence[str] = MAP_LAYERS,
        channels: int = 64,
        num_convs: int = 2,
        loss: str = "focal",
        loss_weight: float = 1.0,
        alpha: float = 0.25,
        gamma: float = 2.0,
        norm_cfg: Mapping | None = BN2D_MMDET3D,
        conv_first: bool = False,
    ):
        super().__init__()
        if loss not in ("focal", "bce"):
            raise ConfigError(f"BEVSegHead: loss must be 'focal' or 'bce', got {loss!r}")
        geometry = Geometry.build(geometry, "BEVSegHead")
        self.in_channels = int(in_channels)
        self.input_range = list(geometry.bev_range)
        self.output_range = list(geometry.map_range)
        self.resolution = geometry.map_resolution
        self.grid_size = geometry.map_shape  # (Y, X)
        self.map_classes = tuple(map_classes)
        self.conv_first = bool(conv_first)
        self.loss_type, self.loss_weight, self.alpha, self.gamma = loss, float(loss_weight), float(alpha), float(gamma)
        layers: list[nn.Module] = []
        c = self.in_channels
        for _ in range(num_convs):
            norm = build_norm(norm_cfg, channels, "BEVSegHead", dims=2)
            layers += [nn.Conv2d(c, channels, 3, padding=1, bias=False),
                       nn.Identity() if norm is None else norm, nn.ReLU(inplace=True)]
            c = channels
        self.convs = nn.Sequential(*layers)
        self.classifier = nn.Conv2d(c, len(self.map_classes), 1)
        # Sample positions of the output cell centres in grid_sample's [-1, 1] coordinates of the input map.
        x0, y0, x1, y1 = self.input_range
        ox, oy = self.output_range[0], self.output_range[1]
        xs = ox + (torch.arange(self.grid_size[1], dtype=torch.float64) + 0.5) * self.resolution
        ys = oy + (torch.arange(self.grid_size[0], dtype=torch.float64) + 0.5) * self.resolution
        gx = (xs - x0) / (x1 - x0) * 2 - 1
        gy = (ys - y0) / (y1 - y0) * 2 - 1
        grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)  # (Y, X, 2) as (x, y)
        self.register_buffer("sample_grid", grid.float(), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, Y_in, X_in) BEV features -> (B, C, Y, X) logits on the output grid."""
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"BEVSegHead: expected a (B, {self.in_channels}, Y, X) BEV map, got {tuple(x.shape)}")
        grid = self.sample_grid.to(x.dtype).unsqueeze(0).expand(x.shape[0], -1, -1, -1)
        if self.conv_first:
            x = F.grid_sample(self.convs(x), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            return self.classifier(x)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return self.classifier(self.convs(x))

    def loss(self, logits: Tensor, gt_masks: Tensor | Sequence[Tensor], valid: Tensor | None = None
             ) -> dict[str, Tensor]:
        """Per-layer losses ``loss_seg_<layer>`` (mean over valid cells), each times ``loss_weight``.

        Args:
            logits: (B, C, Y, X) from :meth:`forward`.
            gt_masks: (B, C, Y, X) 0/1 targets (or a list of B (C, Y, X)) on the same grid.
            valid: optional (B, Y, X) or (B, C, Y, X) mask of the cells that count.
        """
        if not torch.is_tensor(gt_masks):
            gt_masks = torch.stack([torch.as_tensor(m) for m in gt_masks])
        target = gt_masks.to(device=logits.device, dtype=logits.dtype)
        if target.shape != logits.shape:
            raise DataError(f"BEVSegHead: gt_masks_bev has shape {tuple(target.shape)} but the head predicts "
                            f"{tuple(logits.shape)} (B, {len(self.map_classes)} layers {list(self.map_classes)}, "
                            f"Y, X) for output_range {self.output_range} at {self.resolution} m; LoadMapMasks must "
                            f"give the same map grid (both follow the config's geometry.map_range / "
                            f"map_resolution)")
        if self.loss_type == "focal":
            per = sigmoid_focal_loss(logits, target, self.alpha, self.gamma)
        else:
            per = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        if valid is None:
            per_class = per.mean(dim=(0, 2, 3))
        else:
            v = valid.to(device=logits.device, dtype=logits.dtype)
            v = v.unsqueeze(1).expand_as(per) if v.dim() == 3 else v.expand_as(per)
            per_class = (per * v).sum(dim=(0, 2, 3)) / v.sum(dim=(0, 2, 3)).clamp(min=1.0)
        return {f"loss_seg_{name}": self.loss_weight * per_class[i] for i, name in enumerate(self.map_classes)}

    @torch.no_grad()
    def predict(self, logits: Tensor) -> Tensor:
        """(B, C, Y, X) per-layer probabilities."""
        return torch.sigmoid(logits)
