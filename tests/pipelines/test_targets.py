"""Depth targets against a per-point float64 reference, hand-worked BEV depths, and no aliasing of the points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsmae.errors import ConfigError, DataError
from nsmae.pipelines import MakeDepthTargets, project_to_images
from nsmae.structures import Geometry

K4 = np.array([[50.0, 0, 31.5, 0], [0, 50.0, 23.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
BASE = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1.0]])  # cam2lidar


def _results(points, img_aug=None, lidar_aug=None, shape=(48, 64)):
    l2i = K4 @ np.linalg.inv(BASE)
    return {"points": points, "img_shape": np.array([shape]), "lidar2img": l2i[None].astype(np.float32),
            "img_aug_matrix": (np.eye(4) if img_aug is None else img_aug)[None].astype(np.float32),
            "lidar_aug_matrix": (np.eye(4) if lidar_aug is None else lidar_aug).astype(np.float32),
            "time_lag_dim": 4}


def reference_depth(points, res, k, min_depth):
    """One point at a time: project in float64, keep the nearest per target cell (a dict)."""
    l2i = res["lidar2img"][0].astype(np.float64)
    a = res["img_aug_matrix"][0].astype(np.float64)
    m_inv = np.linalg.inv(res["lidar_aug_matrix"].astype(np.float64))
    h, w = res["img_shape"][0]
    best: dict[tuple[int, int], float] = {}
    for p in points[:, :3].astype(np.float64):
        q = m_inv @ np.append(p, 1.0)
        c = l2i @ q
        d = c[2]
        if d <= min_depth:
            continue
        pix = a @ np.array([c[0] / d, c[1] / d, d, 1.0])
        u, v = pix[0], pix[1]
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            continue
        cell = (math.floor((v + 0.5) / k), math.floor((u + 0.5) / k))
        best[cell] = min(best.get(cell, np.inf), d)
    out = np.zeros((math.ceil(h / k), math.ceil(w / k)))
    for (r, c), d in best.items():
        out[r, c] = d
    return out


@pytest.mark.parametrize("k", [1, 4, 5])
def test_perspective_depth_matches_reference(k):
    rng = np.random.default_rng(k)
    pts = np.concatenate([rng.uniform([-3, -8, -4], [30, 8, 4], (3000, 3)), np.zeros((3000, 2))], 1).astype(np.float32)
    a = np.eye(4)
    a[:2, :2] = [[0.9, 0.1], [-0.1, 0.9]]  # an image augmentation with rotation and scale
    a[:2, 3] = [3.0, -2.0]
    c, s = math.cos(0.3), math.sin(0.3)
    m = np.array([[c, -s, 0, 1.0], [s, c, 0, -0.5], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    res = _results(pts, a, m)
    out = MakeDepthTargets(downsample=k, min_depth=0.1, geometry=None)(res)
    ref = reference_depth(pts, res, k, 0.1)
    assert out["depth_per_target"].shape == (1, *ref.shape) and out["depth_per_target"].dtype == np.float32
    np.testing.assert_allclose(out["depth_per_target"][0], ref, rtol=1e-5)
    np.testing.assert_array_equal(out["depth_per_valid"][0], ref > 0)
    assert (ref > 0).sum() > 50


def test_nearest_point_wins_and_limits():
    # points on the optical axis: pixel (31.5, 23.5) -> cell (floor(24 / 4), floor(32 / 4)) = (6, 8) at k = 4
    pts = np.array([[12.0, 0, 0], [7.0, 0, 0], [30.0, 0, 0], [0.05, 0, 0], [-5.0, 0, 0]], np.float32)
    pts = np.concatenate([pts, np.zeros((5, 2), np.float32)], 1)
    out = MakeDepthTargets(downsample=4, geometry=None)(_results(pts))
    assert out["depth_per_valid"].sum() == 1 and out["depth_per_target"][0, 6, 8] == pytest.approx(7.0)
    far = MakeDepthTargets(downsample=4, min_depth=8.0, max_depth=20.0, geometry=None)(_results(pts))
    assert far["depth_per_target"][0, 6, 8] == pytest.approx(12.0)


def test_bev_depth_hand_worked():
    # grid x, y in [0, 4) at 1 m, z in [-2, 2) at 0.5 m (8 layers); z_max = 2
    pts = np.array([
        [0.5, 0.5, 1.9, 0, 0],  # top layer (k_top = 0): depth 0
        [0.5, 0.5, -1.0, 0, 0],  # lower in the same column: ignored
        [2.5, 1.5, 0.1, 0, 0],  # layer index 4 from the bottom -> k_top = 3: depth 1.5
        [3.5, 3.5, -2.0, 0, 0],  # the bottom layer: depth 3.5
        [3.5, 0.5, 2.0, 0, 0],  # z == z_max: outside the range
    ], np.float32)
    grid = Geometry([0, 0, -2, 4, 4, 2], [1, 1, 0.5])
    m = MakeDepthTargets(geometry=grid)
    out = m({"points": pts})
    t, v = out["depth_bev_target"], out["depth_bev_valid"]
    assert t.shape == (4, 4) and "depth_per_target" not in out  # no cameras, no perspective target
    expected = np.zeros((4, 4), np.float32)
    expected[0, 0], expected[1, 2], expected[3, 3] = 0.0, 1.5, 3.5  # rows along y, columns along x
    np.testing.assert_allclose(t, expected)
    np.testing.assert_array_equal(v, np.isin(np.arange(16).reshape(4, 4), [0, 6, 15]))
    pooled = MakeDepthTargets(geometry=grid, bev_downsample=2)({"points": pts})
    np.testing.assert_allclose(pooled["depth_bev_target"], [[0.0, 1.5], [0.0, 3.5]])
    np.testing.assert_array_equal(pooled["depth_bev_valid"], [[True, True], [False, True]])


def test_targets_never_alias_the_points():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([1, -5, -2], [20, 5, 2], (500, 3)), np.zeros((500, 2))], 1).astype(np.float32)
    geometry = dict(point_cloud_range=[0, -5, -2, 20, 5, 2], voxel_size=[0.5, 0.5, 0.5])
    out = MakeDepthTargets(downsample=2, geometry=geometry)(_results(pts))
    per, bev = out["depth_per_target"].copy(), out["depth_bev_target"].copy()
    for key in ("depth_per_target", "depth_per_valid", "depth_bev_target", "depth_bev_valid"):
        assert not np.shares_memory(out[key], out["points"]), key
    out["points"][:450] = 0.0  # what a masker may do to the model's inputs
    np.testing.assert_array_equal(out["depth_per_target"], per)
    np.testing.assert_array_equal(out["depth_bev_target"], bev)


def test_keyframe_only():
    pts = np.array([[10.0, 0, 0, 0, 0.0], [5.0, 0, 0, 0, 0.05]], np.float32)  # the sweep point is nearer
    assert MakeDepthTargets(geometry=None)(_results(pts))["depth_per_target"].max() == pytest.approx(5.0)
    keyframe = MakeDepthTargets(keyframe_only=True, geometry=None)(_results(pts))
    assert keyframe["depth_per_target"].max() == pytest.approx(10.0)


def test_project_to_images_and_config_errors():
    uvd = project_to_images(np.array([[10.0, 1.0, -0.5]]), (K4 @ np.linalg.inv(BASE))[None])
    np.testing.assert_allclose(uvd[0, 0], [31.5 - 50 * 0.1, 23.5 + 50 * 0.05, 10.0])
    with pytest.raises(ConfigError, match="downsample and bev_downsample must be >= 1"):
        MakeDepthTargets(downsample=0, geometry=None)
    with pytest.raises(ConfigError, match=r"MakeDepthTargets \(set geometry=None in the step for perspective targets "
                                          r"only\) needs a geometry"):
        MakeDepthTargets()  # nothing handed down, nothing set: never a silently missing BEV target
    with pytest.raises(ConfigError, match=r"MakeDepthTargets.*: geometry takes .* missing \['point_cloud_range'\]"):
        MakeDepthTargets(geometry=dict(voxel_size=[1, 1, 1]))
    with pytest.raises(ConfigError, match="a BEV stride of 3 voxels does not divide the 4 x 4"):
        MakeDepthTargets(geometry=Geometry([0, 0, -2, 4, 4, 2], [1, 1, 0.5]), bev_downsample=3)
    with pytest.raises(ConfigError, match=r"along x .* \[0, 4\) is 2.66667 cells of 1.5, not a whole number"):
        MakeDepthTargets(geometry=dict(point_cloud_range=[0, 0, -2, 4, 4, 2], voxel_size=[1.5, 1, 0.5]))


def reference_intensity(points, res, k, min_depth, lo=0.0, hi=1.0):
    """One point at a time, in float64: the intensity of the nearest point of each target cell."""
    l2i = res["lidar2img"][0].astype(np.float64)
    h, w = res["img_shape"][0]
    best: dict[tuple[int, int], tuple[float, float]] = {}
    for p in points.astype(np.float64):
        c = l2i @ np.append(p[:3], 1.0)
        d = c[2]
        if d <= min_depth:
            continue
        u, v = c[0] / d, c[1] / d
        if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            continue
        cell = (math.floor((v + 0.5) / k), math.floor((u + 0.5) / k))
        if d < best.get(cell, (np.inf, 0.0))[0]:
            best[cell] = (d, (p[3] - lo) / (hi - lo))
    out = np.zeros((math.ceil(h / k), math.ceil(w / k)))
    for (r, c), (_, i) in best.items():
        out[r, c] = i
    return out


def test_intensity_targets_follow_the_depth_targets_point():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform([-3, -8, -4], [30, 8, 4], (2000, 3)), rng.uniform(0, 255, (2000, 1)),
                          np.zeros((2000, 1))], 1).astype(np.float32)
    res = _results(pts)
    res.update(point_features=["x", "y", "z", "intensity", "time_lag"], intensity_range=[0.0, 255.0])
    geometry = Geometry([0.0, -8.0, -4.0, 32.0, 8.0, 4.0], [1.0, 1.0, 0.5])
    out = MakeDepthTargets(downsample=4, min_depth=0.1, geometry=geometry, intensity=True)(res)
    ref = reference_intensity(pts, res, 4, 0.1, 0.0, 255.0)
    np.testing.assert_allclose(out["intensity_per_target"], ref[None], atol=1e-6)
    np.testing.assert_array_equal(out["intensity_per_valid"], out["depth_per_valid"])
    # BEV: the intensity of the highest point of each 1 m column, by a per-column loop in float64.
    want = np.zeros((16, 32))
    top = np.full((16, 32), -np.inf)
    for x, y, z, i, _ in pts.astype(np.float64):
        cx, cy = math.floor(x - 0.0), math.floor(y + 8.0)
        if 0 <= cx < 32 and 0 <= cy < 16 and -4 <= z < 4 and z > top[cy, cx]:
            top[cy, cx], want[cy, cx] = z, i / 255.0
    np.testing.assert_allclose(out["intensity_bev_target"], want, atol=1e-6)
    np.testing.assert_array_equal(out["intensity_bev_valid"], out["depth_bev_valid"])
    assert out["intensity_bev_valid"].sum() > 100
    # Already normalised by LoadPoints: not mapped twice.
    res2 = _results(pts * np.array([1, 1, 1, 1 / 255.0, 1], np.float32))
    res2.update(point_features=["x", "y", "z", "intensity", "time_lag"], intensity_range=[0.0, 255.0],
                intensity_normalized=True)
    out2 = MakeDepthTargets(downsample=4, min_depth=0.1, geometry=None, intensity=True)(res2)
    np.testing.assert_allclose(out2["intensity_per_target"], ref[None], atol=1e-6)


def test_intensity_errors_name_the_problem():
    pts = np.array([[10.0, 0.0, 0.0, 200.0, 0.0]], np.float32)
    res = _results(pts)
    res.update(point_features=["x", "y", "z", "intensity", "time_lag"], intensity_range=[0.0, 1.0])
    with pytest.raises(DataError, match=r"span \[200, 200\].*intensity_range \[0, 1\]"):
        MakeDepthTargets(geometry=None, intensity=True)(res)
    res.update(point_features=["x", "y", "z", "ring", "time_lag"])
    with pytest.raises(DataError, match="no 'intensity' column"):
        MakeDepthTargets(geometry=None, intensity=True)(res)
