"""Voxel maskers (uniform and range-aware) and the depth-point masker: exact counts, order, copies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.errors import ConfigError, NsmaeError
from nsmae.models.maskers import DepthPointMasker, RangeAwareVoxelMasker, VoxelMasker
from nsmae.registry import MODELS
from nsmae.structures import Geometry

PCR = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
VOXEL = [0.075, 0.075, 0.2]
GEOMETRY = Geometry(PCR, VOXEL)


def _voxels(counts=(137, 52, 0, 9), seed=0):
    """Random non-empty voxels for a batch with the given voxel counts per sample."""
    gen = torch.Generator().manual_seed(seed)
    total = sum(counts)
    b = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    b = b[torch.randperm(total, generator=gen)]  # samples interleaved, as after a shuffle
    z = torch.randint(0, 40, (total,), generator=gen)
    y = torch.randint(0, 1440, (total,), generator=gen)
    x = torch.randint(0, 1440, (total,), generator=gen)
    coords = torch.stack([b, z, y, x], 1).int()
    voxels = torch.rand(total, 5, 4, generator=gen)
    num_points = torch.randint(1, 6, (total,), generator=gen).int()
    return voxels, num_points, coords


def test_exact_count_per_sample_and_kept_order():
    voxels, num_points, coords = _voxels()
    before = [t.clone() for t in (voxels, num_points, coords)]
    out = VoxelMasker(ratio=0.9)(voxels, num_points, coords, generator=torch.Generator().manual_seed(0), batch_size=4)
    for t, t0 in zip((voxels, num_points, coords), before):
        assert torch.equal(t, t0)  # inputs untouched
    for b, n in enumerate((137, 52, 0, 9)):
        assert int(out.mask[coords[:, 0] == b].sum()) == round(0.9 * n)
    keep = (~out.mask).nonzero().squeeze(1)  # the kept voxels in input order
    assert torch.equal(out.voxels, voxels[keep]) and torch.equal(out.coords, coords[keep])
    assert torch.equal(out.num_points, num_points[keep])
    assert out.voxels.untyped_storage().data_ptr() != voxels.untyped_storage().data_ptr()


def test_voxel_masks_are_seeded_and_random():
    voxels, num_points, coords = _voxels()
    m = VoxelMasker(ratio=0.5)
    a = m(voxels, num_points, coords, generator=torch.Generator().manual_seed(5)).mask
    b = m(voxels, num_points, coords, generator=torch.Generator().manual_seed(5)).mask
    c = m(voxels, num_points, coords, generator=torch.Generator().manual_seed(6)).mask
    assert torch.equal(a, b) and not torch.equal(a, c)
    # Every voxel is sometimes masked and sometimes kept over repeated draws (a uniform draw, not a fixed subset).
    hits = sum(m(voxels, num_points, coords, generator=torch.Generator().manual_seed(s)).mask.int() for s in range(40))
    assert hits[coords[:, 0] < 2].min() > 0 and hits[coords[:, 0] < 2].max() < 40


def test_batch_size_errors_and_shapes():
    voxels, num_points, coords = _voxels()
    with pytest.raises(ValueError, match="batch index 3 but batch_size=2") as err:
        VoxelMasker(0.9)(voxels, num_points, coords, batch_size=2)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match=r"coords must be \(V, 4\)"):
        VoxelMasker(0.9)(voxels, num_points, coords[:, :3])
    empty = VoxelMasker(0.9)(voxels[:0], num_points[:0], coords[:0])
    assert empty.voxels.shape == (0, 5, 4) and empty.mask.shape == (0,)


def _range_m(coords):
    """Horizontal range of voxel centres, float64 NumPy, independent of the masker."""
    c = coords.numpy().astype(np.float64)
    x = PCR[0] + (c[:, 3] + 0.5) * VOXEL[0]
    y = PCR[1] + (c[:, 2] + 0.5) * VOXEL[1]
    return np.sqrt(x * x + y * y)


def test_range_aware_exact_count_per_bin_and_sample():
    voxels, num_points, coords = _voxels(counts=(900, 400, 250), seed=3)
    masker = RangeAwareVoxelMasker(geometry=GEOMETRY)
    out = masker(voxels, num_points, coords, generator=torch.Generator().manual_seed(1))
    dist = _range_m(coords)
    mask = out.mask.numpy()
    for b in range(3):
        for lo, hi, ratio in ((0, 30, 0.9), (30, 50, 0.7), (50, math.inf, 0.5)):
            sel = (coords[:, 0].numpy() == b) & (dist >= lo) & (dist < hi)
            assert sel.sum() > 5  # the draw covers every bin
            assert mask[sel].sum() == round(ratio * sel.sum()), (b, lo)


def test_range_aware_custom_bins_keep_voxels_outside_every_bin():
    voxels, num_points, coords = _voxels(counts=(500,), seed=4)
    masker = MODELS.build(
        dict(type="RangeAwareVoxelMasker", bins=[(0, 20, 1.0), (40, 60, 0.5)]),
        context={"geometry": dict(point_cloud_range=PCR, voxel_size=VOXEL)},
    )
    out = masker(voxels, num_points, coords)
    dist = _range_m(coords)
    inner, gap, outer = dist < 20, (dist >= 20) & (dist < 40), (dist >= 40) & (dist < 60)
    mask = out.mask.numpy()
    assert mask[inner].all() and not mask[gap].any() and not mask[dist >= 60].any()
    assert mask[outer].sum() == round(0.5 * outer.sum())


def test_range_aware_bin_errors():
    with pytest.raises(ConfigError, match="bins must be sorted and not overlap"):
        RangeAwareVoxelMasker(GEOMETRY, bins=[(0, 30, 0.9), (20, 50, 0.7)])
    with pytest.raises(ConfigError, match=r"bins\[0\] ratio must be a number in \[0, 1\]"):
        RangeAwareVoxelMasker(GEOMETRY, bins=[(0, 30, 1.9)])
    with pytest.raises(ConfigError, match="min_m < max_m"):
        RangeAwareVoxelMasker(GEOMETRY, bins=[(30, 0, 0.5)])
    with pytest.raises(ConfigError, match="geometry.point_cloud_range must be 6 finite numbers"):
        RangeAwareVoxelMasker(dict(point_cloud_range=PCR[:4], voxel_size=VOXEL))
    with pytest.raises(ConfigError, match="RangeAwareVoxelMasker needs a geometry"):
        RangeAwareVoxelMasker()


def _sparse_depth(batch=2, cams=2, height=20, width=30, seed=0):
    gen = torch.Generator().manual_seed(seed)
    depth = torch.zeros(batch, cams, 2, height, width)
    hit = torch.rand(batch, cams, height, width, generator=gen) < 0.3
    depth[:, :, 0][hit] = torch.rand(int(hit.sum()), generator=gen) * 50 + 1
    depth[:, :, 1][hit] = torch.rand(int(hit.sum()), generator=gen)  # e.g. intensity
    return depth, hit


def test_depth_point_masker_exact_count_on_a_copy():
    depth, hit = _sparse_depth()
    before = depth.clone()
    out = DepthPointMasker(ratio=0.9)(depth, generator=torch.Generator().manual_seed(2))
    assert torch.equal(depth, before)  # the input, which a target may alias, is untouched
    assert out.depth.untyped_storage().data_ptr() != depth.untyped_storage().data_ptr()
    n = hit.sum((2, 3))
    assert torch.equal(out.mask.sum((2, 3)), torch.round(n.double() * 0.9).long())
    assert not (out.mask & ~hit).any()  # only real points are masked
    masked_px = out.mask.unsqueeze(2).expand_as(depth)
    assert (out.depth[masked_px] == 0).all()
    assert torch.equal(out.depth[~masked_px], depth[~masked_px])


def test_depth_point_masker_errors():
    with pytest.raises(ValueError, match=r"\(B, N, C, H, W\)"):
        DepthPointMasker(0.9)(torch.zeros(2, 8, 8))
