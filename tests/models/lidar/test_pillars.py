"""PillarFeatureNet against a float64 per-pillar reference; PointPillarsScatter places features at (y, x)."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import ConfigError, NsmaeError
from nsmae.models.lidar import PillarFeatureNet, PointPillarsScatter
from nsmae.structures import Geometry

DT = torch.float64
VOXEL = (0.5, 0.25, 8.0)
RANGE = (-4.0, -2.0, -5.0, 4.0, 2.0, 3.0)  # X = 16, Y = 16 cells
GEOMETRY = Geometry(RANGE, VOXEL)
GRID_4X5 = Geometry([0, 0, 0, 5, 4, 1], [1, 1, 1])  # a (Y, X) = (4, 5) pillar grid


def _pillars(gen, v=5, k=6):
    coords = torch.stack([torch.tensor([0, 0, 1, 1, 1]), torch.zeros(v, dtype=torch.long),
                          torch.tensor([3, 0, 15, 7, 3]), torch.tensor([2, 15, 0, 8, 2])], 1)  # (b, z, y, x)
    num_points = torch.tensor([1, 6, 3, 2, 4])
    voxels = torch.zeros(v, k, 4, dtype=DT)
    for i in range(v):  # points inside their pillar
        n = int(num_points[i])
        x0 = RANGE[0] + VOXEL[0] * coords[i, 3]
        y0 = RANGE[1] + VOXEL[1] * coords[i, 2]
        u = torch.rand(n, 4, generator=gen, dtype=DT)
        voxels[i, :n] = torch.stack([x0 + VOXEL[0] * u[:, 0], y0 + VOXEL[1] * u[:, 1], -5 + 8 * u[:, 2], u[:, 3]], 1)
        voxels[i, n:] = 1e3  # padding garbage
    return voxels, num_points, coords


def test_pillar_features_match_a_per_pillar_reference():
    gen = torch.Generator().manual_seed(0)
    pfn = PillarFeatureNet(4, feat_channels=(6, 5), with_distance=True, geometry=GEOMETRY).to(DT).eval()
    with torch.no_grad():
        for bn in pfn.norms:
            bn.running_mean.uniform_(-0.2, 0.2, generator=gen)
            bn.running_var.uniform_(0.5, 1.5, generator=gen)
            bn.weight.uniform_(0.5, 1.5, generator=gen)
            bn.bias.uniform_(-0.1, 0.1, generator=gen)
    voxels, num_points, coords = _pillars(gen)
    out = pfn(voxels, num_points, coords)
    assert out.shape == (5, 5)

    def layer(h, i):
        bn = pfn.norms[i]
        return torch.relu((h @ pfn.linears[i].weight.T - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps)
                          * bn.weight + bn.bias)

    for i in range(5):
        pts = voxels[i, : int(num_points[i])]
        xyz = pts[:, :3]
        centre = torch.tensor([RANGE[0] + VOXEL[0] * (coords[i, 3] + 0.5), RANGE[1] + VOXEL[1] * (coords[i, 2] + 0.5),
                               RANGE[2] + VOXEL[2] * 0.5], dtype=DT)
        h = torch.cat([pts, xyz - xyz.mean(0), xyz - centre, xyz.norm(dim=1, keepdim=True)], 1)
        h1 = layer(h, 0)
        h2 = layer(torch.cat([h1, h1.max(0).values.expand_as(h1)], 1), 1)
        torch.testing.assert_close(out[i], h2.max(0).values, rtol=1e-12, atol=1e-12)


def test_avg_mode_is_the_mean_over_valid_points():
    gen = torch.Generator().manual_seed(2)
    pfn = PillarFeatureNet(4, feat_channels=(3,), with_cluster_center=False, with_voxel_center=False,
                           geometry=GEOMETRY, mode="avg").to(DT).eval()
    voxels, num_points, coords = _pillars(gen)
    out = pfn(voxels, num_points, coords)
    bn = pfn.norms[0]
    for i in range(5):
        h = voxels[i, : int(num_points[i])] @ pfn.linears[0].weight.T
        h = torch.relu((h - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias)
        torch.testing.assert_close(out[i], h.mean(0), rtol=1e-12, atol=1e-12)


def test_batch_norm_statistics_use_only_valid_points():
    gen = torch.Generator().manual_seed(1)
    pfn = PillarFeatureNet(4, feat_channels=(3,), geometry=GEOMETRY).to(DT).train()
    pfn.norms[0].momentum = 1.0  # running_mean becomes this batch's mean
    voxels, num_points, coords = _pillars(gen)
    pfn(voxels, num_points, coords)
    rows = []
    for i in range(5):
        pts = voxels[i, : int(num_points[i])]
        xyz = pts[:, :3]
        centre = torch.tensor([RANGE[0] + VOXEL[0] * (coords[i, 3] + 0.5), RANGE[1] + VOXEL[1] * (coords[i, 2] + 0.5),
                               RANGE[2] + VOXEL[2] * 0.5], dtype=DT)
        rows.append(torch.cat([pts, xyz - xyz.mean(0), xyz - centre], 1) @ pfn.linears[0].weight.T)
    torch.testing.assert_close(pfn.norms[0].running_mean, torch.cat(rows).mean(0), rtol=1e-12, atol=1e-12)


def test_scatter_puts_each_pillar_at_its_cell():
    scatter = PointPillarsScatter(in_channels=2, geometry=GRID_4X5)
    assert scatter.output_shape == (4, 5)  # (Y, X)
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], requires_grad=True)
    coords = torch.tensor([[0, 0, 1, 3], [1, 0, 3, 0], [1, 0, 0, 4]], dtype=torch.int32)  # (b, z, y, x)
    bev = scatter(feats, coords, batch_size=2)
    assert bev.shape == (2, 2, 4, 5)
    expected = torch.zeros(2, 2, 4, 5)
    expected[0, :, 1, 3] = torch.tensor([1.0, 2.0])  # row y = 1, column x = 3
    expected[1, :, 3, 0] = torch.tensor([3.0, 4.0])
    expected[1, :, 0, 4] = torch.tensor([5.0, 6.0])
    assert torch.equal(bev, expected)
    bev.sum().backward()
    assert torch.equal(feats.grad, torch.ones(3, 2))


def test_errors():
    with pytest.raises(ConfigError, match="mode must be 'max' or 'avg'"):
        PillarFeatureNet(mode="median")
    with pytest.raises(ConfigError, match="even except the last"):
        PillarFeatureNet(feat_channels=(5, 4), geometry=GEOMETRY)
    with pytest.raises(ConfigError, match="PointPillarsScatter needs a geometry"):
        PointPillarsScatter(2)
    with pytest.raises(ConfigError, match="PillarFeatureNet needs a geometry"):
        PillarFeatureNet(4)
    # contract checks on what the calling code hands over: ValueError, not a user-data error
    scatter = PointPillarsScatter(2, GRID_4X5)
    with pytest.raises(ValueError, match=r"got b in \[0, 0\], y in \[4, 4\]") as err:
        scatter(torch.zeros(1, 2), torch.tensor([[0, 0, 4, 0]]), 1)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"pillar_features must be \(V, 2\), got \(1, 3\)"):
        scatter(torch.zeros(1, 3), torch.tensor([[0, 0, 0, 0]]), 1)
    pfn = PillarFeatureNet(4, geometry=dict(point_cloud_range=RANGE, voxel_size=VOXEL))
    with pytest.raises(ValueError, match=r"every pillar needs 1..K=2 points") as err:
        pfn(torch.zeros(1, 2, 4), torch.tensor([3]), torch.zeros(1, 4, dtype=torch.long))
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"expected voxels \(V, K, F >= 4\)"):
        pfn(torch.zeros(1, 2, 3), torch.tensor([1]), torch.zeros(1, 4, dtype=torch.long))
