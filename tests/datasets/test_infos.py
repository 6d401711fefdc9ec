"""The info-file validator (docs/dataset_format.md): every malformed field is named by its JSON path."""

from __future__ import annotations

import copy
import json
import math
import os

import numpy as np
import pytest

from nsmae.datasets.infos import load_infos, resolve_path, validate_infos, write_infos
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
