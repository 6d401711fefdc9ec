"""FPNPerspectiveRenderHead (VFF's perspective render net): channel k of the density layer is depth bin k, channel
k * C + c of the radiance layer is modality c of bin k, the top-down path adds the coarse level, and the render is
eq. 4 along the depth bins (against a float64 reference)."""

import math

import pytest
import torch

from nsmae.models.renderers import FPNPerspectiveRenderHead


def _head(**kw):
    args = dict(in_channels=[8, 16], channels=4, dbound=[1.0, 9.0, 1.0], out_channels=3, num_convs=0)
    args.update(kw)
    return FPNPerspectiveRenderHead(**args)


def _zero(head):
    with torch.no_grad():
        for p in head.parameters():
            p.zero_()


def test_density_channel_k_is_bin_k_and_radiance_is_bin_major():
    torch.manual_seed(0)
    head = _head(sigma_activation="relu")
    _zero(head)
    k, colour = 5, torch.tensor([0.2, 0.7, 0.9])
    with torch.no_grad():
        head.sigma_layer.bias[k] = 50.0  # an opaque wall in bin k only
        logits = torch.logit(colour)
        head.radiance_layer.bias.fill_(-20.0)
        head.radiance_layer.bias[k * 3: k * 3 + 3] = logits  # bin k's colour; every other bin black
    feats = [torch.randn(2 * 3, 8, 4, 6), torch.randn(2 * 3, 16, 2, 3)]
    out = head(feats, cams=3)
    assert out["depth"].shape == (2, 3, 4, 6) and out["rendered"].shape == (2, 3, 3, 4, 6)
    torch.testing.assert_close(out["depth"], torch.full((2, 3, 4, 6), 1.0 + k))  # bin k starts at 1 + k m
    torch.testing.assert_close(out["rendered"], colour.view(1, 1, 3, 1, 1).expand(2, 3, 3, 4, 6), atol=1e-5,
                               rtol=0)
    assert out["ray_index"] is None and out["sample_depths"][k] == 1.0 + k


def test_top_down_path_and_render_match_a_float64_reference():
    torch.manual_seed(1)
    head = _head(sigma_activation="softplus", num_convs=1).double().requires_grad_(False)
    fine, coarse = torch.randn(2, 8, 4, 6, dtype=torch.float64), torch.randn(2, 16, 2, 3, dtype=torch.float64)
    out = head([fine, coarse], cams=2)
    # reference: lateral(fine) + nearest-upsampled lateral(coarse), the smoothing conv, the two output layers
    x = head.lateral[0](fine) + head.lateral[1](coarse).repeat_interleave(2, -2).repeat_interleave(2, -1)
    x = torch.relu(head.smooth[0](x))
    sigma = torch.nn.functional.softplus(head.sigma_layer(x))  # (2, D, 4, 6)
    rad = torch.sigmoid(head.radiance_layer(x)).view(2, 8, 3, 4, 6)
    delta = 1.0
    for cam, r, c in ((0, 0, 0), (1, 3, 5), (1, 2, 1)):
        s = sigma[cam, :, r, c]
        alpha = 1 - torch.exp(-s * delta)
        trans = torch.cumprod(torch.cat([torch.ones(1, dtype=s.dtype), 1 - alpha[:-1]]), 0)
        w = trans * alpha
        depth = 1.0 + (w * torch.arange(8, dtype=s.dtype)).sum()  # near + sum w_i t_i (docs/method.md, eq. 4)
        colour = (w[:, None] * rad[cam, :, :, r, c]).sum(0)
        assert math.isclose(float(out["depth"][0, cam, r, c]), float(depth), rel_tol=1e-9)
        torch.testing.assert_close(out["rendered"][0, cam, :, r, c], colour)


def test_upsampling_and_errors():
    head = _head(upsample=2)
    out = head([torch.randn(2, 8, 4, 6), torch.randn(2, 16, 2, 3)], cams=1)
    assert out["depth"].shape == (2, 1, 8, 12)
    with pytest.raises(ValueError, match="feature levels"):
        head([torch.randn(2, 8, 4, 6)], cams=1)
    with pytest.raises(Exception, match=r"expected \(B\*N, 16, H, W\)"):
        head([torch.randn(2, 8, 4, 6), torch.randn(2, 15, 2, 3)], cams=1)
    with pytest.raises(Exception, match="in_channels must be a list"):
        _head(in_channels=8)
