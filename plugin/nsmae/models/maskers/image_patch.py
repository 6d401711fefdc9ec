"""Image patch masking with one learnable [MASK] token (SimMIM / the paper's section 3.2)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.maskers.base import BaseMasker, draw_uniform, num_to_mask
from nsmae.registry import MODELS

__all__ = ["ImagePatchMasker", "ImageMaskResult"]


class ImageMaskResult(NamedTuple):
    """Output of :class:`ImagePatchMasker`.

    Attributes:
        img: (B, N, 3, H, W) the masked images (a new tensor).
        mask: (B, N, H/s, W/s) bool, True = patch replaced by the [MASK] token.
    """

    img: Tensor
    mask: Tensor


@MODELS.register_module()
class ImagePatchMasker(BaseMasker):
    """Replace a random ``ratio`` of the non-overlapping s x s patches of each image by one learnable token.

    The token (``mask_token``, shape (C, s, s), an ``nn.Parameter`` trained with the
    model) lives in the same space as the images it is pasted into (normalised
    pixels). Exactly ``round(ratio * (H/s) * (W/s))`` patches are masked per image.

    Args:
        patch_size: s, in pixels (the paper: 4 for 128x352 images, 8 for 256x704).
        ratio: fraction of patches masked out (the paper: 0.5).
        per_camera: True (default): each camera image draws its own mask; False:
            the N cameras of a sample share one mask.
        shared_mask: True: ONE mask for every image of the batch (what the
            authors' public code did); overrides ``per_camera``.
        in_channels: image channels (3).
        token_init_std: std of the truncated-normal init of the token (SimMIM: 0.02).
    """

    def __init__(
        self,
        patch_size: int,
        ratio: float,
        per_camera: bool = True,
        shared_mask: bool = False,
        in_channels: int = 3,
        token_init_std: float = 0.02,
    ):
        super().__init__(ratio)
        if isinstance(patch_size, bool) or not isinstance(patch_size, int) or patch_size < 1:
            raise ConfigError(f"ImagePatchMasker: patch_size must be a positive int (pixels), got {patch_size!r}")
        self.patch_size = patch_size
        self.per_camera = bool(per_camera)
        self.shared_mask = bool(shared_mask)
        self.mask_token = nn.Parameter(torch.zeros(in_channels, patch_size, patch_size))
        nn.init.trunc_normal_(self.mask_token, std=token_init_std, a=-2 * token_init_std, b=2 * token_init_std)

    def forward(
        self, img: Tensor, generator: torch.Generator | None = None, ratio: float | None = None
    ) -> ImageMaskResult:
        """Mask patches of a batch of multi-camera images.

        Args:
            img: (B, N, C, H, W) normalised images; H and W multiples of ``patch_size``.
                Not modified.
            generator: optional torch.Generator for the draw (else the global RNG).
            ratio: optional override of the configured ratio for this call.

        Returns:
            :class:`ImageMaskResult`: masked images (B, N, C, H, W), mask (B, N, H/s, W/s) bool.
        """
        if not isinstance(img, Tensor):
            raise TypeError(f"ImagePatchMasker: img must be a (B, N, C, H, W) tensor, got {type(img).__name__}")
        if img.dim() != 5:
            raise ValueError(f"ImagePatchMasker: img must be a (B, N, C, H, W) tensor, got {tuple(img.shape)}")
        batch, cams, chans, height, width = img.shape
        s = self.patch_size
        if chans != self.mask_token.shape[0]:
            raise ValueError(f"ImagePatchMasker: img has {chans} channels, the [MASK] token {self.mask_token.shape[0]}")
        if height % s or width % s:
            raise DataError(
                f"ImagePatchMasker: image size {height}x{width} (H x W) is not divisible by patch_size={s}; "
                f"resize/crop the images to multiples of {s} or change patch_size"
            )
        hp, wp = height // s, width // s
        ratio = self._ratio(ratio)
        num_patches = hp * wp
        num_masked = int(num_to_mask(torch.tensor([num_patches]), ratio).item())

        # One row of noise per group of images that share a mask.
        if self.shared_mask:
            group_shape = (1, 1)
        elif self.per_camera:
            group_shape = (batch, cams)
        else:
            group_shape = (batch, 1)
        noise = draw_uniform((*group_shape, num_patches), img.device, generator)
        rank = noise.argsort(-1).argsort(-1)  # random rank of each patch within its image
        mask = (rank < num_masked).view(*group_shape, hp, wp)  # exactly num_masked per image
        mask = mask.expand(batch, cams, hp, wp).contiguous()  # (B, N, H/s, W/s)

        token = self.mask_token.to(img.dtype).view(1, 1, chans, 1, s, 1, s)  # broadcast over patches
        patches = img.reshape(batch, cams, chans, hp, s, wp, s)  # (B, N, C, H/s, s, W/s, s)
        masked = torch.where(mask.view(batch, cams, 1, hp, 1, wp, 1), token, patches)
        return ImageMaskResult(img=masked.reshape(batch, cams, chans, height, width), mask=mask)

    def extra_repr(self) -> str:
        return (
            f"patch_size={self.patch_size}, ratio={self.ratio}, per_camera={self.per_camera}, "
            f"shared_mask={self.shared_mask}"
        )
