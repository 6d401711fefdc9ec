"""Colour reconstruction targets: the UNMASKED image, de-normalised and resized to the render resolution.

Depth targets are made by the data pipeline (``MakeDepthTargets``); the colour
target is made here from the batch's ``img`` (normalised, before masking) and
``img_norm_mean`` / ``img_norm_std``. It is a new tensor that shares no storage
with ``img``, so nothing done to the image afterwards (masking, augmentation in
place) can reach it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["make_color_target"]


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
