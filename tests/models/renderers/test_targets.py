"""Colour targets (de-normalise + resize) and ray gathering, against NumPy written here."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nsmae.errors import NsmaeError
from nsmae.models.renderers import gather_rays, make_color_target, sample_ray_index

MEAN = [123.675, 116.28, 103.53]
STD = [58.395, 57.12, 57.375]


def _normalised(pixels):
    return (pixels - torch.tensor(MEAN).view(1, 1, 3, 1, 1)) / torch.tensor(STD).view(1, 1, 3, 1, 1)


def test_block_average_of_the_denormalised_image():
    gen = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (2, 3, 3, 16, 24), generator=gen).float()
    target = make_color_target(_normalised(pixels), torch.tensor(MEAN), torch.tensor(STD), size=(4, 6))
    ref = pixels.numpy().astype(np.float64).reshape(2, 3, 3, 4, 4, 6, 4).mean((4, 6)) / 255.0
    assert target.shape == (2, 3, 3, 4, 6) and target.dtype == torch.float32
    np.testing.assert_allclose(target.numpy(), ref, atol=1e-5)


def test_per_sample_stats_unit_range_and_non_integer_resize():
    gen = torch.Generator().manual_seed(1)
    pixels = torch.rand(2, 1, 3, 10, 14, generator=gen)
    mean = torch.tensor([[0.4, 0.5, 0.6], [0.1, 0.2, 0.3]])
    std = torch.tensor([[0.2, 0.25, 0.3], [0.5, 0.5, 0.5]])
    img = (pixels - mean.view(2, 1, 3, 1, 1)) / std.view(2, 1, 3, 1, 1)
    same = make_color_target(img, mean, std)  # means <= 1: pixel_max 1
    torch.testing.assert_close(same, pixels)
    resized = make_color_target(img, mean, std, size=(4, 6))
    assert resized.shape == (2, 1, 3, 4, 6) and resized.min() >= 0 and resized.max() <= 1
    torch.testing.assert_close(resized.mean(), pixels.mean(), atol=0.03, rtol=0)


def test_target_shares_no_storage_and_has_no_grad():
    img = torch.randn(1, 2, 3, 8, 8, requires_grad=True)
    target = make_color_target(img, MEAN, STD)
    assert not target.requires_grad
    assert target.untyped_storage().data_ptr() != img.untyped_storage().data_ptr()
    with pytest.raises(ValueError, match=r"img_norm_mean must have shape \(3,\) or \(B, 3\)") as err:
        make_color_target(img, [1.0, 2.0], STD)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match=r"\(B, N, 3, H, W\)"):
        make_color_target(img[0], MEAN, STD)


def test_gather_rays_picks_the_indexed_pixels():
    gen = torch.Generator().manual_seed(2)
    maps = torch.randn(2, 3, 4, 5, 6, generator=gen)  # (B, N, C, H, W)
    idx = sample_ray_index((2, 3), 30, 9, "cpu", gen)
    got = gather_rays(maps, idx)
    assert got.shape == (2, 3, 4, 9)
    for b in range(2):
        for n in range(3):
            rows, cols = idx[b, n] // 6, idx[b, n] % 6
            torch.testing.assert_close(got[b, n], maps[b, n][:, rows, cols])
    assert (idx.diff(dim=-1) > 0).all()  # distinct and ascending
    assert sample_ray_index((1, 1), 5, 99, "cpu").shape == (1, 1, 5)
