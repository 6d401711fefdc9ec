"""Hard voxelisation against an independent float64 dictionary reference (one point at a time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.errors import ConfigError, NsmaeError
from nsmae.ops.voxelize import voxel_grid_shape, voxel_mean, voxelize


def reference_voxelize(points: np.ndarray, voxel_size, pc_range, k: int, max_voxels=None):
    """mmdetection3d's hard voxelisation, written out: points in order, a dict keyed by voxel index."""
    lo = np.asarray(pc_range[:3], dtype=np.float64)
    vs = np.asarray(voxel_size, dtype=np.float64)
    grid = [round((pc_range[i + 3] - pc_range[i]) / voxel_size[i]) for i in range(3)]
    table: dict[tuple[int, int, int], list[int]] = {}  # insertion order = first-point order
    for i, p in enumerate(points.astype(np.float64)):
        c = [math.floor((p[a] - lo[a]) / vs[a]) for a in range(3)]
        if not all(0 <= c[a] < grid[a] for a in range(3)):
            continue
        key = (c[2], c[1], c[0])
        if key not in table:
            if max_voxels is not None and len(table) >= max_voxels:
                continue
            table[key] = []
        if len(table[key]) < k:
            table[key].append(i)
    v = len(table)
    voxels = np.zeros((v, k, points.shape[1]), dtype=points.dtype)
    coords = np.zeros((v, 3), dtype=np.int64)
    num = np.zeros(v, dtype=np.int64)
    for j, (key, idx) in enumerate(table.items()):
        voxels[j, : len(idx)] = points[idx]
        coords[j] = key
        num[j] = len(idx)
    return voxels, coords, num


def _cloud(n=600, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.uniform([-4.5, -4.5, -1.5], [4.5, 4.5, 1.5], (n, 3)), rng.uniform(0, 1, (n, 2))], 1)
    # clusters so that many voxels hold more than K points
    pts[: n // 3, :3] = rng.normal(0, 0.15, (n // 3, 3)) + np.array([1.0, -0.5, 0.2])
    return pts.astype(np.float32)


@pytest.mark.parametrize("max_voxels", [None, 40])
@pytest.mark.parametrize("k", [1, 5])
def test_matches_dict_reference(k, max_voxels):
    pts = _cloud()
    vs, rng = [0.5, 0.5, 0.4], [-4.0, -4.0, -1.2, 4.0, 4.0, 1.2]  # part of the cloud lies outside
    voxels, coords, num = voxelize(torch.from_numpy(pts), vs, rng, k, max_voxels)
    rv, rc, rn = reference_voxelize(pts, vs, rng, k, max_voxels)
    assert voxels.shape == rv.shape and voxels.dtype == torch.float32
    np.testing.assert_array_equal(coords.numpy(), rc)
    np.testing.assert_array_equal(num.numpy(), rn)
    np.testing.assert_array_equal(voxels.numpy(), rv)
    assert (rn == k).any() and (k == 1 or (rn < k).any())  # full and partial voxels were exercised
    mean = voxel_mean(voxels, num).double().numpy()
    ref_mean = rv.astype(np.float64).sum(1) / rn[:, None]
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-6, atol=1e-6)


def test_boundaries_and_out_of_range():
    rng = [0.0, 0.0, 0.0, 2.0, 2.0, 1.0]
    pts = torch.tensor([
        [0.0, 0.0, 0.0],  # on the min corner: inside, voxel (0, 0, 0)
        [2.0, 0.5, 0.5],  # x on the max face: outside
        [1.999, 1.999, 0.999],  # last voxel
        [-1e-4, 0.5, 0.5],  # just below x_min: outside
        [1.0, 1.0, 0.5],  # on an inner boundary: the upper cell
    ])
    voxels, coords, num = voxelize(pts, [1.0, 1.0, 1.0], rng, 3)
    assert coords.tolist() == [[0, 0, 0], [0, 1, 1]]
    assert num.tolist() == [1, 2]  # (1.999, ...) and (1.0, 1.0, 0.5) share voxel (0, 1, 1)
    assert torch.equal(voxels[1, :2], pts[[2, 4]]) and torch.equal(voxels[0, 0], pts[0])
    assert (voxels[0, 1:] == 0).all() and (voxels[1, 2:] == 0).all()  # zero padding


def test_int64_key_for_large_grids():
    pts = _cloud(300, seed=1) * 100  # spread over +-450 m
    vs, rng = [0.25, 0.25, 0.1], [-500.0, -500.0, -200.0, 500.0, 500.0, 200.0]
    nz, ny, nx = voxel_grid_shape(rng, vs)
    assert nz * ny * nx > 2**31  # the int32 key would overflow
    voxels, coords, num = voxelize(torch.from_numpy(pts), vs, rng, 4)
    rv, rc, rn = reference_voxelize(pts, vs, rng, 4)
    np.testing.assert_array_equal(coords.numpy(), rc)
    np.testing.assert_array_equal(voxels.numpy(), rv)


def test_empty_and_all_outside():
    for pts in (torch.zeros((0, 4)), torch.full((5, 4), 100.0)):
        voxels, coords, num = voxelize(pts, [1, 1, 1], [0, 0, 0, 2, 2, 2], 3)
        assert voxels.shape == (0, 3, 4) and coords.shape == (0, 3) and num.shape == (0,)


def test_float64_points_and_determinism():
    pts = torch.from_numpy(_cloud(200, seed=3).astype(np.float64))
    a = voxelize(pts, [0.5, 0.5, 0.5], [-5, -5, -2, 5, 5, 2], 4)
    b = voxelize(pts, [0.5, 0.5, 0.5], [-5, -5, -2, 5, 5, 2], 4)
    assert a[0].dtype == torch.float64
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"\(P, F >= 3\)") as err:
        voxelize(torch.zeros(5, 2), [1, 1, 1], [0, 0, 0, 1, 1, 1], 2)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(TypeError, match="float tensor"):
        voxelize(torch.zeros(5, 3, dtype=torch.long), [1, 1, 1], [0, 0, 0, 1, 1, 1], 2)
    with pytest.raises(ConfigError, match="min < max"):
        voxelize(torch.zeros(5, 3), [1, 1, 1], [0, 0, 0, -1, 1, 1], 2)
    with pytest.raises(ConfigError, match=r"along y .* 2.5 cells of 0.4, not a whole number; use a max of 0.8 or 1.2"):
        voxelize(torch.zeros(5, 3), [1, 0.4, 1], [0, 0, 0, 1, 1, 1], 2)  # no longer rounded to 2 or 3 rows
    with pytest.raises(ConfigError, match="max_points_per_voxel"):
        voxelize(torch.zeros(5, 3), [1, 1, 1], [0, 0, 0, 1, 1, 1], 0)


def _sweep(n=4000, seed=0):
    """A lidar-like sweep: dense near the sensor (many voxels with several points), sparse far away."""
    rng = np.random.default_rng(seed)
    r = np.minimum(rng.exponential(3.0, n) + 0.3, 12.0)
    az = rng.uniform(-np.pi, np.pi, n)
    pts = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1.5, 1.5, n), rng.uniform(0, 1, n)], axis=1)
    return pts.astype(np.float32)


@pytest.mark.parametrize("max_voxels", [None, 700])
def test_lidar_like_sweep_matches_dict_reference(max_voxels):
    pts = _sweep()
    vs, rng = [0.2, 0.2, 0.5], [-8.0, -8.0, -1.0, 8.0, 8.0, 1.0]  # part of the sweep lies outside
    voxels, coords, num = voxelize(torch.from_numpy(pts), vs, rng, 3, max_voxels)
    rv, rc, rn = reference_voxelize(pts, vs, rng, 3, max_voxels)
    assert (rn == 1).any() and (rn == 3).any() and (max_voxels is None or len(rn) == max_voxels)
    np.testing.assert_array_equal(coords.numpy(), rc)
    np.testing.assert_array_equal(num.numpy(), rn)
    np.testing.assert_array_equal(voxels.numpy(), rv)


def test_nan_inf_and_far_points_are_dropped():
    pts = _cloud(300, seed=4)
    bad = np.array([[np.nan, 0.1, 0.1, 0, 0], [0.1, np.inf, 0.1, 0, 0], [-np.inf, 0.1, 0.1, 0, 0],
                    [1e30, 0.1, 0.1, 0, 0], [0.1, 0.1, -1e30, 0, 0], [0.1, np.nan, np.nan, 0, 0]], dtype=np.float32)
    mixed = np.concatenate([pts[:100], bad[:3], pts[100:], bad[3:]])  # interleaved with good points
    vs, rng = [0.5, 0.5, 0.4], [-4.0, -4.0, -1.2, 4.0, 4.0, 1.2]
    voxels, coords, num = voxelize(torch.from_numpy(mixed), vs, rng, 4, 50)
    rv, rc, rn = reference_voxelize(pts, vs, rng, 4, 50)  # the same cloud without the bad points
    np.testing.assert_array_equal(coords.numpy(), rc)
    np.testing.assert_array_equal(num.numpy(), rn)
    np.testing.assert_array_equal(voxels.numpy(), rv)
