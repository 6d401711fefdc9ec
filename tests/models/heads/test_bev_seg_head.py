"""BEVSegHead: the resampling lands each output cell on the right place of the input map, the focal loss is
torchvision's definition (checked against a float64 formula), and bad ground truth is refused."""

import math

import pytest
import torch

from nsmae.errors import DataError, NsmaeError
from nsmae.models.heads.bev_seg_head import BEVSegHead, sigmoid_focal_loss
from nsmae.structures import Geometry


def _geometry(bev_range, map_range, map_resolution) -> Geometry:
    """A geometry over ``bev_range`` (one voxel per 2 m, one layer over [-5, 3] m) with the map grid given."""
    x0, y0, x1, y1 = bev_range
    return Geometry([x0, y0, -5, x1, y1, 3], [2, 2, 8], map_range=map_range, map_resolution=map_resolution)


def test_resampling_of_a_linear_ramp_gives_the_metric_cell_centres():
    # Input map over [-32, 32] m at 2 m cells holding each cell centre's x (channel 0) and y (channel 1):
    # bilinear sampling of a linear function is exact, so output cell (j, i) must read its own centre.
    head = BEVSegHead(2, geometry=_geometry([-32, -32, 32, 32], [-20, -10, 20, 30], 0.5))
    assert head.grid_size == (80, 80)
    c = -31 + 2 * torch.arange(32, dtype=torch.float32)
    ramp = torch.stack([c.view(1, 32).expand(32, 32), c.view(32, 1).expand(32, 32)])[None]
    sampled = torch.nn.functional.grid_sample(ramp, head.sample_grid[None], align_corners=False)
    xs = -20 + 0.25 + 0.5 * torch.arange(80)
    ys = -10 + 0.25 + 0.5 * torch.arange(80)
    assert torch.allclose(sampled[0, 0], xs.view(1, 80).expand(80, 80), atol=1e-4)  # columns along x
    assert torch.allclose(sampled[0, 1], ys.view(80, 1).expand(80, 80), atol=1e-4)  # rows along y


def test_cells_outside_the_input_get_no_evidence():
    head = BEVSegHead(1, geometry=_geometry([-10, -10, 10, 10], [-20, -20, 20, 20], 1.0))
    sampled = torch.nn.functional.grid_sample(torch.ones(1, 1, 10, 10), head.sample_grid[None], align_corners=False)
    assert sampled[0, 0, 0, 0] == 0 and sampled[0, 0, 20, 20] == 1


def test_focal_loss_matches_the_published_formula():
    torch.manual_seed(0)
    x = torch.randn(200, dtype=torch.float64) * 3
    t = (torch.rand(200) > 0.6).double()
    got = sigmoid_focal_loss(x, t, alpha=0.25, gamma=2.0)
    ref = []
    for xi, ti in zip(x.tolist(), t.tolist()):
        p = 1 / (1 + math.exp(-xi))
        pt, at = (p, 0.25) if ti == 1 else (1 - p, 0.75)
        ref.append(-at * (1 - pt) ** 2 * math.log(pt))
    assert torch.allclose(got, torch.tensor(ref, dtype=torch.float64), rtol=1e-10, atol=1e-12)


def test_loss_terms_per_layer_and_valid_mask():
    torch.manual_seed(0)
    head = BEVSegHead(8, geometry=_geometry([-8, -8, 8, 8], None, 1.0), loss="bce")  # map_range: the BEV range
    logits = head(torch.randn(2, 8, 4, 4))
    assert logits.shape == (2, 6, 16, 16)
    gt = (torch.rand(2, 6, 16, 16) > 0.5).float()
    valid = torch.zeros(2, 16, 16)
    valid[:, :8] = 1
    losses = head.loss(logits, gt, valid)
    assert sorted(losses) == sorted(f"loss_seg_{n}" for n in head.map_classes)
    ref = torch.nn.functional.binary_cross_entropy_with_logits(logits[:, 2, :8], gt[:, 2, :8])
    assert torch.allclose(losses["loss_seg_walkway"], ref, atol=1e-6)
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in head.parameters())
    probs = head.predict(logits)
    assert probs.min() >= 0 and probs.max() <= 1


def test_gt_on_another_grid_is_refused_with_the_fix():
    head = BEVSegHead(4, geometry=dict(point_cloud_range=[-8, -8, -5, 8, 8, 3], voxel_size=[2, 2, 8],
                                       map_resolution=1.0))
    assert head.grid_size == (16, 16)
    logits = head(torch.randn(1, 4, 4, 4))
    with pytest.raises(DataError, match="LoadMapMasks"):
        head.loss(logits, torch.zeros(1, 6, 32, 32))
    with pytest.raises(ValueError, match=r"expected a \(B, 4, Y, X\) BEV map, got \(1, 3, 4, 4\)") as err:
        head(torch.randn(1, 3, 4, 4))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input


def test_map_grid_of_no_whole_cells_is_a_config_error():
    from nsmae.errors import ConfigError

    with pytest.raises(ConfigError, match=r"map_range along y .* \[-8.3, 8\) is 32.6 cells of 0.5, not a whole "
                                          r"number; use a max of 7.7 or 8.2"):
        BEVSegHead(1, geometry=_geometry([-8, -8, 8, 8], [-8, -8.3, 8, 8], 0.5))


def test_conv_first_convolves_on_the_input_grid_then_resamples():
    # float64 reference: convs (conv-BN-ReLU, eval statistics) on the 2 m input map, bilinear resampling of
    # their output onto the 0.5 m map cells, then the 1x1 classifier.
    torch.manual_seed(0)
    geo = _geometry([-16, -16, 16, 16], [-16, -16, 16, 16], 0.5)
    head = BEVSegHead(4, geometry=geo, channels=5, num_convs=2, conv_first=True).double().eval()
    for m in head.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.3, 0.3)
            m.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 4, 16, 16, dtype=torch.float64)
    F = torch.nn.functional
    t = x
    for conv, bn in ((head.convs[0], head.convs[1]), (head.convs[3], head.convs[4])):
        t = F.conv2d(t, conv.weight, None, padding=1)
        t = (t - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
        t = torch.relu(t * bn.weight[:, None, None] + bn.bias[:, None, None])
    # bilinear resampling by hand: output cell centre (x, y) in input-cell units, align_corners=False
    c = -16 + 0.25 + 0.5 * torch.arange(64, dtype=torch.float64)  # output cell centres (m)
    u = (c + 16) / 2 - 0.5  # continuous input index of each centre
    i0 = u.floor().long()
    w1 = u - i0
    lo, hi = i0.clamp(0, 15), (i0 + 1).clamp(0, 15)
    w_lo = torch.where(i0 < 0, 0.0, 1 - w1)  # zero padding: a sample outside the map contributes nothing
    w_hi = torch.where(i0 + 1 > 15, 0.0, w1)
    rows = t[:, :, lo, :] * w_lo[:, None] + t[:, :, hi, :] * w_hi[:, None]  # along y
    res = rows[:, :, :, lo] * w_lo + rows[:, :, :, hi] * w_hi  # along x
    want = F.conv2d(res, head.classifier.weight, head.classifier.bias)
    got = head(x)
    assert got.shape == (2, len(head.map_classes), 64, 64)
    assert torch.allclose(got, want, atol=1e-10)
    # the default order (BEVFusion's) differs: resampling first
    head.conv_first = False
    assert not torch.allclose(head(x), want, atol=1e-3)
