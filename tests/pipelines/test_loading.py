"""Loading steps: points with sweeps, images, map masks, and their bad-input errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nsmae.errors import ConfigError, DataError
from nsmae.pipelines import LoadMapMasks, LoadMultiViewImages, LoadPoints, MakeDepthTargets, Voxelize
from nsmae.structures import MAP_LAYERS, Geometry


def _rz(yaw, t):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, t[0]], [s, c, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]], [0.0, 0.0, 0.0, 1.0]])


def _points_results(tmp_path, key, sweeps=()):
    (tmp_path / "key.bin").write_bytes(key.astype("<f4").tobytes())
    sw = []
    for j, (pts, t, stamp) in enumerate(sweeps):
        p = tmp_path / f"sweep{j}.bin"
        p.write_bytes(pts.astype("<f4").tobytes())
        sw.append({"path": str(p), "timestamp": stamp, "sensor2lidar": t})
    return {"sample_idx": 7, "sample_token": "tok7", "timestamp": 10.0, "lidar_path": str(tmp_path / "key.bin"),
            "num_features": key.shape[1], "point_features": ["x", "y", "z", "intensity", "ring"],
            "intensity_range": (0.0, 255.0), "sweeps": sw}


def test_points_with_sweeps_and_time_lag(tmp_path):
    rng = np.random.default_rng(0)
    key = rng.uniform(-10, 10, (50, 5)).astype(np.float32)
    s1, s2 = rng.uniform(-10, 10, (20, 5)).astype(np.float32), rng.uniform(-10, 10, (30, 5)).astype(np.float32)
    for cloud in (key, s1, s2):  # intensity within the declared intensity_range (0, 255)
        cloud[:, 3] = rng.uniform(0, 255, len(cloud))
    t1, t2 = _rz(0.1, (1.0, 0.5, 0.0)), _rz(-0.2, (2.0, -0.5, 0.1))
    res = _points_results(tmp_path, key, [(s1, t1, 9.95), (s2, t2, 9.9)])
    out = LoadPoints(use_dims=[0, 1, 2, 3], max_sweeps=1, time_lag=True)(dict(res))
    pts = out["points"]
    assert pts.shape == (70, 5) and pts.dtype == np.float32
    assert out["point_features"] == ["x", "y", "z", "intensity", "time_lag"] and out["time_lag_dim"] == 4
    np.testing.assert_array_equal(pts[:50, :4], key[:, :4])
    ref = s1[:, :3].astype(np.float64) @ t1[:3, :3].T + t1[:3, 3]  # sweep -> keyframe lidar frame
    np.testing.assert_allclose(pts[50:, :3], ref, atol=1e-5)
    np.testing.assert_array_equal(pts[50:, 3], s1[:, 3])
    np.testing.assert_allclose(pts[:50, 4], 0.0)
    np.testing.assert_allclose(pts[50:, 4], 0.05, atol=1e-6)
    assert out["num_points_per_cloud"].tolist() == [50, 20]
    every = LoadPoints(use_dims=3, time_lag=False, normalize_intensity=False)(dict(res))
    assert every["points"].shape == (100, 3) and every["time_lag_dim"] is None
    norm = LoadPoints(use_dims=4, max_sweeps=0, normalize_intensity=True, time_lag=False)(dict(res))
    np.testing.assert_allclose(norm["points"][:, 3], key[:, 3] / 255.0, rtol=1e-6)


def test_nonfinite_points_are_dropped_and_counted(tmp_path):
    key = np.arange(40, dtype=np.float32).reshape(8, 5)
    key[1, 0] = np.nan
    key[4, 2] = np.inf
    key[6, 4] = -np.inf  # in a column that is not used: the row is kept
    out = LoadPoints(use_dims=4)(_points_results(tmp_path, key))
    assert out["num_nonfinite_points"] == 2
    assert np.isfinite(out["points"]).all() and out["points"].shape == (6, 5)
    np.testing.assert_array_equal(out["points"][:, 0], key[[0, 2, 3, 5, 6, 7], 0])


def test_wrong_point_dimensions(tmp_path):
    res = _points_results(tmp_path, np.zeros((3, 4), np.float32))  # 48 bytes
    res["num_features"] = 5
    with pytest.raises(DataError, match=r"sample 'tok7' .*key\.bin has 48 bytes, not a multiple of "
                                        r"num_features \* 4 = 20"):
        LoadPoints()(res)
    res = _points_results(tmp_path, np.zeros((3, 4), np.float32))
    with pytest.raises(DataError, match=r"use_dims \[0, 1, 2, 3, 4\] needs column 4, but the point files have 4"):
        LoadPoints(use_dims=5)(res)
    with pytest.raises(ConfigError, match="must start with the x, y, z columns"):
        LoadPoints(use_dims=[1, 0, 2])


def test_missing_point_files_name_sample_and_path(tmp_path):
    res = _points_results(tmp_path, np.zeros((3, 5), np.float32))
    res["lidar_path"] = str(tmp_path / "gone.bin")
    with pytest.raises(DataError, match=r"sample 'tok7' \(sample_idx 7\): lidar point file .*gone\.bin does not exist"):
        LoadPoints()(res)
    res = _points_results(tmp_path, np.zeros((3, 5), np.float32), [(np.zeros((2, 5)), np.eye(4), 9.9)])
    res["sweeps"][0]["path"] = str(tmp_path / "sweep_gone.bin")
    with pytest.raises(DataError, match=r"sample 'tok7' .*sweep point file .*sweep_gone\.bin does not exist"):
        LoadPoints()(res)


def test_empty_cloud_gives_empty_outputs(tmp_path):
    # An empty FILE is an error (tests/pipelines/test_bad_points.py); a cloud emptied by remove_close is not.
    res = _points_results(tmp_path, np.full((3, 5), 0.5, np.float32))
    res.update(img_shape=np.array([[32, 64]]), lidar2img=np.eye(4)[None].astype(np.float32))
    out = LoadPoints(use_dims=4, remove_close=2.0)(res)
    assert out["points"].shape == (0, 5) and out["num_nonfinite_points"] == 0
    geometry = Geometry([-10, -10, -3, 10, 10, 3], [1, 1, 1])
    out = MakeDepthTargets(downsample=4, geometry=geometry)(out)
    assert out["depth_per_target"].shape == (1, 8, 16) and not out["depth_per_valid"].any()
    assert out["depth_bev_target"].shape == (20, 20) and not out["depth_bev_valid"].any()
    out = Voxelize(geometry, 4)(out)
    assert out["voxels"].shape == (0, 4, 5) and out["voxel_coords"].shape == (0, 3)


def _image_results(tmp_path, colours):
    paths = []
    for i, bgr in enumerate(colours):
        img = np.zeros((6, 10, 3), np.uint8)
        img[:] = bgr
        img[0, 0] = (0, 0, 255)  # a pure red pixel in BGR
        p = tmp_path / f"cam{i}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    return {"sample_idx": 3, "sample_token": "tok3", "cam_names": [f"CAM_{i}" for i in range(len(colours))],
            "img_paths": paths, "img_sizes": np.array([[6, 10]] * len(colours))}


def test_images_rgb_float(tmp_path):
    res = _image_results(tmp_path, [(255, 0, 0), (0, 128, 0)])  # BGR blue, BGR green
    out = LoadMultiViewImages()(res)
    img = out["img"]
    assert img.shape == (2, 6, 10, 3) and img.dtype == np.float32 and 0.0 <= img.min() and img.max() <= 1.0
    np.testing.assert_allclose(img[0, 1, 1], [0.0, 0.0, 1.0])  # blue in RGB order
    np.testing.assert_allclose(img[1, 1, 1], [0.0, 128 / 255, 0.0])
    np.testing.assert_allclose(img[0, 0, 0], [1.0, 0.0, 0.0])  # the red pixel is red
    assert out["img_shape"].tolist() == [[6, 10], [6, 10]]
    raw = LoadMultiViewImages(to_float32=False)(_image_results(tmp_path, [(1, 2, 3)]))
    assert raw["img"].dtype == np.uint8 and raw["img"][0, 1, 1].tolist() == [3, 2, 1]


def test_missing_or_wrong_size_image(tmp_path):
    res = _image_results(tmp_path, [(0, 0, 0), (0, 0, 0)])
    res["img_paths"][1] = str(tmp_path / "nowhere.jpg")
    with pytest.raises(DataError, match=r"sample 'tok3' \(sample_idx 3\): camera CAM_1: image file .*nowhere\.jpg "
                                        r"does not exist"):
        LoadMultiViewImages()(res)
    res = _image_results(tmp_path, [(0, 0, 0)])
    (tmp_path / "junk.png").write_bytes(b"not an image")
    res["img_paths"][0] = str(tmp_path / "junk.png")
    with pytest.raises(DataError, match=r"camera CAM_0: image file .*junk\.png cannot be decoded"):
        LoadMultiViewImages()(res)
    res = _image_results(tmp_path, [(0, 0, 0)])
    res["img_sizes"] = np.array([[12, 10]])
    with pytest.raises(DataError, match=r"is 10x6 \(W x H\) but the info says 10x12"):
        LoadMultiViewImages()(res)


def _map_results(tmp_path, masks, rng=(-4.0, -4.0, 4.0, 4.0), res_m=1.0):
    np.savez_compressed(tmp_path / "map.npz", masks=masks)
    return {"sample_idx": 1, "sample_token": "tok1", "map_path": str(tmp_path / "map.npz"), "map_range": rng,
            "map_resolution": res_m, "map_layers": list(MAP_LAYERS), "lidar_aug_matrix": np.eye(4, dtype=np.float32)}


def test_map_masks(tmp_path):
    masks = np.zeros((6, 8, 8), np.uint8)
    masks[0, 2, 5] = 1  # cell centre x = -4 + 5.5 = 1.5, y = -4 + 2.5 = -1.5
    masks[3, :, 0] = 1
    with pytest.raises(ConfigError, match=r"LoadMapMasks \(set geometry=None in the step to keep the file's grid\)"):
        LoadMapMasks()  # nothing handed down and nothing set
    out = LoadMapMasks(geometry=None)(_map_results(tmp_path, masks))
    np.testing.assert_array_equal(out["gt_masks_bev"], masks)
    assert out["map_bev_range"].tolist() == [-4.0, -4.0, 4.0, 4.0]
    # onto a finer grid (the geometry's map grid), two layers in another order
    geometry = Geometry([-10, -10, -3, 10, 10, 3], [1, 1, 1], map_range=[-2.0, -2.0, 2.0, 2.0], map_resolution=0.5)
    out = LoadMapMasks(geometry=geometry, layers=["stop_line", "drivable_area"])(_map_results(tmp_path, masks))
    assert out["map_bev_range"].tolist() == [-2.0, -2.0, 2.0, 2.0] and out["map_resolution"] == 0.5
    g = out["gt_masks_bev"]
    assert g.shape == (2, 8, 8)
    assert g[1].sum() == 4 and g[1, 0:2, 6:8].all()  # the cell [1, 2) x [-2, -1) = rows 0-1, columns 6-7
    assert not g[0].any()  # x = -4..-3 is outside the new grid
    # absent map: the target is absent, not an empty mask
    assert "gt_masks_bev" not in LoadMapMasks(geometry=None)({"sample_idx": 0, "sample_token": "t"})


def test_map_errors(tmp_path):
    with pytest.raises(DataError, match=r"sample 'tok1' .*holds masks of shape \(6, 8, 7\), expected \(6, 8, 8\)"):
        LoadMapMasks(geometry=None)(_map_results(tmp_path, np.zeros((6, 8, 7), np.uint8)))
    np.savez(tmp_path / "obj.npz", masks=np.array([{"a": 1}], dtype=object))
    res = _map_results(tmp_path, np.zeros((6, 8, 8), np.uint8))
    res["map_path"] = str(tmp_path / "obj.npz")
    with pytest.raises(DataError, match=r"obj\.npz cannot be read: .*allow_pickle"):
        LoadMapMasks(geometry=None)(res)
    res["map_path"] = str(tmp_path / "absent.npz")
    with pytest.raises(DataError, match=r"map file .*absent\.npz does not exist"):
        LoadMapMasks(geometry=None)(res)
    with pytest.raises(ConfigError, match=r"map_range along y at map_resolution 0.5: \[-1, 1.2\) is 4.4 cells of 0.5, "
                                          r"not a whole number; use a max of 1 or 1.5"):
        LoadMapMasks(geometry=dict(point_cloud_range=[-10, -10, -3, 10, 10, 3], voxel_size=[1, 1, 1],
                                   map_range=[-1, -1, 1, 1.2]))
