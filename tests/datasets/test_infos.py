"""The info-file validator (docs/dataset_format.md): every malformed field is named by its JSON path."""

from __future__ import annotations

import copy
import json
import math
import os
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nsmae.datasets.infos import KITTI_CALIB_SHAPES, load_infos, resolve_path, validate_infos, write_infos
from nsmae.errors import DataError
from nsmae.structures import CLASSES, MAP_LAYERS


def _rigid(yaw: float = 0.0, t=(0.0, 0.0, 0.0)) -> list:
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, -s, 0.0, t[0]], [s, c, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]], [0.0, 0.0, 0.0, 1.0]]


def _cam2lidar_front() -> list:
    # camera z (optical axis) = lidar x, camera x = -lidar y, camera y = -lidar z
    return [[0.0, 0.0, 1.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.2], [0.0, 0.0, 0.0, 1.0]]


def valid_infos() -> dict:
    k = [[100.0, 0.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]
    samples = []
    for i in range(2):
        tok = f"s0_f{i}"
        cams = {
            name: {"path": f"samples/{name}/{tok}.png", "width": 128, "height": 64, "cam_intrinsic": k,
                   "cam2lidar": _cam2lidar_front(), "cam2ego": _cam2lidar_front(), "timestamp": 0.1 * i}
            for name in ("CAM_FRONT", "CAM_LEFT")
        }
        samples.append({
            "sample_idx": i, "token": tok, "scene_token": "s0", "frame_idx": i, "timestamp": 0.1 * i,
            "ego2global": _rigid(0.3, (10.0, 5.0, 0.0)),
            "lidar": {"path": f"samples/LIDAR_TOP/{tok}.bin", "num_features": 5, "lidar2ego": _rigid(0.0, (1, 0, 1.8))},
            "sweeps": [{"path": f"sweeps/LIDAR_TOP/{tok}_a.bin", "timestamp": 0.1 * i - 0.05,
                        "sensor2lidar": _rigid(0.01, (0.4, 0.0, 0.0))}],
            "cameras": cams,
            "annos": {"gt_boxes": [[5.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.1], [8.0, -2.0, 0.2, 0.6, 0.6, 1.7, -3.0]],
                      "gt_velocity": [[1.0, 0.0], [None, None]], "gt_names": ["car", "pedestrian"],
                      "gt_attrs": ["vehicle.moving", ""], "num_lidar_pts": [40, 3],
                      "instance_ids": ["s0_o1", "s0_o2"]},
            "map": {"path": f"maps/{tok}.npz", "range": [-10.0, -10.0, 10.0, 10.0], "resolution": 0.5},
        })
    return {
        "metainfo": {"version": "1.0", "dataset": "test", "classes": list(CLASSES), "map_layers": list(MAP_LAYERS),
                     "point_features": ["x", "y", "z", "intensity", "ring"], "intensity_range": [0.0, 1.0],
                     "conventions": "lidar x forward", "cameras": ["CAM_FRONT", "CAM_LEFT"], "split": "train"},
        "data_list": samples,
    }


def _write(tmp_path, infos, name="infos_train.json"):
    path = tmp_path / name
    path.write_text(json.dumps(infos))
    return path


def test_valid_file_loads(tmp_path):
    infos = load_infos(_write(tmp_path, valid_infos()))
    assert len(infos["data_list"]) == 2
    assert infos["data_list"][0]["annos"]["gt_velocity"][1] == [None, None]  # unknown velocity is allowed


def _set(path):
    """A mutation that sets the value at a dotted / indexed path (a callable value is applied to the old one)."""

    def mutate(infos, value):
        obj = infos
        keys = path.replace("[", ".").replace("]", "").split(".")
        for k in keys[:-1]:
            obj = obj[int(k)] if isinstance(obj, list) else obj[k]
        last = int(keys[-1]) if isinstance(obj, list) else keys[-1]
        if value is _DELETE:
            del obj[last]
        else:
            obj[last] = value(obj[last]) if callable(value) else value

    return mutate


_DELETE = object()
_BAD = [
    ("data_list.1.cameras.CAM_FRONT.cam_intrinsic", [[100.0, 0.0], [0.0, 100.0], [0.0, 0.0]],
     r"data_list\[1\]\.cameras\.CAM_FRONT\.cam_intrinsic: expected a 3x3 matrix"),
    ("data_list.0.cameras.CAM_LEFT.cam_intrinsic", [[-100.0, 0.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]],
     r"data_list\[0\]\.cameras\.CAM_LEFT\.cam_intrinsic: expected a 3x3 camera matrix .* fx, fy > 0"),
    ("data_list.0.ego2global", lambda m: [[2 * v for v in row] for row in m[:3]] + [m[3]],
     r"data_list\[0\]\.ego2global: expected a 4x4 rigid transform whose 3x3 rotation"),
    ("data_list.1.lidar.lidar2ego", lambda m: m[:3] + [[0.0, 0.0, 1.0, 1.0]],
     r"data_list\[1\]\.lidar\.lidar2ego: expected a 4x4 rigid transform with last row"),
    ("data_list.0.sweeps.0.sensor2lidar", "eye",
     r"data_list\[0\]\.sweeps\[0\]\.sensor2lidar: expected a 4x4 matrix"),
    ("data_list.0.lidar.path", _DELETE, r"data_list\[0\]\.lidar\.path is missing"),
    ("data_list.1.lidar.num_features", 4, r"data_list\[1\]\.lidar\.num_features: expected 5"),
    ("data_list.0.annos.gt_boxes.1", [8.0, -2.0, 0.2, 0.6, 0.6, 1.7],
     r"data_list\[0\]\.annos\.gt_boxes\[1\]: expected 7 finite numbers"),
    ("data_list.0.annos.gt_boxes.0", [5.0, 1.0, 0.0, 0.0, 2.0, 1.5, 0.1],
     r"data_list\[0\]\.annos\.gt_boxes\[0\]: expected sizes dx, dy, dz > 0"),
    ("data_list.1.annos.gt_velocity.0", [1.0, "fast"], r"data_list\[1\]\.annos\.gt_velocity\[0\]: expected 2 finite"),
    ("data_list.1.annos.gt_names", ["car"], r"data_list\[1\]\.annos\.gt_names: expected 2 entries"),
    ("data_list.0.annos.gt_names.1", "unicorn",
     r"data_list\[0\]\.annos\.gt_names\[1\]: expected one of metainfo.classes"),
    ("data_list.0.annos.gt_attrs.0", "vehicle.flying", r"data_list\[0\]\.annos\.gt_attrs\[0\]: expected ''"),
    ("data_list.0.annos.num_lidar_pts.1", -1, r"data_list\[0\]\.annos\.num_lidar_pts\[1\]: expected an integer"),
    ("data_list.0.annos.num_lidar_pts.1", 2.5, r"data_list\[0\]\.annos\.num_lidar_pts\[1\]: expected an integer"),
    ("data_list.1.annos.instance_ids", _DELETE, r"data_list\[1\]\.annos\.instance_ids is missing"),
    ("data_list.1.cameras.CAM_LEFT", _DELETE, r"data_list\[1\]\.cameras\.CAM_LEFT is missing"),
    ("data_list.1.cameras.CAM_BACK", {}, r"data_list\[1\]\.cameras\.CAM_BACK: expected only cameras listed"),
    ("data_list.0.cameras.CAM_FRONT.width", 0, r"data_list\[0\]\.cameras\.CAM_FRONT\.width: expected an integer >= 1"),
    ("data_list.0.cameras.CAM_FRONT.path", "/etc/passwd",
     r"data_list\[0\]\.cameras\.CAM_FRONT\.path: expected a path relative .*absolute paths are refused"),
    ("data_list.1.sweeps.0.path", "sweeps/../../outside.bin", r"data_list\[1\]\.sweeps\[0\]\.path: .*'\.\.'"),
    ("data_list.0.sweeps", lambda s: s + [{"path": "sweeps/x.bin", "timestamp": 1.0, "sensor2lidar": _rigid()}],
     r"data_list\[0\]\.sweeps\[1\]\.timestamp: expected sweeps newest first"),
    ("data_list.1.token", "s0_f0", r"data_list\[1\]\.token: expected a token unique within the file"),
    ("data_list.1.sample_idx", True, r"data_list\[1\]\.sample_idx: expected an integer"),
    ("data_list.1.frame_idx", -1, r"data_list\[1\]\.frame_idx: expected an integer >= 0"),
    ("data_list.0.timestamp", "noon", r"data_list\[0\]\.timestamp: expected a finite number"),
    ("data_list.0.map.range", [10.0, -10.0, -10.0, 10.0], r"data_list\[0\]\.map\.range: expected x_min < x_max"),
    ("data_list.0.map.resolution", 0, r"data_list\[0\]\.map\.resolution: expected a finite number > 0"),
    ("metainfo.version", "0.9", r"metainfo\.version: expected a supported format version"),
    ("metainfo.point_features", ["y", "x", "z", "intensity", "ring"], r"metainfo\.point_features: expected a list "
                                                                       r"starting with 'x', 'y', 'z'"),
    ("metainfo.classes", ["car", "car"], r"metainfo\.classes: expected unique names"),
    ("metainfo.intensity_range", [1.0, 0.0], r"metainfo\.intensity_range: expected lo < hi"),
    ("metainfo.cameras", _DELETE, r"metainfo\.cameras is missing"),
    ("data_list", {}, r"data_list: expected a list"),
]


@pytest.mark.parametrize("path, value, match", _BAD, ids=[f"{p}-{i}" for i, (p, _, _) in enumerate(_BAD)])
def test_malformed_field_is_named(tmp_path, path, value, match):
    infos = valid_infos()
    _set(path)(infos, value)
    file = _write(tmp_path, infos)
    with pytest.raises(DataError, match=match) as err:
        load_infos(file)
    assert str(file) in str(err.value)  # the message names the file


def test_not_json_and_missing_file(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"metainfo": {"version": "1.0",\n "dataset": }')
    with pytest.raises(DataError, match=r"broken\.json is not valid JSON: .* line 2"):
        load_infos(bad)
    with pytest.raises(DataError, match=r"nope\.json does not exist"):
        load_infos(tmp_path / "nope.json")


def test_samples_without_annos_or_map_are_valid():
    infos = valid_infos()
    for s in infos["data_list"]:
        del s["annos"], s["map"]
    s0 = infos["data_list"][0]
    s0["sweeps"] = []
    validate_infos(infos, "x.json")
    infos["data_list"][1]["annos"] = {"gt_boxes": [], "gt_velocity": [], "gt_names": [], "gt_attrs": [],
                                      "num_lidar_pts": [], "instance_ids": []}
    validate_infos(infos, "x.json")


def test_write_infos_round_trip_and_refusal(tmp_path):
    infos = valid_infos()
    infos["data_list"][0]["annos"]["gt_velocity"] = np.array([[1.0, 0.0], [np.nan, np.nan]])
    path = tmp_path / "out.json"
    write_infos(path, infos)
    back = load_infos(path)
    assert back["data_list"][0]["annos"]["gt_velocity"] == [[1.0, 0.0], [None, None]]
    broken = copy.deepcopy(valid_infos())
    broken["data_list"][0]["annos"]["gt_names"][0] = "spaceship"
    with pytest.raises(DataError, match=r"gt_names\[0\]"):
        write_infos(tmp_path / "bad.json", broken)
    assert not (tmp_path / "bad.json").exists()


def test_resolve_path_refuses_escapes(tmp_path):
    root = tmp_path / "root"
    (root / "samples").mkdir(parents=True)
    (root / "samples" / "a.bin").write_bytes(b"")
    outside = tmp_path / "secret.bin"
    outside.write_bytes(b"")
    os.symlink(outside, root / "samples" / "leak.bin")
    os.symlink(root / "samples" / "a.bin", root / "samples" / "alias.bin")
    assert resolve_path(root, "samples/a.bin") == (root / "samples" / "a.bin").resolve()
    assert resolve_path(root, "samples/alias.bin") == (root / "samples" / "a.bin").resolve()  # inside: fine
    with pytest.raises(DataError, match=r"infos\.json: field data_list\[2\]\.lidar\.path: 'samples/leak\.bin' "
                                         r"resolves to .*outside the data root"):
        resolve_path(root, "samples/leak.bin", "infos.json", "data_list[2].lidar.path")
    with pytest.raises(DataError, match=r"field f: '/etc/hosts' is not a path relative to the data root: absolute"):
        resolve_path(root, "/etc/hosts", "infos.json", "f")
    with pytest.raises(DataError, match=r"'\.\.' components are refused"):
        resolve_path(root, "samples/../../secret.bin", "infos.json", "f")


# ------------------------------------------------------------------------------------------------ KITTI
# Calibration of KITTI training frame 000000 (kitti_object_3frames/training/calib/000000.txt), P0 / P2 / R0_rect /
# Tr_velo_to_cam / Tr_imu_to_velo as the file has them.
_P0 = [[707.0493, 0.0, 604.0814, 0.0], [0.0, 707.0493, 180.5066, 0.0], [0.0, 0.0, 1.0, 0.0]]
_P2 = [[707.0493, 0.0, 604.0814, 45.75831], [0.0, 707.0493, 180.5066, -0.3454157], [0.0, 0.0, 1.0, 0.004981016]]
_R0 = [[0.9999128, 0.01009263, -0.008511932], [-0.01012729, 0.9999406, -0.004037671],
       [0.008470675, 0.004123522, 0.9999556]]
_TR_VELO = [[0.006927964, -0.9999722, -0.002757829, -0.02457729], [-0.001162982, 0.002749836, -0.9999955, -0.06127237],
            [0.9999753, 0.006931141, -0.001143899, -0.3321029]]
_TR_IMU = [[0.9999976, 0.0007553071, -0.002035826, -0.8086759], [-0.0007854027, 0.9998898, -0.01482298, 0.3195559],
           [0.002024406, 0.01482454, 0.9998881, -0.7997231]]


def valid_kitti_infos() -> dict:
    """Two KITTI frames as the converter writes them: a labelled one (Car, DontCare, Pedestrian; the DontCare line
    with KITTI's -1 / -10 / -1000 fill values) and an unlabelled test frame whose calibration has only the three
    required matrices."""
    k = [row[:3] for row in _P2]
    eye = _rigid()
    samples = []
    for i, frame in enumerate(("000000", "000007")):
        samples.append({
            "sample_idx": int(frame), "token": frame, "scene_token": frame, "frame_idx": 0, "timestamp": 0.0,
            "ego2global": eye,
            "lidar": {"path": f"training/velodyne/{frame}.bin", "num_features": 4, "lidar2ego": eye,
                      "sensor2lidar": eye},
            "sweeps": [],
            "cameras": {"CAM2": {"path": f"training/image_2/{frame}.png", "width": 1242, "height": 375,
                                 "cam_intrinsic": k, "cam2lidar": _cam2lidar_front(), "cam2ego": _cam2lidar_front(),
                                 "timestamp": 0.0}},
            "kitti_calib": ({"P0": _P0, "P1": _P0, "P2": _P2, "P3": _P2, "R0_rect": _R0, "Tr_velo_to_cam": _TR_VELO,
                             "Tr_imu_to_velo": _TR_IMU} if i == 0 else
                            {"P2": _P2, "R0_rect": _R0, "Tr_velo_to_cam": _TR_VELO}),
        })
    samples[0]["annos"] = {
        "gt_boxes": [[20.3, -0.4, -0.9, 3.9, 1.6, 1.5, 0.0], [12.3, -3.0, -0.7, 0.8, 0.6, 1.8, -1.67]],
        "gt_velocity": [[None, None], [None, None]], "gt_names": ["Car", "Pedestrian"], "gt_attrs": ["", ""],
        "num_lidar_pts": [250, 40], "instance_ids": ["000000_0", "000000_2"],
        "kitti": {
            "name": ["Car", "DontCare", "Pedestrian"],
            "truncated": [0.0, -1, 0.0],
            "occluded": [0, -1, 1],
            "alpha": [-1.57, -10, 0.2],
            "bbox": [[600.0, 170.0, 700.0, 230.0], [503.89, 169.71, 590.61, 190.13], [700.0, 150.0, 730.0, 180.0]],
            "dimensions": [[1.5, 1.6, 3.9], [-1, -1, -1], [1.8, 0.6, 0.8]],
            "location": [[0.5, 1.7, 20.0], [-1000, -1000, -1000], [3.0, 1.6, 12.0]],
            "rotation_y": [-1.57, -10, 0.1],
            "difficulty": [0, -1, 1],  # 60 px visible: easy; DontCare: none; 30 px, occlusion 1: moderate
            "box_index": [0, -1, 1],
        },
    }
    return {
        "metainfo": {"version": "1.0", "dataset": "kitti", "classes": ["Car", "Pedestrian", "Cyclist"],
                     "map_layers": [], "point_features": ["x", "y", "z", "intensity"], "intensity_range": [0.0, 1.0],
                     "conventions": "lidar x forward", "cameras": ["CAM2"], "split": "train", "reduced": False},
        "data_list": samples,
    }


def test_valid_kitti_file_loads(tmp_path):
    infos = load_infos(_write(tmp_path, valid_kitti_infos()))
    assert infos["data_list"][0]["annos"]["kitti"]["box_index"] == [0, -1, 1]
    infos["metainfo"]["reduced"] = True
    validate_infos(infos, "k.json")
    del infos["metainfo"]["reduced"]  # optional
    validate_infos(infos, "k.json")
    # an empty label file: every annos.kitti list empty
    s = infos["data_list"][0]
    s["annos"] = {"gt_boxes": [], "gt_velocity": [], "gt_names": [], "gt_attrs": [], "num_lidar_pts": [],
                  "instance_ids": [], "kitti": {k: [] for k in s["annos"]["kitti"]}}
    validate_infos(infos, "k.json")


def _scaled(m):
    return [[2 * v for v in row] for row in m]


_K = "data_list.0.annos.kitti"
_BAD_KITTI = [
    (f"{_K}.name.1", 3, r"data_list\[0\]\.annos\.kitti\.name\[1\]: expected a non-empty string"),
    (f"{_K}.name", _DELETE, r"data_list\[0\]\.annos\.kitti\.name is missing"),
    (f"{_K}.truncated.0", "0", r"data_list\[0\]\.annos\.kitti\.truncated\[0\]: expected a finite number"),
    (f"{_K}.alpha", lambda a: a[:2], r"data_list\[0\]\.annos\.kitti\.alpha: expected 3 entries .*got 2"),
    (f"{_K}.rotation_y.2", None, r"data_list\[0\]\.annos\.kitti\.rotation_y\[2\]: expected a finite number"),
    (f"{_K}.occluded.2", 1.0, r"data_list\[0\]\.annos\.kitti\.occluded\[2\]: expected an integer"),
    (f"{_K}.occluded.0", True, r"data_list\[0\]\.annos\.kitti\.occluded\[0\]: expected an integer"),
    (f"{_K}.bbox.1", [1.0, 2.0, 3.0], r"data_list\[0\]\.annos\.kitti\.bbox\[1\]: expected 4 finite numbers"),
    (f"{_K}.dimensions.0", [1.5, 1.6, float("nan")],
     r"data_list\[0\]\.annos\.kitti\.dimensions\[0\]: expected 3 finite numbers"),
    (f"{_K}.location.2", [3.0, 1.6], r"data_list\[0\]\.annos\.kitti\.location\[2\]: expected 3 finite numbers"),
    (f"{_K}.location", lambda rows: rows + [[0.0, 0.0, 0.0]], r"annos\.kitti\.location: expected 3 entries"),
    (f"{_K}.difficulty.1", 3, r"data_list\[0\]\.annos\.kitti\.difficulty\[1\]: expected one of \[-1, 0, 1, 2\]"),
    (f"{_K}.difficulty.0", 0.0, r"data_list\[0\]\.annos\.kitti\.difficulty\[0\]: expected an integer"),
    (f"{_K}.difficulty", _DELETE, r"data_list\[0\]\.annos\.kitti\.difficulty is missing"),
    (f"{_K}.box_index.2", 2, r"data_list\[0\]\.annos\.kitti\.box_index\[2\]: expected an integer in \[-1, 2\)"),
    (f"{_K}.box_index.1", -2, r"data_list\[0\]\.annos\.kitti\.box_index\[1\]: expected an integer in \[-1, 2\)"),
    (f"{_K}.box_index", [0, -1, 0], r"data_list\[0\]\.annos\.kitti\.box_index\[2\]: expected each row of "
                                    r"annos\.gt_boxes named by at most one label line .*box_index\[0\]"),
    (f"{_K}.box_index", [1, -1, 0], r"data_list\[0\]\.annos\.kitti\.name\[0\]: expected the name of "
                                    r"annos\.gt_names\[1\] \('Pedestrian'"),
    (_K, [], r"data_list\[0\]\.annos\.kitti: expected an object"),
    ("data_list.0.kitti_calib.P2", lambda m: [row[:3] for row in m],
     r"data_list\[0\]\.kitti_calib\.P2: expected a 3x4 matrix"),
    ("data_list.0.kitti_calib.P2", lambda m: m[:2] + [[0.0, 0.0, 2.0, 0.005]],
     r"data_list\[0\]\.kitti_calib\.P2: expected a rectified KITTI projection"),
    ("data_list.1.kitti_calib.P2", lambda m: [[-v for v in m[0]]] + m[1:],
     r"data_list\[1\]\.kitti_calib\.P2: expected a rectified KITTI projection .*fx, fy > 0"),
    ("data_list.1.kitti_calib.R0_rect", _DELETE, r"data_list\[1\]\.kitti_calib\.R0_rect is missing"),
    ("data_list.0.kitti_calib.R0_rect", _scaled, r"data_list\[0\]\.kitti_calib\.R0_rect: expected a 3x3 rotation"),
    ("data_list.1.kitti_calib.Tr_velo_to_cam", _scaled,
     r"data_list\[1\]\.kitti_calib\.Tr_velo_to_cam: expected a 3x4 rigid transform"),
    ("data_list.0.kitti_calib.Tr_imu_to_velo", lambda m: m + [[0.0, 0.0, 0.0, 1.0]],
     r"data_list\[0\]\.kitti_calib\.Tr_imu_to_velo: expected a 3x4 matrix"),
    ("data_list.0.kitti_calib.P0", lambda m: [[m[0][0], "x", *m[0][2:]]] + m[1:],
     r"data_list\[0\]\.kitti_calib\.P0: expected a 3x4 matrix .*element \[0\]\[1\]"),
    ("data_list.0.kitti_calib", "calib.txt", r"data_list\[0\]\.kitti_calib: expected an object"),
    ("metainfo.reduced", "yes", r"metainfo\.reduced: expected a boolean"),
    ("metainfo.reduced", 1, r"metainfo\.reduced: expected a boolean"),
]


@pytest.mark.parametrize("path, value, match", _BAD_KITTI, ids=[f"{p}-{i}" for i, (p, _, _) in enumerate(_BAD_KITTI)])
def test_malformed_kitti_field_is_named(tmp_path, path, value, match):
    infos = valid_kitti_infos()
    _set(path)(infos, value)
    file = _write(tmp_path, infos)
    with pytest.raises(DataError, match=match) as err:
        load_infos(file)
    assert str(file) in str(err.value)


def test_kitti_calib_keys_are_the_converters():
    from nsmae.datasets.converters.kitti import CALIB_KEYS

    assert KITTI_CALIB_SHAPES == CALIB_KEYS


def test_real_kitti_infos_validate_and_bad_fields_are_named(tmp_path):
    """The converter's infos of the three real KITTI frames validate (write_infos checked them); broken copies
    are refused with the real sample's JSON path."""
    from nsmae.datasets.converters.kitti import convert_kitti

    kitti = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti_object_3frames"
    if not kitti.is_dir():
        pytest.skip(f"shared data {kitti} is not available")
    convert_kitti(kitti, tmp_path, progress=False)
    infos = load_infos(tmp_path / "infos_train.json")
    s1 = infos["data_list"][1]
    assert s1["token"] == "000001" and len(s1["annos"]["kitti"]["name"]) == 7 and len(s1["annos"]["gt_names"]) == 2
    assert set(s1["kitti_calib"]) == set(KITTI_CALIB_SHAPES) and infos["metainfo"]["reduced"] is False
    bad = copy.deepcopy(infos)
    bad["data_list"][1]["annos"]["kitti"]["box_index"][1] = 7
    with pytest.raises(DataError, match=r"data_list\[1\]\.annos\.kitti\.box_index\[1\]: expected an integer in "
                                         r"\[-1, 2\)"):
        validate_infos(bad, "real.json")
    bad = copy.deepcopy(infos)
    bad["data_list"][2]["kitti_calib"]["Tr_velo_to_cam"] = _scaled(bad["data_list"][2]["kitti_calib"]
                                                                   ["Tr_velo_to_cam"])
    with pytest.raises(DataError, match=r"data_list\[2\]\.kitti_calib\.Tr_velo_to_cam: expected a 3x4 rigid"):
        validate_infos(bad, "real.json")


# ------------------------------------------------------------------------------------------- recorded point counts
def test_optional_point_counts():
    infos = valid_infos()
    infos["data_list"][0]["lidar"]["num_points"] = 34688
    infos["data_list"][0]["sweeps"][0]["num_points"] = 0
    validate_infos(infos, "x.json")
    infos["data_list"][0]["lidar"]["num_points"] = 3.0
    with pytest.raises(DataError, match=r"x\.json: field data_list\[0\]\.lidar\.num_points: expected an integer >= 0 "
                                        r"\(the rows of the point file\), got the number 3\.0"):
        validate_infos(infos, "x.json")
    infos["data_list"][0]["lidar"]["num_points"] = 1
    infos["data_list"][0]["sweeps"][0]["num_points"] = -1
    with pytest.raises(DataError, match=r"field data_list\[0\]\.sweeps\[0\]\.num_points: expected an integer >= 0"):
        validate_infos(infos, "x.json")


# ----------------------------------------------------------------------------------------------------- fuzzing
FUZZ = settings(max_examples=int(os.environ.get("NSMAE_FUZZ_EXAMPLES", "40")), deadline=timedelta(seconds=2),
                database=None, suppress_health_check=[HealthCheck.too_slow])

_HUGE = "<an integer of 5001 digits, which json.dumps cannot write>"
_json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.sampled_from([10**400, -(10**400), _HUGE]),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6,
)


def _nodes(obj, path=()):
    """Every (path, value) of a parsed JSON tree, the root included."""
    yield path, obj
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield from _nodes(v, (*path, k))


def _replace(tree, path, value):
    if not path:
        return value
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    if value is _DELETE:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return tree


_mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1, exclude_max=True)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
                                        min_size=1, max_size=4)),
    st.tuples(st.just("type"), st.lists(st.tuples(st.floats(0, 1, exclude_max=True),
                                                  st.one_of(_json_values, st.just(_DELETE))), min_size=1, max_size=3)),
)


@FUZZ
@pytest.mark.fuzz
@given(kitti=st.booleans(), mutation=_mutation)
def test_fuzz_info_loader(tmp_path_factory, kitti, mutation):
    """Truncated, byte-flipped or retyped valid infos load, or fail with a DataError naming the file (and the field
    for a retyped value) -- never a KeyError / TypeError / AttributeError / IndexError / OverflowError traceback."""
    infos = copy.deepcopy(valid_kitti_infos() if kitti else valid_infos())  # they share module-level matrices
    kind, arg = mutation
    if kind == "type":
        for where, value in arg:
            nodes = list(_nodes(infos))
            path, _ = nodes[int(where * len(nodes))]
            if value is _DELETE and not path:
                continue
            infos = _replace(infos, path, value if value is _DELETE else copy.deepcopy(value))
        data = json.dumps(infos).replace(json.dumps(_HUGE), "1" + "0" * 5000).encode()
    else:
        data = bytearray(json.dumps(infos).encode())
        if kind == "truncate":
            data = data[: int(arg * len(data))]
        else:
            for where, mask in arg:
                data[int(where * len(data))] ^= mask
    path = tmp_path_factory.getbasetemp() / "fuzz_infos.json"
    path.write_bytes(bytes(data))
    try:
        out = load_infos(path)
    except DataError as e:
        msg = str(e)
        assert msg.startswith(f"info file {path}"), msg
        if kind == "type" and "cannot be parsed" not in msg:  # a value json.loads refuses has no field name
            assert " field " in msg, msg
    else:
        assert isinstance(out, dict) and isinstance(out["data_list"], list)
