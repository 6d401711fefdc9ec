"""HardSimpleVFE: the mean over each voxel's true points, against a per-voxel float64 reference."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.lidar import HardSimpleVFE
from nsmae.registry import MODELS


def test_mean_over_the_true_count_ignores_padding():
    gen = torch.Generator().manual_seed(0)
    voxels = torch.randn(6, 5, 5, dtype=torch.float64, generator=gen)
    num_points = torch.tensor([1, 5, 3, 2, 4, 1])
    for v, n in enumerate(num_points.tolist()):
        voxels[v, n:] = 1e6  # whatever a voxeliser leaves in the padding must not matter
    out = MODELS.build(dict(type="HardSimpleVFE", num_features=4))(voxels, num_points)
    assert out.shape == (6, 4)
    for v, n in enumerate(num_points.tolist()):
        expected = [sum(voxels[v, i, f].item() for i in range(n)) / n for f in range(4)]
        assert out[v].tolist() == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_hand_worked_voxel():
    voxels = torch.tensor([[[1.0, 2.0, 3.0, 0.5], [3.0, 4.0, 5.0, 1.5], [0.0, 0.0, 0.0, 0.0]]])
    out = HardSimpleVFE(num_features=4)(voxels, torch.tensor([2]))
    assert out.tolist() == [[2.0, 3.0, 4.0, 1.0]]  # not divided by K = 3


def test_errors():
    vfe = HardSimpleVFE(num_features=4)
    with pytest.raises(DataError, match=r"F >= num_features=4, got \(2, 3, 3\)"):
        vfe(torch.zeros(2, 3, 3), torch.ones(2, dtype=torch.long))
    # contract checks on what the voxelizer hands over: ValueError, not a user-data error
    with pytest.raises(ValueError, match=r"every voxel needs 1..K=3 points, got num_points in \[0, 1\]") as err:
        vfe(torch.zeros(2, 3, 4), torch.tensor([0, 1]))
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"num_points must be \(V,\) = \(2,\)") as err:
        vfe(torch.zeros(2, 3, 4), torch.ones(3, dtype=torch.long))
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ConfigError, match="num_features must be >= 1"):
        HardSimpleVFE(num_features=0)
