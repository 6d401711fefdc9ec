"""Real data: the nuScenes keyframe of mmdetection3d's demo, converted to our info format in tmp_path
(:func:`~nsmae.datasets.converters.nuscenes.convert_mmdet3d_info_json`), loaded and projected. Our lidar frame
is x forward, y left: the converter rotates boxes and calibration, LoadPoints the points (the info's
``lidar.sensor2lidar``). Independent checks use the calibration straight from the source JSON (raw LIDAR_TOP
frame), after undoing that rotation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nsmae.datasets import MultiModalDataset, write_infos
from nsmae.datasets.converters.nuscenes import convert_mmdet3d_info_json
from nsmae.structures import NUSCENES_CAMERAS

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"
SRC = DATA / "n015-2018-07-24-11-22-45+0800.pkl.json"
pytestmark = pytest.mark.skipif(not SRC.is_file(), reason="shared nuScenes demo sample not present")
R_TOP = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # p_ours = R_TOP @ p_LIDAR_TOP


@pytest.fixture(scope="module")
def item(tmp_path_factory):
    info = tmp_path_factory.mktemp("nusc") / "infos_val.json"
    write_infos(info, convert_mmdet3d_info_json(SRC))
    pipeline = [dict(type="LoadPoints", use_dims=5, time_lag=False), dict(type="LoadMultiViewImages"),
                dict(type="MakeDepthTargets", downsample=1, min_depth=1.0, geometry=None)]
    ds = MultiModalDataset(DATA, info, pipeline=pipeline, test_mode=True)
    coarse_targets = dict(type="MakeDepthTargets", downsample=8, min_depth=1.0, geometry=None)
    coarse = MultiModalDataset(DATA, info, pipeline=pipeline[:2] + [coarse_targets], test_mode=True)
    return ds[0], coarse[0]


def test_points_and_images_load(item):
    r, _ = item
    assert r["points"].shape == (34688, 5) and r["num_nonfinite_points"] == 0
    assert r["img"].shape == (6, 900, 1600, 3) and r["img"].dtype == np.float32
    assert set(np.unique(r["points"][:, 4]).astype(int)) == set(range(32))  # 32 rings
    assert r["gt_bboxes_3d"].shape == (68, 9)  # 69 boxes, one of an ignored class
    # the points come in our frame (x forward, y left): the raw LIDAR_TOP file rotated by lidar.sensor2lidar
    raw = np.fromfile(DATA / json.loads(SRC.read_text())["data_list"][0]["lidar_points"]["lidar_path"], "<f4")
    raw = raw.reshape(-1, 5)
    assert np.allclose(r["points"][:, :3], raw[:, :3] @ R_TOP.T, atol=1e-5)
    assert np.array_equal(r["points"][:, 3:], raw[:, 3:])


def test_lidar_projects_into_every_camera_at_plausible_depths(item):
    r, coarse = item
    src = json.loads(SRC.read_text())["data_list"][0]["images"]
    pts = r["points"][:, :3].astype(np.float64) @ R_TOP  # back to the raw LIDAR_TOP frame: R_TOP^T p
    for n, name in enumerate(NUSCENES_CAMERAS):
        l2c, k = np.array(src[name]["lidar2cam"]), np.array(src[name]["cam2img"])
        cam = pts @ l2c[:3, :3].T + l2c[:3, 3]
        z = cam[:, 2]
        uv = (cam @ k.T)[:, :2] / z[:, None]
        inside = (z > 1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 1599.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 899.5)
        valid = r["depth_per_valid"][n]
        d = r["depth_per_target"][n][valid]
        # at full resolution nearly every projected point has a pixel of its own
        assert 0.97 * inside.sum() <= valid.sum() <= inside.sum(), name
        assert d.min() > 1.0 and d.max() < 110.0 and np.percentile(d, 95) < 80.0, name
        # the target at each point's pixel is that point's depth or a nearer one
        ui, vi = np.floor(uv[inside] + 0.5).astype(int).T
        assert (r["depth_per_target"][n][vi, ui] <= z[inside] + 1e-3).all()
        frac = coarse["depth_per_valid"][n].mean()  # 8 x 8 px cells
        assert coarse["depth_per_target"].shape[1:] == (113, 200) and 0.05 < frac < 0.5, (name, frac)
    assert r["depth_per_valid"][0].sum() > 2900  # SOURCE.md: 3067 points with depth > 1 m in CAM_FRONT


def test_boxes_hold_their_annotated_points(item):
    r, _ = item
    pts = r["points"][:, :3].astype(np.float64)
    boxes = r["gt_bboxes_3d"].astype(np.float64)
    counts = []
    for b in boxes:  # reference points-in-box, one box at a time
        d = pts - b[:3]
        c, s = np.cos(-b[6]), np.sin(-b[6])
        lx, ly = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
        counts.append(int(((np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2) & (np.abs(d[:, 2]) <= b[5] / 2)).sum()))
    ann = r["gt_num_lidar_pts"]
    # the devkit counted on the same sweep: geometric centre and ccw yaw reproduce its counts closely
    assert np.abs(np.array(counts) - ann).sum() <= 0.05 * ann.sum()
