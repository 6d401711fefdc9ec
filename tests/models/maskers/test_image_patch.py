"""ImagePatchMasker: exact counts, token placement, learnable token, mask sharing options, seeding."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import BuildError, ConfigError, DataError, NsmaeError
from nsmae.models.maskers import ImagePatchMasker
from nsmae.registry import MODELS


def _img(batch=2, cams=3, height=16, width=24, seed=0):
    return torch.randn(batch, cams, 3, height, width, generator=torch.Generator().manual_seed(seed))


def _patch_grid(img, s):
    """(B, N, 3, H, W) -> (B, N, H/s, W/s, 3, s, s), written independently of the masker."""
    b, n, c, h, w = img.shape
    return img.reshape(b, n, c, h // s, s, w // s, s).permute(0, 1, 3, 5, 2, 4, 6)


@pytest.mark.parametrize("ratio,expected", [(0.5, 12), (0.3, 7), (0.0, 0), (1.0, 24), (0.75, 18)])
def test_exact_count_per_image(ratio, expected):
    masker = ImagePatchMasker(patch_size=4, ratio=ratio)
    out = masker(_img(), generator=torch.Generator().manual_seed(1))
    assert out.mask.shape == (2, 3, 4, 6) and out.mask.dtype == torch.bool
    assert expected == round(ratio * 24)
    assert (out.mask.sum((2, 3)) == expected).all()


def test_round_half_to_even_like_python():
    masker = ImagePatchMasker(patch_size=4, ratio=0.5)
    out = masker(_img(height=12, width=20))  # 3 x 5 = 15 patches; round(7.5) = 8
    assert (out.mask.sum((2, 3)) == round(0.5 * 15)).all()


def test_masked_patches_hold_the_token_and_the_rest_is_untouched():
    img = _img()
    before = img.clone()
    masker = ImagePatchMasker(patch_size=4, ratio=0.5)
    out = masker(img, generator=torch.Generator().manual_seed(2))
    assert torch.equal(img, before)  # input not modified
    assert out.img.untyped_storage().data_ptr() != img.untyped_storage().data_ptr()
    got, orig = _patch_grid(out.img, 4), _patch_grid(img, 4)
    token = masker.mask_token.detach()
    assert torch.equal(got[out.mask], token.expand(int(out.mask.sum()), 3, 4, 4))
    assert torch.equal(got[~out.mask], orig[~out.mask])


def test_token_is_learnable_and_receives_gradient():
    masker = ImagePatchMasker(patch_size=4, ratio=0.5)
    assert isinstance(masker.mask_token, torch.nn.Parameter) and masker.mask_token.shape == (3, 4, 4)
    assert "mask_token" in dict(masker.named_parameters())
    img = _img().requires_grad_(True)
    out = masker(img)
    weights = torch.arange(out.img.numel(), dtype=torch.float32).view_as(out.img)
    (out.img * weights).sum().backward()
    # d/d token[c, i, j] = sum of the weights at (c, i, j) of every masked patch.
    expected = _patch_grid(weights, 4)[out.mask].sum(0)
    torch.testing.assert_close(masker.mask_token.grad, expected)
    # And the visible pixels pass their gradient to the image; masked ones do not.
    pix_mask = out.mask.repeat_interleave(4, 2).repeat_interleave(4, 3).unsqueeze(2).expand_as(img)
    assert torch.equal(img.grad[pix_mask], torch.zeros(int(pix_mask.sum())))
    assert torch.equal(img.grad[~pix_mask], weights[~pix_mask])


def test_masks_are_independent_per_image_by_default():
    out = ImagePatchMasker(patch_size=4, ratio=0.5)(_img(), generator=torch.Generator().manual_seed(3))
    flat = out.mask.view(6, -1)
    assert len({tuple(row.tolist()) for row in flat}) == 6


def test_per_sample_and_shared_batch_options():
    gen = torch.Generator().manual_seed(4)
    per_sample = ImagePatchMasker(patch_size=4, ratio=0.5, per_camera=False)(_img(), generator=gen).mask
    assert torch.equal(per_sample[:, 0], per_sample[:, 1]) and torch.equal(per_sample[:, 0], per_sample[:, 2])
    assert not torch.equal(per_sample[0], per_sample[1])
    shared = ImagePatchMasker(patch_size=4, ratio=0.5, shared_mask=True)(_img(), generator=gen).mask
    assert (shared == shared[0, 0]).all()
    assert (shared.sum((2, 3)) == 12).all()


def test_seeded_draws_are_reproducible():
    masker = ImagePatchMasker(patch_size=4, ratio=0.5)
    a = masker(_img(), generator=torch.Generator().manual_seed(7)).mask
    b = masker(_img(), generator=torch.Generator().manual_seed(7)).mask
    c = masker(_img(), generator=torch.Generator().manual_seed(8)).mask
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.manual_seed(11)
    d = masker(_img()).mask
    torch.manual_seed(11)
    e = masker(_img()).mask
    assert torch.equal(d, e)


def test_ratio_override_per_call():
    masker = ImagePatchMasker(patch_size=4, ratio=0.5)
    assert (masker(_img(), ratio=0.25).mask.sum((2, 3)) == 6).all()


def test_errors():
    masker = ImagePatchMasker(patch_size=8, ratio=0.5)
    with pytest.raises(DataError, match=r"image size 16x20 \(H x W\) is not divisible by patch_size=8"):
        masker(_img(height=16, width=20))
    with pytest.raises(ValueError, match=r"\(B, N, C, H, W\)") as err:
        masker(torch.zeros(3, 16, 16))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ConfigError, match=r"ratio must be a number in \[0, 1\]"):
        ImagePatchMasker(patch_size=8, ratio=1.5)
    with pytest.raises(ConfigError, match="patch_size must be a positive int"):
        ImagePatchMasker(patch_size=0, ratio=0.5)


def test_builds_from_registry():
    masker = MODELS.build(dict(type="ImagePatchMasker", patch_size=8, ratio=0.5))
    assert isinstance(masker, ImagePatchMasker) and masker.mask_token.shape == (3, 8, 8)
    with pytest.raises(BuildError, match="missing required argument 'ratio'"):
        MODELS.build(dict(type="ImagePatchMasker", patch_size=8))
