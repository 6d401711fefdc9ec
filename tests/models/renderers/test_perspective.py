"""PerspectiveRenderHead: density of sample k comes from bin k (the authors' reshape bug), depth in metres."""

from __future__ import annotations

import math

import pytest
import torch

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.renderers import PerspectiveRenderHead, depth_bin_samples, gather_rays
from nsmae.registry import MODELS

DBOUND = [1.0, 60.0, 0.5]  # BEVFusion's: 118 bins
D = 118


def _hand_set_head(**kw):
    """num_layers=0, 1x1: sigma = relu(e[channel 0]), radiance c = sigmoid(e[channel 1 + c]) of the SAME bin."""
    head = PerspectiveRenderHead(in_channels=4, hidden_channels=8, num_layers=0, dbound=DBOUND, **kw)
    with torch.no_grad():
        head.sigma_layer.weight.zero_()
        head.sigma_layer.bias.zero_()
        head.sigma_layer.weight[0, 0] = 1.0
        head.radiance_layer.weight.zero_()
        head.radiance_layer.bias.zero_()
        for c in range(3):
            head.radiance_layer.weight[c, 1 + c] = 1.0
    return head


def _embedding_with_walls(bins_per_pixel, height=2, width=3, density=100.0, seed=0):
    """(1, 1, 4, D, H, W): channel 0 is `density` only at one bin per pixel; channels 1-3 random colours."""
    gen = torch.Generator().manual_seed(seed)
    emb = torch.zeros(1, 1, 4, D, height, width, dtype=torch.float64)
    emb[:, :, 1:] = torch.randn(1, 1, 3, D, height, width, generator=gen, dtype=torch.float64)
    k = torch.tensor(bins_per_pixel).view(height, width)
    for i in range(height):
        for j in range(width):
            emb[0, 0, 0, k[i, j], i, j] = density
    return emb, k


def _assert_density_is_bin_k(sigma, k, density=100.0):
    """sigma (H, W, D) of one camera: exactly `density` at bin k[i, j] of pixel (i, j), 0 at every other bin."""
    expected = torch.zeros_like(sigma)
    expected.scatter_(-1, k.unsqueeze(-1), density)
    torch.testing.assert_close(sigma, expected)


def test_sigma_of_sample_k_is_the_density_of_bin_k():
    bins = [0, 5, 60, 88, 100, 117]
    emb, k = _embedding_with_walls(bins)
    head = _hand_set_head().double()
    out = head(emb)
    assert out["sigma"].shape == (1, 1, D, 2, 3)
    _assert_density_is_bin_k(out["sigma"][0, 0].permute(1, 2, 0), k)
    # Radiance of sample d is the sigmoid of bin d's colour channels, for every bin.
    torch.testing.assert_close(out["radiance"][0, 0], torch.sigmoid(emb[0, 0, 1:]).transpose(0, 1))
    # Rendered depth, float64 by hand: an opaque wall at bin k renders d_min + k step (bin start).
    alpha = 1 - math.exp(-100.0 * 0.5)
    for i in range(2):
        for j in range(3):
            kk = int(k[i, j])
            want = 1.0 + alpha * kk * 0.5
            assert out["depth"][0, 0, i, j].item() == pytest.approx(want, abs=1e-9)
            colour = alpha * torch.sigmoid(emb[0, 0, 1:, kk, i, j])
            torch.testing.assert_close(out["rendered"][0, 0, :, i, j], colour)
            assert out["weights"][0, 0, :, i, j].argmax().item() == kk


def test_the_check_catches_the_authors_interleaved_reshape():
    """Decode the same per-bin outputs as the authors did: the density check above must reject it."""
    emb, k = _embedding_with_walls([0, 5, 60, 88, 100, 117])
    # Per-bin 4-channel outputs (density, r, g, b) of the hand-set 1x1 layer: (B*N, D, 4, H, W).
    per_bin = torch.cat([emb[0, :, :1], emb[0, :, 1:]], 1).permute(0, 2, 1, 3, 4)
    flat = per_bin.reshape(1, 4 * D, 2, 3)  # the authors' .view(B*N, 4*D, H, W)
    sigma_wrong = torch.relu(flat[:, 3 * D:])  # "the last quarter is density": bins 88.5-117 only
    with pytest.raises(AssertionError):
        _assert_density_is_bin_k(sigma_wrong[0].permute(1, 2, 0), k)
    # ...while the right decoding of the same tensor passes it.
    _assert_density_is_bin_k(torch.relu(per_bin[0, :, 0]).permute(1, 2, 0), k)


def test_bins_never_mix_in_a_random_multilayer_head():
    torch.manual_seed(0)
    head = PerspectiveRenderHead(
        in_channels=5, hidden_channels=6, num_layers=2, dbound=[2.0, 6.0, 0.5], kernel_size=3, upsample=2,
        sigma_activation="softplus",
    ).double()
    emb = torch.randn(1, 2, 5, 8, 3, 4, dtype=torch.float64, requires_grad=True)
    out = head(emb)
    for d in (0, 3, 7):
        (grad,) = torch.autograd.grad(
            out["sigma"][:, :, d].sum() + out["radiance"][:, :, d].sum(), emb, retain_graph=True
        )
        per_bin = grad.abs().sum((0, 1, 2, 4, 5))
        assert per_bin[d] > 0 and per_bin.sum() == per_bin[d], d


def test_centre_positions_and_far_background():
    emb, k = _embedding_with_walls([3, 10, 20, 30, 40, 50])
    out = _hand_set_head(sample_position="centre").double()(emb)
    alpha = 1 - math.exp(-50.0)
    torch.testing.assert_close(out["depth"][0, 0], 1.0 + alpha * (k.double() * 0.5 + 0.25))
    empty = torch.zeros(1, 1, 4, D, 1, 1, dtype=torch.float64)
    far = _hand_set_head(background="far").double()(empty)
    assert far["depth"].item() == pytest.approx(1.0 + D * 0.5)  # d_max


def test_depth_bins_follow_dbound_like_lss():
    s = depth_bin_samples(DBOUND)
    assert s.t.numel() == len(torch.arange(*DBOUND)) == 118 and s.near == 1.0
    torch.testing.assert_close(s.distances, torch.arange(1.0, 60.0, 0.5, dtype=torch.float64))
    assert torch.all(s.deltas == 0.5)
    assert depth_bin_samples([1.0, 60.0, 1.0]).t.numel() == 59


@pytest.mark.parametrize("kernel_size,upsample", [(1, 1), (3, 1), (1, 2)])
def test_ray_subset_equals_the_full_render_at_those_rays(kernel_size, upsample):
    torch.manual_seed(1)
    head = PerspectiveRenderHead(
        in_channels=3, hidden_channels=4, num_layers=1, dbound=[1.0, 5.0, 0.5], kernel_size=kernel_size,
        upsample=upsample, ray_subsample=7, sigma_activation="softplus",
    )
    emb = torch.randn(2, 3, 3, 8, 4, 5)
    sub = head.train()(emb, generator=torch.Generator().manual_seed(0))
    full = head.eval()(emb)
    idx = sub["ray_index"]
    assert idx.shape == (2, 3, 7) and full["ray_index"] is None
    assert full["depth"].shape == (2, 3, 4 * upsample, 5 * upsample)
    assert all(len(set(row.tolist())) == 7 for row in idx.view(6, 7))
    torch.testing.assert_close(sub["depth"], gather_rays(full["depth"], idx))
    torch.testing.assert_close(sub["rendered"], gather_rays(full["rendered"], idx))
    torch.testing.assert_close(sub["sigma"], gather_rays(full["sigma"], idx))
    torch.testing.assert_close(sub["weights"], gather_rays(full["weights"], idx))


def test_gradients_reach_every_layer_and_bf16_autocast_runs():
    head = MODELS.build(dict(type="PerspectiveRenderHead", in_channels=3, hidden_channels=4, num_layers=1,
                             dbound=[1.0, 5.0, 0.5], sigma_activation="softplus"))
    emb = torch.randn(1, 2, 3, 8, 4, 4, requires_grad=True)
    out = head(emb)
    (out["depth"].mean() + out["rendered"].mean()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    assert emb.grad.abs().sum() > 0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out16 = head(emb.detach())
    assert out16["depth"].dtype == torch.float32 and torch.isfinite(out16["depth"]).all()


def test_errors():
    head = PerspectiveRenderHead(in_channels=4, hidden_channels=8, num_layers=1, dbound=DBOUND)
    with pytest.raises(DataError, match=r"does not match in_channels=4 and D=118 depth bins"):
        head(torch.zeros(1, 1, 4, 100, 2, 2))
    with pytest.raises(ValueError, match=r"frustum volume \(B, N, C, D, H', W'\)") as err:
        head(torch.zeros(1, 4, 118, 2, 2))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ConfigError, match="dbound must be"):
        PerspectiveRenderHead(in_channels=4, hidden_channels=8, num_layers=1, dbound=[1.0, 60.0])
    with pytest.raises(ConfigError, match="kernel_size must be odd"):
        PerspectiveRenderHead(in_channels=4, hidden_channels=8, num_layers=1, dbound=DBOUND, kernel_size=2)
    with pytest.raises(ConfigError, match="sigma_activation must be one of"):
        PerspectiveRenderHead(in_channels=4, hidden_channels=8, num_layers=1, dbound=DBOUND, sigma_activation="exp")


def _channels_last(emb):
    """The LSS layout: a (B, N, C, D, H', W') permuted view of a contiguous (B, N, D, H', W', C) tensor."""
    return emb.permute(0, 1, 3, 4, 5, 2).contiguous().permute(0, 1, 5, 2, 3, 4)


@pytest.mark.parametrize("subsample", [None, 6])
def test_channels_last_frustum_gives_the_same_render(subsample):
    torch.manual_seed(2)
    head = PerspectiveRenderHead(in_channels=5, hidden_channels=6, num_layers=2, dbound=[1.0, 5.0, 0.5],
                                 ray_subsample=subsample, sigma_activation="softplus")
    emb = torch.randn(2, 3, 5, 8, 4, 5)
    emb_cl = _channels_last(emb)
    assert emb_cl.stride(2) == 1 and torch.equal(emb_cl, emb)
    a = head(emb, generator=torch.Generator().manual_seed(0))
    b = head(emb_cl, generator=torch.Generator().manual_seed(0))
    for key in ("sigma", "radiance", "depth", "rendered", "weights", "acc"):
        torch.testing.assert_close(a[key], b[key], msg=key)
    # The same gradients through both layouts (the channels-last path picks rays with index_select).
    e1 = emb.clone().requires_grad_(True)
    e2 = emb.clone().requires_grad_(True)
    g1 = head(e1, generator=torch.Generator().manual_seed(0))
    g2 = head(_channels_last(e2), generator=torch.Generator().manual_seed(0))
    (g1["depth"].sum() + g1["rendered"].sum()).backward()
    (g2["depth"].sum() + g2["rendered"].sum()).backward()
    torch.testing.assert_close(e1.grad, e2.grad)


def test_hand_set_density_check_holds_for_the_lss_layout():
    emb, k = _embedding_with_walls([0, 5, 60, 88, 100, 117])
    out = _hand_set_head().double()(_channels_last(emb))
    _assert_density_is_bin_k(out["sigma"][0, 0].permute(1, 2, 0), k)
    torch.testing.assert_close(out["depth"][0, 0], 1.0 + (1 - math.exp(-50.0)) * k.double() * 0.5)
