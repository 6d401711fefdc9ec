"""The nuScenes converter (nsmae.datasets.converters.nuscenes) against hand-worked cases and recorded values.

- a hand-made nuScenes-format release (tables written here, with numbers chosen so every answer can be worked
  out on paper): boxes, velocities as the devkit's ``box_velocity``, sweeps, cameras, splits and map rasters;
- the nuScenes-format Lyft tables of mmdetection3d's fixtures, against the boxes and camera calibration that
  mmdetection3d's info (``lyft_infos_val.pkl.json``, the same sample) records;
- the nuScenes demo keyframe via its mmdet3d info dump: the converted boxes, projected with the converted
  calibration, land on the 2D boxes the info records per camera.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from nsmae.datasets import MultiModalDataset, load_infos, validate_infos, write_infos
from nsmae.datasets.converters import nusc_splits
from nsmae.datasets.converters.nuscenes import (
    MapExpansion,
    annotation_velocities,
    convert_mmdet3d_info_json,
    convert_nuscenes,
    image_size,
    load_tables,
    sensor_frame_rotation,
)
from nsmae.errors import DataError
from nsmae.structures import NUSCENES_CAMERAS, global_boxes_to_lidar, lidar_boxes_to_global, nusc_gt_boxes

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
LYFT = SHARED / "mmdet3d_testdata" / "lyft"
LYFT_ROOT = LYFT / "v1.01-train"
DEMO = SHARED / "mmdet3d_demo_nuscenes_sample"
DEMO_INFO = DEMO / "n015-2018-07-24-11-22-45+0800.pkl.json"
need_lyft = pytest.mark.skipif(not (LYFT_ROOT / "v1.01-train" / "sample.json").is_file(),
                               reason="shared mmdet3d Lyft fixture not present")
need_demo = pytest.mark.skipif(not DEMO_INFO.is_file(), reason="shared nuScenes demo sample not present")

R_TOP = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # p_ours = R_TOP @ p_LIDAR_TOP


# ----------------------------------------------------------------------------- float64 references (independent)
def quat(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), written out here (not the library's)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose(q, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = quat(q), t
    return m


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_quat(r: np.ndarray) -> list[float]:
    """(w, x, y, z) of a proper rotation with w > 0 (all rotations used here are far from a half turn)."""
    w = math.sqrt(max(1.0 + np.trace(r), 0.0)) / 2
    return [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]


# ----------------------------------------------------------------------------- a hand-made release
T0 = 1_500_000_000.0  # seconds
FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera (OpenCV) axes in the ego frame
CAM_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -55.0, "CAM_FRONT_LEFT": 55.0, "CAM_BACK": 180.0,
           "CAM_BACK_LEFT": 110.0, "CAM_BACK_RIGHT": -110.0}
K = [[500.0, 0.0, 400.0], [0.0, 500.0, 225.0], [0.0, 0.0, 1.0]]
LOCATION = "singapore-onenorth"


def _us(t: float) -> int:
    return int(round((T0 + t) * 1e6))


def make_release(root: Path, with_map: bool = True) -> None:
    """A v1.0-mini folder: scene-0061 (mini_train, 3 keyframes at t = 0, 0.5, 2.5 s and a sweep at 0.25 s) and
    scene-0103 (mini_val, 1 keyframe). The ego faces global +y (yaw 90 deg) at x = 100 and drives north at
    2 m/s; LIDAR_TOP is mounted at (1, 0, 1.8) with nuScenes' -90 deg yaw; a car ahead drives north at 3 m/s."""
    tab: dict[str, list] = {k: [] for k in ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose",
                                            "sample_annotation", "instance", "category", "attribute", "scene",
                                            "log", "map", "visibility")}
    tab["log"].append({"token": "log0", "logfile": "n000", "vehicle": "n000", "date_captured": "2018-01-01",
                       "location": LOCATION})
    tab["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                       "filename": "maps/m.png"})
    for ch in ("LIDAR_TOP", *NUSCENES_CAMERAS):
        tab["sensor"].append({"token": f"sensor_{ch}", "channel": ch,
                              "modality": "lidar" if ch.startswith("LIDAR") else "camera"})
    tab["calibrated_sensor"].append({"token": "cs_LIDAR_TOP", "sensor_token": "sensor_LIDAR_TOP",
                                     "translation": [1.0, 0.0, 1.8], "rotation": yaw_quat(-math.pi / 2),
                                     "camera_intrinsic": []})
    for ch, deg in CAM_YAW.items():
        tab["calibrated_sensor"].append({"token": f"cs_{ch}", "sensor_token": f"sensor_{ch}",
                                         "translation": [1.5, 0.0, 1.6],
                                         "rotation": mat_quat(rz(math.radians(deg)) @ FRONT), "camera_intrinsic": K})
    for name, tok in (("vehicle.car", "cat_car"), ("human.pedestrian.adult", "cat_ped"),
                      ("vehicle.bus.rigid", "cat_bus"), ("movable_object.debris", "cat_debris")):
        tab["category"].append({"token": tok, "name": name, "description": ""})
    for name in ("vehicle.moving", "pedestrian.standing"):
        tab["attribute"].append({"token": f"attr_{name}", "name": name, "description": ""})

    def ego(tok, t, x, y, yaw):
        tab["ego_pose"].append({"token": tok, "timestamp": _us(t), "translation": [x, y, 0.0],
                                "rotation": yaw_quat(yaw)})

    def sd(tok, sample, ch, t, ego_tok, key, prev, nxt, filename):
        rec = {"token": tok, "sample_token": sample, "ego_pose_token": ego_tok, "calibrated_sensor_token": f"cs_{ch}",
               "timestamp": _us(t), "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg", "is_key_frame": key,
               "height": 0 if ch == "LIDAR_TOP" else 450, "width": 0 if ch == "LIDAR_TOP" else 800,
               "filename": filename, "prev": prev, "next": nxt}
        tab["sample_data"].append(rec)
        (root / filename).parent.mkdir(parents=True, exist_ok=True)
        (root / filename).write_bytes(np.zeros(5, "<f4").tobytes())

    scenes = {"scene-0061": ("sc0", [0.0, 0.5, 2.5]), "scene-0103": ("sc1", [10.0])}
    for name, (sc, times) in scenes.items():
        toks = [f"{sc}_s{i}" for i in range(len(times))]
        tab["scene"].append({"token": sc, "name": name, "log_token": "log0", "nbr_samples": len(toks),
                             "first_sample_token": toks[0], "last_sample_token": toks[-1], "description": ""})
        for i, (tok, t) in enumerate(zip(toks, times)):
            tab["sample"].append({"token": tok, "timestamp": _us(t), "scene_token": sc,
                                  "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < len(toks) else ""})
    # scene-0061: ego at (100, 200 + 2 t) facing north; the lidar chain l0 <- l0b (sweep) <- l1 <- l2
    for i, t in enumerate([0.0, 0.5, 2.5]):
        ego(f"ep_l{i}", t, 100.0, 200.0 + 2 * t, math.pi / 2)
        ego(f"ep_c{i}", t + 0.01, 100.0, 200.0 + 2 * (t + 0.01), math.pi / 2)
    ego("ep_l0b", 0.25, 100.0, 200.5, math.pi / 2)
    chain = [("l0", "sc0_s0", 0.0, "ep_l0", True), ("l0b", "sc0_s0", 0.25, "ep_l0b", False),
             ("l1", "sc0_s1", 0.5, "ep_l1", True), ("l2", "sc0_s2", 2.5, "ep_l2", True)]
    for j, (tok, sample, t, ep, key) in enumerate(chain):
        folder = "samples" if key else "sweeps"
        sd(tok, sample, "LIDAR_TOP", t, ep, key, chain[j - 1][0] if j else "",
           chain[j + 1][0] if j + 1 < len(chain) else "", f"{folder}/LIDAR_TOP/{tok}.pcd.bin")
    for i, t in enumerate([0.0, 0.5, 2.5]):
        for ch in NUSCENES_CAMERAS:
            sd(f"c{i}_{ch}", f"sc0_s{i}", ch, t + 0.01, f"ep_c{i}", True, "", "", f"samples/{ch}/c{i}_{ch}.jpg")
    # scene-0103: ego at (300, 400) facing east
    ego("ep_v", 10.0, 300.0, 400.0, 0.0)
    sd("v_l", "sc1_s0", "LIDAR_TOP", 10.0, "ep_v", True, "", "", "samples/LIDAR_TOP/v_l.pcd.bin")
    for ch in NUSCENES_CAMERAS:
        sd(f"v_{ch}", "sc1_s0", ch, 10.0, "ep_v", True, "", "", f"samples/{ch}/v_{ch}.jpg")

    def ann(tok, sample, inst, xyz, size, yaw, attrs, prev="", nxt="", pts=10):
        tab["sample_annotation"].append({"token": tok, "sample_token": sample, "instance_token": inst,
                                         "translation": list(xyz), "size": list(size), "rotation": yaw_quat(yaw),
                                         "attribute_tokens": attrs, "visibility_token": "4", "prev": prev,
                                         "next": nxt, "num_lidar_pts": pts, "num_radar_pts": 0})

    car = [(0.0, 210.0), (0.5, 211.5), (2.5, 217.5)]  # y = 210 + 3 t: 3 m/s north
    for i, (_, y) in enumerate(car):
        ann(f"a_car{i}", f"sc0_s{i}", "inst_car", (100.0, y, 0.9), (2.0, 4.5, 1.6), math.pi / 2,
            ["attr_vehicle.moving"], f"a_car{i - 1}" if i else "", f"a_car{i + 1}" if i < 2 else "", pts=100 + i)
    ann("a_ped", "sc0_s1", "inst_ped", (98.0, 205.0, 0.85), (0.6, 0.8, 1.7), 0.0, ["attr_pedestrian.standing"], pts=7)
    ann("a_bus0", "sc0_s0", "inst_bus", (104.0, 230.0, 1.5), (3.0, 11.0, 3.0), math.pi / 2, [], "", "a_bus1")
    ann("a_bus1", "sc0_s1", "inst_bus", (104.0, 230.0, 1.5), (3.0, 11.0, 3.0), math.pi / 2, [], "a_bus0", "")
    ann("a_deb", "sc0_s1", "inst_deb", (95.0, 202.0, 0.2), (0.5, 0.5, 0.4), 0.0, [])
    ann("a_lone", "sc1_s0", "inst_lone", (310.0, 401.0, 0.9), (2.0, 4.5, 1.6), 0.3, [], pts=0)
    for inst, cat in (("inst_car", "cat_car"), ("inst_ped", "cat_ped"), ("inst_bus", "cat_bus"),
                      ("inst_deb", "cat_debris"), ("inst_lone", "cat_car")):
        tab["instance"].append({"token": inst, "category_token": cat, "nbr_annotations": 1,
                                "first_annotation_token": "", "last_annotation_token": ""})
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tab.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    if with_map:
        (root / "maps" / "expansion").mkdir(parents=True)
        (root / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(square_map()))


def square_map() -> dict:
    """A drivable square x in [90.2, 95.2], y in [211.2, 221.7] (global), a walkway ring with a square hole, and a
    road divider along global x = 99.9 from y = 190.9 to 211.1."""
    nodes, polys = [], []

    def ring(pts, prefix):
        toks = []
        for k, (x, y) in enumerate(pts):
            nodes.append({"token": f"{prefix}{k}", "x": x, "y": y})
            toks.append(f"{prefix}{k}")
        return toks

    polys.append({"token": "p_drv", "exterior_node_tokens": ring([(90.2, 211.2), (95.2, 211.2), (95.2, 221.7),
                                                                   (90.2, 221.7)], "nd"), "holes": []})
    polys.append({"token": "p_walk", "exterior_node_tokens": ring([(110.2, 180.2), (120.2, 180.2), (120.2, 190.2),
                                                                    (110.2, 190.2)], "nw"),
                  "holes": [{"node_tokens": ring([(112.7, 182.7), (117.7, 182.7), (117.7, 187.7), (112.7, 187.7)],
                                                 "nh")}]})
    line = {"token": "l_div", "node_tokens": ring([(99.9, 190.9), (99.9, 211.1)], "nl")}
    return {"version": "1.3", "node": nodes, "polygon": polys, "line": [line],
            "drivable_area": [{"token": "da0", "polygon_tokens": ["p_drv"]}],
            "walkway": [{"token": "w0", "polygon_token": "p_walk"}],
            "ped_crossing": [], "stop_line": [], "carpark_area": [], "lane_divider": [],
            "road_divider": [{"token": "rd0", "line_token": "l_div", "road_segment_token": ""}],
            "road_segment": [], "road_block": [], "lane": [], "traffic_light": [], "canvas_edge": [0, 0]}


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc_hand")
    make_release(root)
    messages: list[str] = []
    summary = convert_nuscenes(root, "v1.0-mini", root / "infos", max_sweeps=9, log=messages.append)
    train = load_infos(root / "infos" / "infos_train.json")
    val = load_infos(root / "infos" / "infos_val.json")
    return root, summary, train, val, messages


# ----------------------------------------------------------------------------- splits and the frame
def test_splits_are_the_devkit_lists():
    s = nusc_splits
    assert (len(s.TRAIN), len(s.VAL), len(s.TEST), len(s.MINI_TRAIN), len(s.MINI_VAL)) == (700, 150, 150, 8, 2)
    assert len(set(s.TRAIN) | set(s.VAL) | set(s.TEST)) == 1000  # disjoint
    assert (s.TRAIN[0], s.TRAIN[-1], s.VAL[0], s.VAL[-1], s.TEST[0], s.TEST[-1]) == (
        "scene-0001", "scene-1110", "scene-0003", "scene-1073", "scene-0077", "scene-1043")
    assert "scene-0540" not in s.TRAIN + s.VAL + s.TEST and "scene-0541" in s.TRAIN
    assert set(s.MINI_TRAIN) | set(s.MINI_VAL) <= set(s.TRAIN) | set(s.VAL)
    assert s.version_splits("v1.0-mini") == {"train": ("mini_train", s.MINI_TRAIN), "val": ("mini_val", s.MINI_VAL)}
    with pytest.raises(DataError, match="no official split"):
        s.version_splits("v1.01-train")


def test_sensor_frame_rotation():
    # nuScenes' LIDAR_TOP (the demo's calibration: yaw -89.9 deg, a little tilt) -> exactly the axis swap
    top2ego = np.array(json.loads(DEMO_INFO.read_text())["data_list"][0]["lidar_points"]["lidar2ego"]) \
        if DEMO_INFO.is_file() else pose(yaw_quat(-1.569), [0.94, 0.0, 1.84])
    r = sensor_frame_rotation(top2ego)
    assert np.array_equal(r[:3, :3], R_TOP) and np.array_equal(r[:3, 3], np.zeros(3))
    # the frame axes: x_top (right) -> -y ours, y_top (forward) -> +x ours
    assert np.array_equal(r[:3, :3] @ [1, 0, 0], [0, -1, 0]) and np.array_equal(r[:3, :3] @ [0, 1, 0], [1, 0, 0])
    l2e = top2ego @ r.T
    assert abs(math.atan2(l2e[1, 0], l2e[0, 0])) < math.radians(1)  # our frame's axes are the ego's
    assert np.array_equal(sensor_frame_rotation(pose(yaw_quat(math.radians(179.3)), [0, 0, 0]))[:2, :2],
                          [[-1, 0], [0, -1]])  # Lyft's backwards lidar: a half turn
    assert np.array_equal(sensor_frame_rotation(np.eye(4)), np.eye(4))


def test_infos_validate_lidar_sensor2lidar(release):
    _, _, train, _, _ = release
    bad = json.loads(json.dumps(train))
    bad["data_list"][0]["lidar"]["sensor2lidar"][0][0] = 2.0
    with pytest.raises(DataError, match=r"data_list\[0\]\.lidar\.sensor2lidar"):
        validate_infos(bad)
    del bad["data_list"][0]["lidar"]["sensor2lidar"]  # optional (identity)
    validate_infos(bad)


# ----------------------------------------------------------------------------- the hand-made release
def test_splits_and_metainfo(release):
    _, summary, train, val, _ = release
    assert [s["scene_name"] for s in train["data_list"]] == ["scene-0061"] * 3
    assert [s["scene_name"] for s in val["data_list"]] == ["scene-0103"]
    assert train["metainfo"]["split"] == "mini_train" and val["metainfo"]["split"] == "mini_val"
    assert train["metainfo"]["dataset"] == "nuscenes" and train["metainfo"]["intensity_range"] == [0.0, 255.0]
    assert [s["frame_idx"] for s in train["data_list"]] == [0, 1, 2]
    assert [s["sample_idx"] for s in train["data_list"]] == [0, 1, 2]
    assert summary["samples"] == {"train": 3, "val": 1}
    assert summary["boxes"]["car"] == 4 and summary["boxes"]["pedestrian"] == 1 and summary["boxes"]["bus"] == 2
    assert summary["notes"] == {"annotations of other categories left out": 1}
    for s, t in zip(train["data_list"], [0.0, 0.5, 2.5]):
        assert s["timestamp"] == pytest.approx(T0 + t, abs=1e-6)  # seconds
        assert s["cameras"]["CAM_BACK"]["timestamp"] == pytest.approx(T0 + t + 0.01, abs=1e-6)


def test_lidar_frame_and_poses(release):
    _, _, train, _, _ = release
    s = train["data_list"][1]  # ego at (100, 201) facing north
    assert np.allclose(s["lidar"]["sensor2lidar"], np.block([[R_TOP, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))
    # our lidar frame has the ego's axes, offset by the mount (1, 0, 1.8)
    assert np.allclose(s["lidar"]["lidar2ego"], [[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]],
                       atol=1e-12)
    assert np.allclose(s["ego2global"], [[0, -1, 0, 100], [1, 0, 0, 201], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-12)
    assert s["lidar"]["path"] == "samples/LIDAR_TOP/l1.pcd.bin"


def test_sweeps(release):
    _, _, train, _, _ = release
    s0, s1, s2 = train["data_list"]
    assert s0["sweeps"] == []
    assert [sw["path"] for sw in s1["sweeps"]] == ["sweeps/LIDAR_TOP/l0b.pcd.bin", "samples/LIDAR_TOP/l0.pcd.bin"]
    assert [sw["timestamp"] for sw in s1["sweeps"]] == pytest.approx([T0 + 0.25, T0], abs=1e-6)
    # the sweep's raw LIDAR_TOP frame -> our keyframe frame: the axis swap, 0.5 m (1.0 m) behind
    for sw, back in zip(s1["sweeps"], [0.5, 1.0]):
        want = np.eye(4)
        want[:3, :3], want[0, 3] = R_TOP, -back
        assert np.allclose(sw["sensor2lidar"], want, atol=1e-9)
    assert [sw["path"].split("/")[-1] for sw in s2["sweeps"]] == ["l1.pcd.bin", "l0b.pcd.bin", "l0.pcd.bin"]


def test_cameras(release):
    _, _, train, _, _ = release
    cams = train["data_list"][1]["cameras"]
    assert list(cams) == list(NUSCENES_CAMERAS)
    for name, deg in CAM_YAW.items():
        c = cams[name]
        assert (c["width"], c["height"], c["cam_intrinsic"]) == (800, 450, K)
        assert c["path"] == f"samples/{name}/c1_{name}.jpg"
        rot = rz(math.radians(deg)) @ FRONT
        assert np.allclose(np.array(c["cam2ego"])[:3, :3], rot, atol=1e-12)
        # the camera fired 10 ms after the lidar, 2 cm further north: 0.52 m ahead of the lidar, 0.2 m lower
        want = np.eye(4)
        want[:3, :3], want[:3, 3] = rot, [0.52, 0.0, -0.2]
        assert np.allclose(c["cam2lidar"], want, atol=1e-9), name
    # a point 10 m ahead of the lidar projects onto CAM_FRONT's principal point row, at depth 9.48 m
    l2c = np.linalg.inv(np.array(cams["CAM_FRONT"]["cam2lidar"]))
    p = l2c @ [10.0, 0.0, -0.2, 1.0]
    assert np.allclose(p[:3], [0.0, 0.0, 9.48], atol=1e-9)


def test_boxes_velocities_attributes(release):
    _, _, train, val, _ = release
    a0, a1, a2 = (s["annos"] for s in train["data_list"])
    # sample 0: ego (100, 200), lidar 1 m ahead; the car 10 m north of the ego, heading north like the ego
    assert a0["gt_names"] == ["car", "bus"]
    assert np.allclose(a0["gt_boxes"][0], [9.0, 0.0, -0.9, 4.5, 2.0, 1.6, 0.0], atol=1e-9)
    assert np.allclose(a0["gt_velocity"][0], [3.0, 0.0], atol=1e-9)  # forward difference (0 -> 0.5 s)
    assert np.allclose(a0["gt_boxes"][1], [29.0, -4.0, -0.3, 11.0, 3.0, 3.0, 0.0], atol=1e-9)
    assert np.allclose(a0["gt_velocity"][1], [0.0, 0.0], atol=1e-9)  # parked bus
    assert a0["gt_attrs"] == ["vehicle.moving", ""] and a0["num_lidar_pts"] == [100, 10]
    assert a0["instance_ids"] == ["inst_car", "inst_bus"]
    # sample 1: ego (100, 201); the car (100, 211.5); the pedestrian (98, 205) faces east = ego's right
    names = a1["gt_names"]
    assert sorted(names) == ["bus", "car", "pedestrian"]  # the debris is left out
    car, ped = names.index("car"), names.index("pedestrian")
    assert np.allclose(a1["gt_boxes"][car], [9.5, 0.0, -0.9, 4.5, 2.0, 1.6, 0.0], atol=1e-9)
    assert np.allclose(a1["gt_velocity"][car], [3.0, 0.0], atol=1e-9)  # centred difference over 2.5 s (<= 3 s)
    assert np.allclose(a1["gt_boxes"][ped], [3.0, 2.0, -0.95, 0.8, 0.6, 1.7, -math.pi / 2], atol=1e-9)
    assert a1["gt_velocity"][ped] == [None, None]  # a lone annotation: unknown
    assert a1["gt_attrs"][ped] == "pedestrian.standing" and a1["num_lidar_pts"][ped] == 7
    # sample 2: the last annotation is 2 s after the previous one (> 1.5 s): unknown, as the devkit
    assert a2["gt_velocity"] == [[None, None]]
    assert val["data_list"][0]["annos"]["gt_velocity"] == [[None, None]]
    assert val["data_list"][0]["annos"]["num_lidar_pts"] == [0]


def test_velocity_is_the_devkit_box_velocity(release):
    root = release[0]
    tables = load_tables(root, "v1.0-mini")
    row_of, vel = annotation_velocities(tables)
    anns = {a["token"]: a for a in tables.rows("sample_annotation")}
    stamp = {s["token"]: s["timestamp"] * 1e-6 for s in tables.rows("sample")}
    for tok, a in anns.items():  # the devkit's box_velocity, written out
        has_p, has_n = a["prev"] != "", a["next"] != ""
        if not (has_p or has_n):
            assert np.isnan(vel[row_of[tok]]).all()
            continue
        first, last = anns[a["prev"]] if has_p else a, anns[a["next"]] if has_n else a
        dt = stamp[last["sample_token"]] - stamp[first["sample_token"]]
        if dt > (3.0 if has_p and has_n else 1.5):
            assert np.isnan(vel[row_of[tok]]).all(), tok
        else:
            want = (np.array(last["translation"]) - np.array(first["translation"])) / dt
            assert np.allclose(vel[row_of[tok]], want, atol=1e-9), tok


def test_nusc_format_gives_back_the_annotation_table(release):
    """lidar_boxes_to_global / nusc_gt_boxes of the converted boxes == the table's global boxes, to 1e-6."""
    root, _, train, _, _ = release
    tables = load_tables(root, "v1.0-mini")
    anns = {a["token"]: a for a in tables.rows("sample_annotation")}
    ds = MultiModalDataset(root, root / "infos" / "infos_train.json", test_mode=True)
    # global velocities, hand-worked: the car 3 m/s north (unknown at its last annotation, 2 s after the one
    # before), the bus parked, the pedestrian a single annotation (unknown)
    want_vel = {("inst_car", 0): [0.0, 3.0], ("inst_car", 1): [0.0, 3.0], ("inst_bus", 0): [0.0, 0.0],
                ("inst_bus", 1): [0.0, 0.0]}
    checked = 0
    for i, s in enumerate(train["data_list"]):
        gt = ds.get_nusc_gt(i)["gt_nusc_boxes"]
        table = {a["instance_token"]: a for a in anns.values() if a["sample_token"] == s["token"]}
        for box, inst in zip(gt, s["annos"]["instance_ids"]):
            a = table[inst]
            assert np.allclose(box["translation"], a["translation"], atol=1e-6)
            assert np.allclose(box["size"], a["size"], atol=1e-6)
            q, qa = np.array(box["rotation"]), np.array(a["rotation"])
            assert min(np.abs(q - qa).max(), np.abs(q + qa).max()) < 1e-6
            want = want_vel.get((inst, i), [math.nan, math.nan])
            assert np.allclose(box["velocity"], want, atol=1e-6, equal_nan=True), (inst, i)
            assert box["num_pts"] == a["num_lidar_pts"]
            checked += 1
        # and the plain functions agree with the dataset's path
        b = np.concatenate([np.array(s["annos"]["gt_boxes"]),
                            np.nan_to_num(np.array(s["annos"]["gt_velocity"], dtype=float))], axis=1)
        g = lidar_boxes_to_global(b, s["lidar"]["lidar2ego"], s["ego2global"])
        assert np.allclose(g["translation"], [table[k]["translation"] for k in s["annos"]["instance_ids"]],
                           atol=1e-6)
        again = global_boxes_to_lidar(g["translation"], g["size"], g["rotation"], g["velocity"],
                                      s["lidar"]["lidar2ego"], s["ego2global"])
        assert np.allclose(again[:, :7], b[:, :7], atol=1e-9)
    assert checked == 6


def test_map_rasters(release):
    root, summary, train, val, messages = release
    assert summary["maps"] == {LOCATION: True} and not any("absent" in m for m in messages)
    s = train["data_list"][0]  # lidar at global (100, 201), axes = the ego's (x north, y west)
    assert s["map"] == {"path": f"maps/nsmae/{s['token']}.npz", "range": [-50.0, -50.0, 50.0, 50.0],
                        "resolution": 0.5}
    with np.load(root / s["map"]["path"], allow_pickle=False) as z:
        masks = z["masks"]
    assert masks.shape == (6, 200, 200) and masks.dtype == np.uint8
    # the drivable square: lidar x = y_g - 201 in [10.2, 20.7], y = 100 - x_g in [4.8, 9.8]; cell centre
    # coordinates u = (x + 50) / 0.5 - 0.5 in [119.9, 140.9], v in [109.1, 119.1]: the cells it covers
    want = np.zeros((200, 200), np.uint8)
    want[109:120, 120:142] = 1
    assert np.array_equal(masks[0], want)
    assert masks[1].sum() == masks[3].sum() == masks[4].sum() == 0 and masks[2].sum() == 21 * 21 - 11 * 11
    # the divider along x_g = 99.9 is the lidar line y = 0.1 from x = -10.1 to 10.1 (cells v = 99.7, u 79.3..119.7)
    rows, cols = np.nonzero(masks[5])
    assert set(rows.tolist()) <= {99, 100, 101} and 78 <= cols.min() <= 79 and 120 <= cols.max() <= 121
    assert masks[5][100, 79:121].all()
    # the pipeline's map loader reads them
    from nsmae.pipelines import LoadMapMasks

    ds = MultiModalDataset(root, root / "infos" / "infos_train.json", pipeline=[LoadMapMasks(geometry=None)],
                           test_mode=True)
    assert np.array_equal(ds[0]["gt_masks_bev"], masks)


def test_rasterize_hand_worked_square_hole_and_line():
    exp = MapExpansion(square_map(), "hand")
    # the lidar at (100, 201) facing north (yaw 90 deg): x_l = y_g - 201, y_l = 100 - x_g
    l2g = np.eye(4)
    l2g[:3, :3], l2g[:3, 3] = rz(math.pi / 2), [100.0, 201.0, 1.8]
    m = exp.rasterize(l2g, line_width=1)
    want = np.zeros((6, 200, 200), np.uint8)
    want[0, 109:120, 120:142] = 1  # drivable square (see test_map_rasters)
    # walkway ring x_g 110.2..120.2, y_g 180.2..190.2 -> x_l -20.8..-10.8 (u 57.9..77.9), y_l -20.2..-10.2
    # (v 59.1..79.1); its hole x_l -18.3..-13.3 (u 62.9..72.9), y_l -17.7..-12.7 (v 64.1..74.1): the cells the
    # hole covers are cleared
    want[2, 59:80, 58:79] = 1
    want[2, 64:75, 63:74] = 0
    want[5, 100, 79:121] = 1  # the divider, one cell wide
    assert np.array_equal(m, want)
    # a rotated ego: the same square seen from a lidar at (93, 216) yawed 30 deg, against a float64 polygon
    # reference: every cell whose centre is inside by more than half a cell is set, and every set cell's centre
    # is within 1.1 cells of it (cv2 fills the cells along a slanted edge a cell generously, as the devkit's)
    pytest.importorskip("shapely")
    from shapely.geometry import Point, Polygon

    yaw = math.radians(30)
    l2g = np.eye(4)
    l2g[:3, :3], l2g[:3, 3] = rz(yaw), [93.0, 216.0, 0.0]
    m = exp.rasterize(l2g, map_range=(-10, -10, 10, 10), resolution=0.25)[0]
    g = np.array([(90.2, 211.2), (95.2, 211.2), (95.2, 221.7), (90.2, 221.7)]) - [93.0, 216.0]
    poly = Polygon(g @ rz(yaw)[:2, :2])  # rows: R^T g
    inside, near = np.zeros_like(m, bool), np.zeros_like(m, bool)
    core, grown = poly.buffer(-0.125), poly.buffer(1.1 * 0.25)
    for j in range(80):
        for i in range(80):
            centre = Point(-10 + 0.25 * i + 0.125, -10 + 0.25 * j + 0.125)
            inside[j, i], near[j, i] = core.contains(centre), grown.contains(centre)
    assert m[inside].all() and not m[~near].any()
    assert poly.area < m.sum() * 0.0625 < poly.area + 0.25 * poly.length  # less than a one-cell boundary ring


def test_rasterize_culls_far_geometry_and_empty_layers():
    exp = MapExpansion(square_map(), "hand")
    far = np.eye(4)
    far[:3, 3] = [5000.0, 5000.0, 0.0]
    assert exp.rasterize(far).sum() == 0
    with pytest.raises(DataError, match="basemap v1.3"):
        MapExpansion({"node": []}, "broken")


# ----------------------------------------------------------------------------- errors
def test_missing_map_expansion_says_so_and_writes_no_map(tmp_path):
    make_release(tmp_path, with_map=False)
    messages: list[str] = []
    summary = convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "infos", log=messages.append)
    assert summary["maps"] == {LOCATION: False}
    absent = [m for m in messages if "map layers are absent" in m]
    assert len(absent) == 1 and f"{LOCATION}.json" in absent[0]
    for split in ("train", "val"):
        assert all("map" not in s for s in load_infos(tmp_path / "infos" / f"infos_{split}.json")["data_list"])
    assert not (tmp_path / "maps").exists()


def test_bad_inputs_are_named(tmp_path):
    make_release(tmp_path, with_map=False)
    with pytest.raises(DataError, match="v1.0-trainval does not exist"):
        convert_nuscenes(tmp_path, "v1.0-trainval", tmp_path / "o")
    with pytest.raises(DataError, match="max_sweeps"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "o", max_sweeps=-1)
    # a sample_data path that leaves the root
    sd_file = tmp_path / "v1.0-mini" / "sample_data.json"
    rows = json.loads(sd_file.read_text())
    good = json.dumps(rows)
    rows[0]["filename"] = "../outside.bin"
    sd_file.write_text(json.dumps(rows))
    with pytest.raises(DataError, match=r"sample_data\[l0\]\.filename.*inside the data root"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "o", check_files=False)
    sd_file.write_text(good)
    # a missing blob
    (tmp_path / "samples" / "CAM_BACK" / "c1_CAM_BACK.jpg").unlink()
    with pytest.raises(DataError, match=r"samples/CAM_BACK/c1_CAM_BACK\.jpg.*does not exist.*--no-check-files"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "o")
    # a scene the official split does not know
    sc_file = tmp_path / "v1.0-mini" / "scene.json"
    scenes = json.loads(sc_file.read_text())
    scenes[1]["name"] = "scene-9999"
    sc_file.write_text(json.dumps(scenes))
    with pytest.raises(DataError, match="scene-9999.*none of the splits"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "o", check_files=False)
    # a missing table, named
    (tmp_path / "v1.0-mini" / "instance.json").unlink()
    with pytest.raises(DataError, match=r"missing instance\.json"):
        convert_nuscenes(tmp_path, "v1.0-mini", tmp_path / "o")
    assert not (tmp_path / "o").exists()  # nothing written on failure


# ----------------------------------------------------------------------------- Lyft (nuScenes-format tables)
@pytest.fixture(scope="module")
def lyft(tmp_path_factory):
    out = tmp_path_factory.mktemp("lyft")
    val = (LYFT / "val.txt").read_text().split()
    messages: list[str] = []
    summary = convert_nuscenes(LYFT_ROOT, "v1.01-train", out, splits={"val": val}, check_files=False,
                               log=messages.append)
    return load_infos(out / "infos_val.json"), summary, messages


@need_lyft
def test_lyft_boxes_match_mmdet3d_info(lyft):
    infos, summary, messages = lyft
    s = infos["data_list"][0]
    ref = json.loads((LYFT / "lyft_infos_val.pkl.json").read_text())["infos"][0]
    assert s["token"] == ref["token"] and s["lidar"]["path"] == "lidar/host-a101_lidar1_1240710385903083166.bin"
    assert s["timestamp"] == pytest.approx(ref["timestamp"] * 1e-6, abs=1e-6)
    fix = np.array(s["lidar"]["sensor2lidar"])
    assert np.array_equal(fix[:2, :2], [[-1, 0], [0, -1]])  # Lyft's LIDAR_TOP looks backwards: a half turn
    ours, theirs = np.array(s["annos"]["gt_boxes"]), np.array(ref["gt_boxes"])  # theirs: raw lidar, l w h
    assert s["annos"]["gt_names"] == ref["gt_names"] == ["car"] * 4
    assert np.abs(ours[:, :3] - theirs[:, :3] @ fix[:3, :3].T).max() < 0.01  # centres to 1 cm, after the frame change
    assert np.array_equal(ours[:, 3:6], theirs[:, 3:6])
    # mmdet3d took pyquaternion's yaw_pitch_roll (it differs from quaternion_yaw at second order in the tilt)
    d = (ours[:, 6] - (theirs[:, 6] + math.pi) + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(d).max() < 1e-3
    assert s["annos"]["gt_velocity"] == [[None, None]] * 4  # neighbour annotations are not in these tables
    assert summary["maps"] == {"Palo Alto": False} and any("map layers are absent" in m for m in messages)
    assert "map" not in s and s["sweeps"] == []


@need_lyft
def test_lyft_cameras_match_mmdet3d_info(lyft):
    infos, _, _ = lyft
    s = infos["data_list"][0]
    ref = json.loads((LYFT / "lyft_infos_val.pkl.json").read_text())["infos"][0]["cams"]
    fix = np.array(s["lidar"]["sensor2lidar"])
    for name in NUSCENES_CAMERAS:
        c, r = s["cameras"][name], ref[name]
        want = np.eye(4)
        want[:3, :3], want[:3, 3] = r["sensor2lidar_rotation"], r["sensor2lidar_translation"]
        assert np.allclose(c["cam2lidar"], fix @ want, atol=1e-6), name
        assert np.allclose(c["cam_intrinsic"], r["cam_intrinsic"]) and c["path"] == r["data_path"].split(
            "v1.01-train/", 1)[1]
        assert c["timestamp"] == pytest.approx(r["timestamp"] * 1e-6, abs=1e-6)
        assert (c["width"], c["height"]) == (1920, 1080)


@need_lyft
def test_lyft_boxes_are_the_devkit_transform_and_go_back_to_the_table(lyft):
    """Independent float64 devkit maths (translate / rotate by the inverse poses, quaternion_yaw) == ours;
    structures.nuscenes' lidar -> global gives the table's translation and size to 1e-6 and its heading to the tilt."""
    infos, _, _ = lyft
    s = infos["data_list"][0]
    tv = LYFT_ROOT / "v1.01-train"
    cs = {r["token"]: r for r in json.loads((tv / "calibrated_sensor.json").read_text())}
    ep = {r["token"]: r for r in json.loads((tv / "ego_pose.json").read_text())}
    sd = next(r for r in json.loads((tv / "sample_data.json").read_text()) if r["filename"] == s["lidar"]["path"])
    top2global = pose(ep[sd["ego_pose_token"]]["rotation"], ep[sd["ego_pose_token"]]["translation"]) @ pose(
        cs[sd["calibrated_sensor_token"]]["rotation"], cs[sd["calibrated_sensor_token"]]["translation"])
    fix = np.array(s["lidar"]["sensor2lidar"])
    anns = json.loads((tv / "sample_annotation.json").read_text())
    g2l = fix @ np.linalg.inv(top2global)
    boxes = np.array(s["annos"]["gt_boxes"])
    for a, b in zip(anns, boxes):
        c = g2l @ np.r_[a["translation"], 1.0]
        r = g2l[:3, :3] @ quat(a["rotation"])
        assert np.allclose(b[:3], c[:3], atol=1e-9)
        assert b[6] == pytest.approx(math.atan2(r[1, 0], r[0, 0]), abs=1e-9)
        assert (b[3], b[4], b[5]) == (a["size"][1], a["size"][0], a["size"][2])
    gt = nusc_gt_boxes(np.concatenate([boxes, np.zeros((4, 2))], 1), s["annos"]["gt_names"], s["annos"]["gt_attrs"],
                       s["annos"]["num_lidar_pts"], s["token"], s["lidar"]["lidar2ego"], s["ego2global"])
    for g, a in zip(gt, anns):
        assert np.allclose(g["translation"], a["translation"], atol=1e-6)
        assert np.allclose(g["size"], a["size"], atol=1e-6)
        yaw_g, yaw_a = (math.atan2(quat(q)[1, 0], quat(q)[0, 0]) for q in (g["rotation"], a["rotation"]))
        assert abs((yaw_g - yaw_a + math.pi) % (2 * math.pi) - math.pi) < 2e-3  # the sensor's ~2 deg tilt


@need_lyft
def test_lyft_cli(tmp_path, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_nuscenes_cli", Path(__file__).resolve().parents[2] /
                                                  "data_tools" / "convert_nuscenes.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    args = ["--root", str(LYFT_ROOT), "--version", "v1.01-train", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(args + ["--val-scenes", str(LYFT / "val.txt"), "--no-check-files"]) == 0
    out = capsys.readouterr().out
    assert "map layers are absent" in out and "0 train, 1 val samples" in out and "car 4" in out
    assert load_infos(tmp_path / "infos_val.json")["data_list"][0]["annos"]["gt_names"] == ["car"] * 4
    assert cli.main(args) == 2  # no official split
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--val-scenes" in err[0]
    assert cli.main(args + ["--val-scenes", str(LYFT / "val.txt")]) == 2  # the image blobs are not in the fixture
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]


# ----------------------------------------------------------------------------- the nuScenes demo (mmdet3d info)
def corners(b: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a box (x, y, z, dx, dy, dz, yaw), float64 here (not the library's)."""
    sx, sy, sz = np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5], indexing="ij")
    local = np.stack([sx.ravel() * b[3], sy.ravel() * b[4], sz.ravel() * b[5]], axis=1)
    return local @ rz(b[6]).T + b[:3]


def project_boxes(info: dict) -> dict[str, list[tuple[int, np.ndarray]]]:
    """Per camera, (box index, 2D bounds [x1, y1, x2, y2] clipped to the image) of the boxes in front of it."""
    out = {}
    for name, c in info["cameras"].items():
        l2c = np.linalg.inv(np.array(c["cam2lidar"]))
        kk = np.array(c["cam_intrinsic"])
        res = []
        for k, b in enumerate(np.array(info["annos"]["gt_boxes"])):
            p = corners(b) @ l2c[:3, :3].T + l2c[:3, 3]
            if (p[:, 2] <= 0.5).any():
                continue
            uv = (p @ kk.T)[:, :2] / p[:, 2:]
            lo, hi = np.clip(uv.min(0), 0, [c["width"], c["height"]]), np.clip(uv.max(0), 0, [c["width"], c["height"]])
            if (hi > lo).all():
                res.append((k, np.r_[lo, hi]))
        out[name] = res
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w, h = np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2])
    inter = max(w, 0) * max(h, 0)
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@need_demo
def test_demo_frame_change_and_projections_land_on_the_recorded_2d_boxes():
    info = convert_mmdet3d_info_json(DEMO_INFO)
    validate_infos(info)
    s = info["data_list"][0]
    src = json.loads(DEMO_INFO.read_text())["data_list"][0]
    kept = [i for i in src["instances"] if i["bbox_label_3d"] >= 0]
    b, raw = np.array(s["annos"]["gt_boxes"]), np.array([i["bbox_3d"] for i in kept])
    assert len(b) == 68 and np.allclose(b[:, :3], raw[:, :3] @ R_TOP.T) and np.allclose(b[:, 3:6], raw[:, 3:6])
    assert np.allclose(np.cos(b[:, 6] - (raw[:, 6] - math.pi / 2)), 1.0)
    assert sum(a != "" for a in s["annos"]["gt_attrs"]) == 43  # all but the 22 barriers and 3 cones
    assert (s["cameras"]["CAM_FRONT"]["width"], s["cameras"]["CAM_FRONT"]["height"]) == (1600, 900)
    # every 2D box mmdet3d recorded for a camera (the devkit's projected-corner bounds) has one of our
    # projected boxes on it
    proj = project_boxes(s)
    ious, dev = [], []
    for name in NUSCENES_CAMERAS:
        for ci in src["cam_instances"][name]:
            ref = np.array(ci["bbox"], np.float64)
            ious.append(max((_iou(ref, p) for _, p in proj[name]), default=0.0))
            dev.append(min((np.abs(ref - p).max() for _, p in proj[name]), default=np.inf))
    ious, dev = np.array(ious), np.array(dev)
    assert len(ious) == 84 and ious.min() > 0.8, np.sort(ious)[:5]
    # to the pixel: the largest coordinate difference, median and 90th percentile (truncated boxes differ more:
    # the devkit clips the projected hull to the image)
    assert np.median(dev) < 2.0 and np.percentile(dev, 90) < 4.0, np.sort(dev)[-10:]
    png = os.environ.get("NSMAE_NUSC_BOXES_PNG")
    if png:
        draw_boxes(s, proj, Path(png))


@need_demo
def test_image_size_reads_headers():
    import cv2

    for name in ("CAM_FRONT", "CAM_BACK"):
        path = next(DEMO.glob(f"*__{name}__*.jpg"))
        h, w = cv2.imread(str(path)).shape[:2]
        assert image_size(path) == (w, h) == (1600, 900)
    with pytest.raises(DataError, match="does not exist"):
        image_size(DEMO / "nope.jpg")
    with pytest.raises(DataError, match="not a PNG or JPEG"):
        image_size(DEMO_INFO)


def draw_boxes(info: dict, proj: dict, out: Path) -> None:
    """A 2 x 3 mosaic of the six demo images with the converted boxes' edges drawn in (for looking at)."""
    import cv2

    tiles = []
    boxes = np.array(info["annos"]["gt_boxes"])
    edges = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    for name in ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"):
        c = info["cameras"][name]
        img = cv2.imread(str(DEMO / c["path"]))
        l2c = np.linalg.inv(np.array(c["cam2lidar"]))
        for k, _ in proj[name]:
            p = corners(boxes[k]) @ l2c[:3, :3].T + l2c[:3, 3]
            uv = (p @ np.array(c["cam_intrinsic"]).T)[:, :2] / p[:, 2:]
            colour = (0, 200, 0) if info["annos"]["gt_names"][k] == "car" else (0, 80, 255)
            for i, j in edges:
                cv2.line(img, tuple(int(v) for v in uv[i]), tuple(int(v) for v in uv[j]), colour, 2, cv2.LINE_AA)
            front = uv[[1, 3, 5, 7]].mean(0)  # the +x (heading) face
            cv2.circle(img, tuple(int(v) for v in front), 4, (0, 0, 255), -1)
        cv2.putText(img, name, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
        tiles.append(cv2.resize(img, (800, 450)))
    mosaic = np.concatenate([np.concatenate(tiles[:3], 1), np.concatenate(tiles[3:], 1)], 0)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), mosaic)


def test_demo_converter_errors(tmp_path):
    bad = tmp_path / "x.pkl.json"
    bad.write_text(json.dumps({"infos": []}))
    with pytest.raises(DataError, match="mmdet3d v1.1"):
        convert_mmdet3d_info_json(bad)
    with pytest.raises(DataError, match="does not exist"):
        convert_mmdet3d_info_json(tmp_path / "none.pkl.json")


def test_written_release_roundtrips_through_write_infos(release, tmp_path):
    _, _, train, _, _ = release
    write_infos(tmp_path / "again.json", train)
    assert load_infos(tmp_path / "again.json") == train
