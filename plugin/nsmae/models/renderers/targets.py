"""Reconstruction targets: the registered render targets, and the colour target's UNMASKED image.

A :class:`RenderTarget` says which render head's output one term of eq. 3 compares and makes that term's
target from the unmasked batch; :class:`ColorTarget`, :class:`DepthTarget` (D^PER, D^BEV) and
:class:`IntensityTarget` are the built-in ones.

Depth targets are made by the data pipeline (``MakeDepthTargets``); the colour
target is made here from the batch's ``img`` (normalised, before masking) and
``img_norm_mean`` / ``img_norm_std``. It is a new tensor that shares no storage
with ``img``, so nothing done to the image afterwards (masking, augmentation in
place) can reach it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.registry import MODELS

__all__ = ["make_color_target", "RenderTarget", "ColorTarget", "DepthTarget", "IntensityTarget", "DEFAULT_TARGETS"]


def _per_image_stat(x, batch: int, name: str, ref: Tensor) -> Tensor:
    x = torch.as_tensor(x, dtype=torch.float32, device=ref.device)
    if x.shape == (3,):
        return x.view(1, 1, 3, 1, 1)
    if x.shape == (batch, 3):
        return x.view(batch, 1, 3, 1, 1)
    raise ValueError(f"make_color_target: {name} must have shape (3,) or (B, 3) = ({batch}, 3), got {tuple(x.shape)}")


def make_color_target(
    img: Tensor,
    mean,
    std,
    size: tuple[int, int] | None = None,
    pixel_max: float | None = None,
) -> Tensor:
    """De-normalise images to [0, 1] and resize them to the render resolution.

    Args:
        img: (B, N, 3, H, W) normalised images, ``(pixel - mean) / std`` (the batch's ``img``,
            taken BEFORE masking).
        mean, std: (3,) or (B, 3): the batch's ``img_norm_mean`` / ``img_norm_std``.
        size: (H', W') render resolution; default (H, W). An integer down-scale
            averages each block of pixels (the footprint of one ray); any other size
            uses antialiased bilinear resampling.
        pixel_max: the pixel value of full intensity in ``mean``'s units. Default:
            255 when any mean exceeds 1 (0-255 statistics such as ImageNet's
            [123.675, 116.28, 103.53]), else 1.

    Returns:
        (B, N, 3, H', W') float32 colours in [0, 1], detached.
    """
    if not isinstance(img, Tensor):
        raise TypeError(f"make_color_target: img must be (B, N, 3, H, W), got {type(img).__name__}")
    if img.dim() != 5 or img.shape[2] != 3:
        raise ValueError(f"make_color_target: img must be (B, N, 3, H, W), got {tuple(img.shape)}")
    batch, cams, _, height, width = img.shape
    mean_t = _per_image_stat(mean, batch, "img_norm_mean", img)
    std_t = _per_image_stat(std, batch, "img_norm_std", img)
    if pixel_max is None:
        pixel_max = 255.0 if float(mean_t.max()) > 1.0 else 1.0
    colour = (img.detach().float() * std_t + mean_t) / pixel_max  # (B, N, 3, H, W) new tensor
    out_h, out_w = (height, width) if size is None else (int(size[0]), int(size[1]))
    if (out_h, out_w) != (height, width):
        flat = colour.view(batch * cams, 3, height, width)
        if height % out_h == 0 and width % out_w == 0:
            flat = F.avg_pool2d(flat, kernel_size=(height // out_h, width // out_w))
        else:
            flat = F.interpolate(flat, size=(out_h, out_w), mode="bilinear", align_corners=False, antialias=True)
        colour = flat.view(batch, cams, 3, out_h, out_w)
    return colour.clamp_(0.0, 1.0)


# --------------------------------------------------------------------------- render targets


class RenderTarget(nn.Module):
    """What one reconstruction term compares: a render head's output against a target from UNMASKED inputs.

    docs/method.md, "Reconstruction losses": eq. 3 sums one term per modality and view. A target names the
    render head (``'per'`` or ``'bev'``), the key of that head's output dict (``'depth'``, ``'rendered'``) and,
    for a multi-channel output, the channel slice ``channels=(start, stop)`` on its channel dim (colour and
    intensity share the perspective head's ``rendered`` channels). :meth:`make` returns ``(target, valid)`` at
    the head's full render grid; the pre-trainer gathers sampled rays from both. A user's own modality is a
    subclass registered in ``MODELS`` from their own file (``custom_imports``), used as
    ``losses=dict(name=dict(type='ReconstructionLoss', ..., target=dict(type='MyTarget', ...)))``.

    Args:
        head: ``'per'`` or ``'bev'``.
        output: the head output key compared.
        channels: ``(start, stop)`` of the output's channel dim, or None (the whole output).
    """

    #: the channel dim of the compared output (per: (B, N, C, H, W) -> 2; bev: (B, C, Y, X) -> 1), or None.
    channel_dim: int | None = None

    def __init__(self, head: str, output: str, channels: Sequence[int] | None = None):
        super().__init__()
        name = type(self).__name__
        if head not in ("per", "bev"):
            raise ConfigError(f"{name}: head must be 'per' or 'bev', got {head!r}")
        if channels is not None:
            if len(channels) != 2 or not 0 <= int(channels[0]) < int(channels[1]):
                raise ConfigError(f"{name}: channels must be (start, stop) with 0 <= start < stop, got {channels!r}")
            channels = (int(channels[0]), int(channels[1]))
        self.head, self.output, self.channels = head, str(output), channels

    def prediction(self, rendered: Mapping[str, Tensor]) -> Tensor:
        """The compared slice of the head's outputs ``rendered`` (that head's dict)."""
        name = type(self).__name__
        if self.output not in rendered:
            raise ConfigError(f"{name}: the {self.head!r} render head returns no {self.output!r} (it returns "
                              f"{sorted(rendered)}); give that head out_channels for a rendered modality")
        pred = rendered[self.output]
        if self.channels is None:
            return pred
        dim = self.channel_dim
        start, stop = self.channels
        if dim is None or pred.dim() <= dim or pred.shape[dim] < stop:
            raise ConfigError(f"{name}: channels {self.channels} of the {self.head!r} head's {self.output!r} "
                              f"{tuple(pred.shape)}: the head renders too few channels (set its out_channels)")
        return pred.narrow(dim, start, stop - start)

    def make(self, batch: Mapping, grid: tuple[int, int]) -> tuple[Tensor, Tensor | None]:
        """``(target, valid)`` on the head's full render grid ``grid`` (H, W) from the batch's unmasked inputs."""
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"head={self.head!r}, output={self.output!r}, channels={self.channels}"


def _batch_target(owner: str, batch: Mapping, key: str, step: str) -> tuple[Tensor, Tensor | None]:
    if f"{key}_target" not in batch:
        raise DataError(f"{owner}: needs batch['{key}_target'] and ['{key}_valid']: add {step} to the pipeline")
    return batch[f"{key}_target"], batch.get(f"{key}_valid")


@MODELS.register_module()
class ColorTarget(RenderTarget):
    """RGB of the unmasked image (``make_color_target``) against the perspective head's ``rendered[0:3]``."""

    channel_dim = 2

    def __init__(self, channels: Sequence[int] = (0, 3)):
        super().__init__("per", "rendered", channels)

    def make(self, batch, grid):
        return make_color_target(batch["img"], batch["img_norm_mean"], batch["img_norm_std"], size=grid), None


@MODELS.register_module()
class DepthTarget(RenderTarget):
    """Lidar depth (``MakeDepthTargets``) against a head's rendered ``depth``: D^PER (``view='per'``) or D^BEV."""

    def __init__(self, view: str):
        super().__init__(view, "depth")

    def make(self, batch, grid):
        return _batch_target(type(self).__name__, batch, f"depth_{self.head}", "MakeDepthTargets")


@MODELS.register_module()
class IntensityTarget(RenderTarget):
    """Lidar intensity along the same rays as the depth targets (``MakeDepthTargets(intensity=True)``).

    Perspective: the intensity of the nearest point in each target cell (the point that gives D^PER), against
    channel ``channel`` of the perspective head's ``rendered`` (after colour: ``out_channels=4``, channel 3).
    BEV: the intensity of the highest point of each column (the point that gives D^BEV), against channel
    ``channel`` of the BEV head's ``rendered`` (``out_channels=1``, channel 0). Valid where the depth is.
    """

    def __init__(self, view: str, channel: int | None = None):
        channel = (3 if view == "per" else 0) if channel is None else int(channel)
        super().__init__(view, "rendered", (channel, channel + 1))
        self.channel_dim = 2 if view == "per" else 1

    def make(self, batch, grid):
        target, valid = _batch_target(type(self).__name__, batch, f"intensity_{self.head}",
                                      "MakeDepthTargets(intensity=True)")
        return target.unsqueeze(self.channel_dim), valid


#: The targets of the paper's three terms, by their loss names (``losses=dict(color=..., depth_per=...)``).
DEFAULT_TARGETS = {
    "color": dict(type="ColorTarget"),
    "depth_per": dict(type="DepthTarget", view="per"),
    "depth_bev": dict(type="DepthTarget", view="bev"),
    "intensity_per": dict(type="IntensityTarget", view="per"),
    "intensity_bev": dict(type="IntensityTarget", view="bev"),
}
