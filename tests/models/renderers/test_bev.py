"""BEVRenderHead: height sample k (from the top) is channel k; depth is metres below z_max."""

from __future__ import annotations

import math

import pytest
import torch

from nsmae.errors import ConfigError, NsmaeError
from nsmae.models.renderers import BEVRenderHead
from nsmae.registry import MODELS
from nsmae.structures import Geometry

PCR = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
GEOMETRY = Geometry(PCR, [0.075, 0.075, 0.2])  # BEVFusion's nuScenes grid: 40 voxel layers
BINS = 8  # dz = 1 m


def _hand_set_head(out_channels=0):
    """num_layers=0, 3x3 kernels with only the centre tap: sigma_k = relu(e[k]);
    radiance (k, c) = sigmoid(e[BINS + k * out_channels + c])."""
    head = BEVRenderHead(
        in_channels=BINS * (1 + out_channels), hidden_channels=4, num_layers=0, geometry=GEOMETRY,
        num_height_bins=BINS, out_channels=out_channels,
    ).double()
    with torch.no_grad():
        for layer in (head.sigma_layer, head.radiance_layer):
            if layer is not None:
                layer.weight.zero_()
                layer.bias.zero_()
        for k in range(BINS):
            head.sigma_layer.weight[k, k, 1, 1] = 1.0
            for c in range(out_channels):
                head.radiance_layer.weight[k * out_channels + c, BINS + k * out_channels + c, 1, 1] = 1.0
    return head


def test_density_of_height_bin_k_renders_depth_k_dz_below_the_top():
    rows, cols = 3, 4
    k = torch.tensor([[0, 1, 2, 3], [4, 5, 6, 7], [7, 3, 0, 5]])
    emb = torch.zeros(1, BINS * 3, rows, cols, dtype=torch.float64)
    emb[0, :BINS] = torch.nn.functional.one_hot(k, BINS).permute(2, 0, 1).double() * 80.0
    gen = torch.Generator().manual_seed(0)
    emb[0, BINS:] = torch.randn(BINS * 2, rows, cols, generator=gen, dtype=torch.float64)
    head = _hand_set_head(out_channels=2)
    out = head(emb)
    assert out["sigma"].shape == (1, BINS, rows, cols) and out["depth"].shape == (1, rows, cols)
    # Channel k of sigma is exactly the density of sample k, per cell.
    torch.testing.assert_close(out["sigma"][0], emb[0, :BINS])
    alpha = 1 - math.exp(-80.0 * 1.0)
    torch.testing.assert_close(out["depth"][0], alpha * k.double() * 1.0)  # metres below z_max = 3 m
    # Extra modality, bin-major: radiance (k, c) <- input channel BINS + 2k + c.
    want_rad = torch.sigmoid(emb[0, BINS:]).view(BINS, 2, rows, cols)
    torch.testing.assert_close(out["radiance"][0], want_rad)
    picked = want_rad.gather(0, k.view(1, 1, rows, cols).expand(1, 2, rows, cols))[0]
    torch.testing.assert_close(out["rendered"][0], alpha * picked)
    torch.testing.assert_close(head.sample_heights, torch.arange(3.0, -5.0, -1.0, dtype=torch.float64))


def test_random_head_matches_a_float64_loop_over_height_samples():
    torch.manual_seed(0)
    head = BEVRenderHead(in_channels=6, hidden_channels=5, num_layers=2, geometry=GEOMETRY,
                         sigma_activation="softplus").double()
    assert head.num_samples == 40 == GEOMETRY.height_bins  # one height sample per voxel layer by default
    out = head(torch.randn(2, 6, 5, 7, dtype=torch.float64))
    sigma = out["sigma"]  # (B, D', Y, X)
    dz = 8.0 / 40
    trans = torch.ones(2, 5, 7, dtype=torch.float64)
    depth = torch.zeros(2, 5, 7, dtype=torch.float64)
    for i in range(40):
        alpha = 1 - torch.exp(-sigma[:, i] * dz)
        depth += trans * alpha * (i * dz)
        trans = trans * (1 - alpha)
    torch.testing.assert_close(out["depth"], depth)
    torch.testing.assert_close(out["acc"], 1 - trans)


def test_bev_errors_and_registry():
    head = MODELS.build(dict(type="BEVRenderHead", in_channels=6, hidden_channels=5, num_layers=1,
                             num_height_bins=41), context={"geometry": dict(point_cloud_range=PCR,
                                                                           voxel_size=[0.075, 0.075, 0.2])})
    assert head.num_samples == 41 and "radiance" not in head(torch.randn(1, 6, 4, 4))
    with pytest.raises(ValueError, match=r"BEV map \(B, C=6, Y, X\)") as err:
        head(torch.randn(1, 5, 4, 4))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ConfigError, match="num_height_bins must be a positive int"):
        BEVRenderHead(in_channels=6, hidden_channels=5, num_layers=1, geometry=GEOMETRY, num_height_bins=0)
    with pytest.raises(ConfigError, match="BEVRenderHead needs a geometry"):
        BEVRenderHead(in_channels=6, hidden_channels=5, num_layers=1)
    with pytest.raises(ConfigError, match="a background value needs out_channels > 0"):
        BEVRenderHead(in_channels=6, hidden_channels=5, num_layers=1, geometry=GEOMETRY, num_height_bins=4,
                      background=[0.0])
