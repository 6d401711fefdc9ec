"""LoadPoints on ``.pcd`` / ``.ply`` files (open3d tensor IO) and the keyframe ``lidar.sensor2lidar``.

References: the PCD files parsed here by hand with NumPy (header + binary body, as their SOURCE.md
describes), and PLY / PCD files written byte by byte in the tests."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from nsmae.datasets import MultiModalDataset
from nsmae.datasets.infos import write_infos
from nsmae.errors import DataError
from nsmae.pipelines import LoadPoints
from nsmae.pipelines.loading import point_file_features, read_point_file

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
SCANS = DATA / "velodyne_scans_pcd"


def _scan(name: str) -> Path:
    path = SCANS / name
    if not path.is_file():
        pytest.skip(f"shared data {path} is not available")
    return path


def _parse_pcd(path: Path) -> tuple[dict[str, str], np.ndarray]:
    """Independent reader of a binary PCD v0.7 file: header fields and the (N, F) float32 body."""
    raw = path.read_bytes()
    header, pos = {}, 0
    while True:
        end = raw.index(b"\n", pos)
        key, _, value = raw[pos:end].decode("ascii").partition(" ")
        pos = end + 1
        header[key] = value
        if key == "DATA":
            break
    assert header["DATA"] == "binary" and set(header["TYPE"].split()) == {"F"} and set(header["SIZE"].split()) == {"4"}
    n, fields = int(header["POINTS"]), header["FIELDS"].split()
    body = np.frombuffer(raw[pos:], dtype="<f4")
    assert body.size == n * len(fields)  # SOURCE.md: no trailing bytes
    return header, body.reshape(n, len(fields))


def _results(path: Path, features, **extra) -> dict:
    return {"sample_idx": 3, "sample_token": "tok3", "timestamp": 0.0, "lidar_path": str(path),
            "num_features": len(features), "point_features": list(features), "intensity_range": (0.0, 255.0),
            "sweeps": [], **extra}


def _rz(yaw: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


# -------------------------------------------------------------------------------------------- PCD / PLY
@pytest.mark.parametrize("name", ["251370668.pcd", "251371071.pcd"])
def test_pcd_scan_matches_a_numpy_parse(name):
    path = _scan(name)
    header, ref = _parse_pcd(path)
    assert header["FIELDS"].split() == ["x", "y", "z", "intensity"]
    assert point_file_features(path) == ["x", "y", "z", "intensity"]
    out = LoadPoints(time_lag=False)(_results(path, ["x", "y", "z", "intensity"]))
    assert out["num_nonfinite_points"] == 0 and out["point_features"] == ["x", "y", "z", "intensity"]
    np.testing.assert_array_equal(out["points"], ref)
    assert len(ref) == {"251370668.pcd": 69088, "251371071.pcd": 69792}[name]  # SOURCE.md
    # a column order of the caller's choosing, and normalised intensity (0-255 here)
    out = LoadPoints(time_lag=False, normalize_intensity=True)(_results(path, ["x", "y", "z", "intensity"]))
    np.testing.assert_allclose(out["points"][:, 3], ref[:, 3] / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(read_point_file(path, features=["x", "y", "z", "intensity"])[:, [0, 3]],
                                  ref[:, [0, 3]])


def test_pcd_missing_attribute_names_file_and_attributes():
    path = _scan("251370668.pcd")
    with pytest.raises(DataError, match=r"sample 'tok3' .*lidar point file .*251370668\.pcd has no attribute "
                                        r"\['ring'\] .*it has \['x', 'y', 'z', 'intensity'\]"):
        LoadPoints()(_results(path, ["x", "y", "z", "intensity", "ring"]))


def _write_ply(path: Path, rows: np.ndarray) -> None:
    """A binary little-endian PLY written by hand: float x y z intensity, uint16 ring, double t.

    (open3d 0.20's PLY reader knows the sized type names and uchar / int / float / double, but skips
    ``ushort``, ``short``, ``char`` and ``uint`` properties with a warning.)
    """
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by the nsmae test\n"
              f"element vertex {len(rows)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float intensity\nproperty uint16 ring\nproperty double t\nend_header\n")
    body = np.zeros(len(rows), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                      ("ring", "<u2"), ("t", "<f8")])
    for i, k in enumerate(body.dtype.names):
        body[k] = rows[:, i]
    path.write_bytes(header.encode("ascii") + body.tobytes())


def test_ply_with_extra_attributes(tmp_path):
    rng = np.random.default_rng(0)
    rows = np.c_[rng.uniform(-30, 30, (200, 3)), rng.uniform(0, 1, 200), rng.integers(0, 32, 200),
                 rng.uniform(-0.1, 0.0, 200)]
    rows[5, 1] = np.nan  # dropped and counted
    path = tmp_path / "scan.PLY"  # the extension in any case
    _write_ply(path, rows)
    assert point_file_features(path) == ["x", "y", "z", "intensity", "ring", "t"]
    feats = ["x", "y", "z", "t", "ring", "intensity"]  # the info's order, not the file's
    out = LoadPoints(time_lag=True)(_results(path, feats))
    assert out["point_features"] == feats + ["time_lag"] and out["num_nonfinite_points"] == 1
    keep = np.ones(200, bool)
    keep[5] = False
    np.testing.assert_array_equal(out["points"][:, :6], rows[keep][:, [0, 1, 2, 5, 4, 3]].astype(np.float32))
    out = LoadPoints(use_dims=[0, 1, 2, 5], time_lag=False)(_results(path, feats))
    np.testing.assert_array_equal(out["points"], rows[keep][:, [0, 1, 2, 3]].astype(np.float32))


def test_ascii_pcd_with_integer_ring(tmp_path):
    path = tmp_path / "a.pcd"
    path.write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\n"
                    "COUNT 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
                    "1.5 2 3 40 7\n-1 -2 -3 0 31\n0.25 0 0 255 0\n")
    out = LoadPoints(time_lag=False)(_results(path, ["x", "y", "z", "intensity", "ring"]))
    np.testing.assert_array_equal(out["points"], [[1.5, 2, 3, 40, 7], [-1, -2, -3, 0, 31], [0.25, 0, 0, 255, 0]])


def test_unreadable_and_missing_point_clouds(tmp_path):
    bad = tmp_path / "bad.pcd"
    bad.write_text("not a point cloud\n")
    with pytest.raises(DataError, match=r"sample 'tok3' .*bad\.pcd cannot be read: open3d found no points"):
        LoadPoints()(_results(bad, ["x", "y", "z"]))
    with pytest.raises(DataError, match=r"sample 'tok3' .*lidar point file .*gone\.ply does not exist"):
        LoadPoints()(_results(tmp_path / "gone.ply", ["x", "y", "z"]))
    empty_bin = tmp_path / "empty.bin"
    empty_bin.write_bytes(b"")
    with pytest.raises(DataError, match=r"empty\.bin: a raw \.bin file needs num_features"):
        read_point_file(empty_bin)
    assert read_point_file(empty_bin, num_features=4).shape == (0, 4)


# ------------------------------------------------------------------------------------- sensor2lidar
def test_keyframe_sensor2lidar_maps_a_rotated_copy_back(tmp_path):
    _, ref = _parse_pcd(_scan("251370668.pcd"))
    # a nuScenes-like sensor (x right, y forward): lidar = Rz(+90 deg) @ sensor, mounted 1.8 m up
    sensor2lidar = _rz(math.pi / 2, (0.9, 0.0, 1.8))
    lidar2sensor = np.linalg.inv(sensor2lidar)
    raw = ref.astype(np.float64).copy()
    raw[:, :3] = raw[:, :3] @ lidar2sensor[:3, :3].T + lidar2sensor[:3, 3]
    path = tmp_path / "rotated.bin"
    raw.astype("<f4").tofile(path)
    sweep = tmp_path / "sweep.bin"
    ref[:10].astype("<f4").tofile(sweep)  # already in the keyframe lidar frame
    res = _results(path, ["x", "y", "z", "intensity"], lidar_sensor2lidar=sensor2lidar,
                   sweeps=[{"path": str(sweep), "timestamp": -0.05, "sensor2lidar": np.eye(4)}])
    out = LoadPoints(time_lag=False)(res)
    np.testing.assert_allclose(out["points"][: len(ref), :3], ref[:, :3], atol=2e-5)
    np.testing.assert_array_equal(out["points"][: len(ref), 3], ref[:, 3])
    np.testing.assert_array_equal(out["points"][len(ref):], ref[:10])  # the sweep keeps its own sensor2lidar
    # without the key the raw sensor frame comes out unchanged
    del res["lidar_sensor2lidar"]
    np.testing.assert_array_equal(LoadPoints(max_sweeps=0, time_lag=False)(res)["points"], raw.astype(np.float32))
    with pytest.raises(DataError, match="lidar_sensor2lidar must be a 4x4 matrix"):
        LoadPoints()({**res, "lidar_sensor2lidar": np.eye(3)})


def test_dataset_threads_lidar_sensor2lidar(tmp_path):
    _, ref = _parse_pcd(_scan("251371071.pcd"))
    sensor2lidar = _rz(-math.pi / 2, (0.0, 0.5, 1.9))
    inv = np.linalg.inv(sensor2lidar)
    raw = ref.astype(np.float64).copy()
    raw[:, :3] = raw[:, :3] @ inv[:3, :3].T + inv[:3, 3]
    (tmp_path / "lidar").mkdir()
    raw.astype("<f4").tofile(tmp_path / "lidar" / "a.bin")
    ref.astype("<f4").tofile(tmp_path / "lidar" / "b.bin")

    def sample(i, name, extra):
        return {"sample_idx": i, "token": name, "scene_token": "s", "frame_idx": i, "timestamp": float(i),
                "ego2global": np.eye(4), "lidar": {"path": f"lidar/{name}.bin", "num_features": 4,
                                                   "lidar2ego": np.eye(4), **extra},
                "sweeps": [], "cameras": {}}

    infos = {"metainfo": {"version": "1.0", "dataset": "test", "classes": ["car"], "map_layers": [],
                          "point_features": ["x", "y", "z", "intensity"], "intensity_range": [0.0, 255.0],
                          "cameras": [], "split": "val"},
             "data_list": [sample(0, "a", {"sensor2lidar": sensor2lidar}), sample(1, "b", {})]}
    write_infos(tmp_path / "infos_val.json", infos)
    ds = MultiModalDataset(tmp_path, "infos_val.json", pipeline=[LoadPoints(time_lag=False)], test_mode=True)
    np.testing.assert_allclose(ds[0]["points"][:, :3], ref[:, :3], atol=2e-5)
    np.testing.assert_array_equal(ds[1]["lidar_sensor2lidar"], np.eye(4))  # absent: identity
    np.testing.assert_array_equal(ds[1]["points"], ref)
