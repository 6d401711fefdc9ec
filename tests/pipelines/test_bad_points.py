"""Bad sensor data follows one policy (docs/dataset_format.md "Bad sensor data"): fault injection and fuzzing.

Structural problems, empty clouds, clouds without a finite point and values outside their column's bound are a
DataError naming the sample, the file and the problem; NaN / inf rows among finite ones are dropped, counted in
``num_nonfinite_points`` and warned about once per kind of file. The property-based tests corrupt valid
``.bin`` / ``.npy`` / ``.pcd`` files at random (truncation, byte flips) and check the outcome against a
straightforward model of the policy: the intact rows, or a DataError -- never another exception.
Examples per property: env ``NSMAE_FUZZ_EXAMPLES`` (default 40).
"""

from __future__ import annotations

import io
import logging
import os
import re
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nsmae.errors import ConfigError, DataError
from nsmae.pipelines import LoadPoints
from nsmae.pipelines import loading as loading_mod
from nsmae.pipelines.loading import OTHER_VALUE_BOUND, POINT_VALUE_BOUNDS, check_points, read_point_file

pytest.importorskip("open3d")  # imported once here, not inside the first timed example

FEATURES = ["x", "y", "z", "intensity", "ring"]
IRANGE = (0.0, 255.0)
FUZZ = settings(max_examples=int(os.environ.get("NSMAE_FUZZ_EXAMPLES", "40")), deadline=timedelta(seconds=2),
                database=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------------------------------------- file writers
def _cloud(n: int, seed: int = 0) -> np.ndarray:
    """n valid points: x, y, z in [-50, 50] m, intensity in the declared [0, 255], ring 0..31."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-50, 50, (n, 3)), rng.uniform(0, 255, n), rng.integers(0, 32, n)].astype(np.float32)


def _npy_bytes(pts: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, pts.astype("<f4"), allow_pickle=False)
    return buf.getvalue()


def _pcd_header(n: int, fields=FEATURES, data: str = "binary") -> bytes:
    k = len(fields)
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(['4'] * k)}\n"
            f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode("ascii")


def _file_bytes(pts: np.ndarray, ext: str) -> tuple[bytes, int]:
    """The bytes of a valid ``ext`` file holding ``pts`` and the length of its header."""
    if ext == ".bin":
        return pts.astype("<f4").tobytes(), 0
    if ext == ".npy":
        raw = _npy_bytes(pts)
        return raw, len(raw) - pts.size * 4
    head = _pcd_header(len(pts))
    return head + pts.astype("<f4").tobytes(), len(head)


def _results(path: Path, **extra) -> dict:
    """A raw sample dict as MultiModalDataset.get_data_info makes it (the keys LoadPoints reads)."""
    return {"sample_idx": 7, "sample_token": "tok7", "timestamp": 10.0, "lidar_path": str(path), "num_features": 5,
            "point_features": list(FEATURES), "intensity_range": IRANGE, "sweeps": [], **extra}


def _write(tmp_path: Path, pts: np.ndarray, ext: str = ".bin", name: str = "key") -> Path:
    path = tmp_path / f"{name}{ext}"
    path.write_bytes(_file_bytes(pts, ext)[0])
    return path


def _raises(match: str, path: Path, results: dict, step: LoadPoints | None = None) -> str:
    """Run LoadPoints, expect a DataError naming the sample, the file and ``match``; return the message."""
    with pytest.raises(DataError) as info:
        (step or LoadPoints(time_lag=False))(results)
    msg = str(info.value)
    assert msg.startswith("sample 'tok7' (sample_idx 7): ") and str(path) in msg, msg
    assert re.search(match, msg), f"{match!r} not in {msg!r}"
    return msg


# ------------------------------------------------------------------------------------------- structural problems
def test_bin_cut_at_a_row_boundary_is_caught_by_the_recorded_count(tmp_path):
    pts = _cloud(10)
    path = _write(tmp_path, pts[:7])  # 7 whole rows: the size is still a multiple of the row size
    # without a recorded count nothing can tell: the 7 intact rows load (the docs say so)
    out = LoadPoints(time_lag=False)(_results(path))
    np.testing.assert_array_equal(out["points"], pts[:7])
    _raises(r"lidar point file .*key\.bin holds 7 points but the info records 10 \(lidar\.num_points\): the file "
            r"is truncated", path, _results(path, lidar_num_points=10))
    assert LoadPoints(time_lag=False)(_results(path, lidar_num_points=7))["points"].shape == (7, 5)


def test_sweep_count_names_the_sweep_field(tmp_path):
    key = _write(tmp_path, _cloud(10))
    sweep = _write(tmp_path, _cloud(4), name="sweep")
    res = _results(key, sweeps=[{"path": str(sweep), "timestamp": 9.95, "sensor2lidar": np.eye(4), "num_points": 5}])
    _raises(r"sweep point file .*sweep\.bin holds 4 points but the info records 5 \(sweeps\[0\]\.num_points\)",
            sweep, res)
    res["lidar_num_points"] = "10"
    _raises(r"lidar\.num_points must be an integer point count, got '10'", key, res)


def test_bin_cut_inside_a_row(tmp_path):
    path = tmp_path / "key.bin"
    path.write_bytes(_cloud(10).tobytes()[:-6])
    _raises(r"key\.bin has 194 bytes, not a multiple of num_features \* 4 = 20 .*truncated file", path,
            _results(path))


@pytest.mark.parametrize("ext", [".npy", ".pcd"])
def test_truncated_file_with_a_header(tmp_path, ext):
    raw, _ = _file_bytes(_cloud(10), ext)
    path = tmp_path / f"key{ext}"
    path.write_bytes(raw[:-20])  # exactly one row short: only the header can tell
    _raises(r"(truncated, or a corrupt header)", path, _results(path))


def test_truncated_ascii_pcd_and_ply_are_not_padded(tmp_path):
    # open3d 0.20 returns these padded with uninitialised memory; the header check refuses them first
    path = tmp_path / "a.pcd"
    body = "".join(f"{i} {i} {i} {i} {i}\n" for i in range(5))
    path.write_bytes(_pcd_header(5, data="ascii") + body[:23].encode())
    _raises(r"a\.pcd cannot be read: its header declares 5 points of 5 values \(25 values\) but the ASCII body "
            r"holds 12", path, _results(path))
    ply = tmp_path / "a.ply"
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 10\n" + "".join(
        f"property float {f}\n" for f in FEATURES) + "end_header\n").encode()
    ply.write_bytes(head + _cloud(10).tobytes()[:150])
    _raises(r"a\.ply cannot be read: its header declares \[\('vertex', 10\)\] \(200 bytes\) but 150 bytes follow "
            r"the header", ply, _results(ply))


def test_pcd_header_that_declares_fewer_points_than_the_body(tmp_path):
    path = tmp_path / "key.pcd"
    path.write_bytes(_pcd_header(3) + _cloud(10).tobytes())  # open3d alone would read 3 points, silently
    _raises(r"declares 3 points of 20 bytes \(60 bytes\) but 200 bytes follow the header", path, _results(path))


def test_npy_of_the_wrong_shape_or_kind(tmp_path):
    path = tmp_path / "key.npy"
    np.save(path, _cloud(6)[:, :4])
    _raises(r"key\.npy holds an array of shape \(6, 4\), expected 5 features per point", path, _results(path))
    np.save(path, np.array([{"x": 1}] * 5, dtype=object))
    _raises(r"holds a object array of shape \(5,\); expected a 2-D numeric array", path, _results(path))
    np.save(path, _cloud(6).astype(">f8"))  # any numeric dtype and byte order reads
    np.testing.assert_allclose(LoadPoints(time_lag=False)(_results(path))["points"], _cloud(6), rtol=1e-6)


# ------------------------------------------------------------------------------------- empty and no finite point
@pytest.mark.parametrize("ext", [".bin", ".npy"])
def test_empty_cloud_is_an_error(tmp_path, ext):
    path = _write(tmp_path, np.zeros((0, 5), np.float32), ext)
    _raises(r"lidar point file .*key\.\w+ holds no points: an empty cloud is refused", path, _results(path))
    sweep = _write(tmp_path, np.zeros((0, 5), np.float32), ext, name="sweep")
    key = _write(tmp_path, _cloud(5), ext)
    _raises(r"sweep point file .*sweep\.\w+ holds no points", sweep,
            _results(key, sweeps=[{"path": str(sweep), "timestamp": 9.9, "sensor2lidar": np.eye(4)}]))


def test_empty_pcd_is_an_error(tmp_path):
    path = tmp_path / "key.pcd"
    path.write_bytes(_pcd_header(0))
    _raises(r"key\.pcd cannot be read: open3d found no points in it", path, _results(path))


@pytest.mark.parametrize("ext", [".bin", ".npy", ".pcd"])
def test_cloud_without_a_finite_point_is_an_error(tmp_path, ext):
    pts = np.full((6, 5), np.nan, np.float32)
    pts[2, 0] = np.inf
    path = _write(tmp_path, pts, ext)
    _raises(r"key\.\w+: none of its 6 points is finite \(each has a NaN or inf among the columns \['x', 'y', 'z', "
            r"'intensity', 'ring'\]\): a cloud without one valid return is refused", path, _results(path))


# ---------------------------------------------------------------------------------------- values out of bounds
def test_intensity_beyond_the_declared_range(tmp_path):
    pts = _cloud(8)
    pts[2, 3] = 3e38
    path = _write(tmp_path, pts)
    _raises(r"key\.bin: point 2 has intensity = 3e\+38, outside \[0, 255\] \(the declared "
            r"metainfo\.intensity_range\); 1 of 8 points are outside: the file is corrupt or misread", path,
            _results(path))
    pts[2, 3] = 256.0  # just above the declared maximum: the declared range is a promise
    path = _write(tmp_path, pts)
    _raises(r"point 2 has intensity = 256, outside \[0, 255\]", path, _results(path))
    pts[2, 3] = -1.0
    res = _results(_write(tmp_path, pts))
    del res["intensity_range"]  # nothing declared: the sanity bound
    _raises(r"point 2 has intensity = -1, outside \[0, 65535\] \(the sanity bound POINT_VALUE_BOUNDS; no "
            r"intensity_range declared\)", path, res)


@pytest.mark.parametrize("ext", [".bin", ".npy", ".pcd"])
def test_coordinate_beyond_the_sanity_bound(tmp_path, ext):
    pts = _cloud(8)
    pts[5, 1] = -2e4
    pts[6, 0] = np.nan  # dropped first: the row named is the file's row
    pts[7, 1] = 3e38
    path = _write(tmp_path, pts, ext)
    _raises(r"point 5 has y = -20000, outside \[-10000, 10000\] \(the sanity bound POINT_VALUE_BOUNDS\); 2 of 8 "
            r"points are outside", path, _results(path))


def test_other_columns_and_value_bounds(tmp_path):
    pts = _cloud(8)
    pts[3, 4] = 1e20
    path = _write(tmp_path, pts)
    _raises(r"point 3 has ring = 1e\+20, outside \[-1e\+09, 1e\+09\] \(the sanity bound OTHER_VALUE_BOUND\)", path,
            _results(path))
    assert LoadPoints(use_dims=4, time_lag=False)(_results(path))["points"].shape == (8, 4)  # unused: unchecked
    pts[3, 4] = 40
    path = _write(tmp_path, pts)
    _raises(r"point 3 has ring = 40, outside \[0, 31\] \(LoadPoints value_bounds\)", path, _results(path),
            LoadPoints(time_lag=False, value_bounds={"ring": [0, 31]}))
    with pytest.raises(ConfigError, match=r"value_bounds\['ring'\] must have lo <= hi"):
        LoadPoints(value_bounds={"ring": [31, 0]})
    with pytest.raises(ConfigError, match=r"value_bounds\['ring'\] must be \[lo, hi\], got 3"):
        LoadPoints(value_bounds={"ring": 3})


def test_values_at_the_bounds_are_kept():
    pts = np.array([[1e4, -1e4, 0.0, 0.0, 0.0], [0.0, 0.0, 1e4, 255.0, -1e9]], np.float32)
    kept, dropped = check_points(pts, "p.bin", FEATURES, intensity_range=IRANGE)
    np.testing.assert_array_equal(kept, pts)
    assert dropped == 0 and POINT_VALUE_BOUNDS["x"] == (-1e4, 1e4) and OTHER_VALUE_BOUND == 1e9


# --------------------------------------------------------------------------------------- dropped, counted, once
def test_nonfinite_rows_are_dropped_counted_and_warned_once_per_kind(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(loading_mod, "_WARNED_DROPS", set())
    pts = _cloud(10)
    pts[[1, 4], 0] = np.nan
    pts[7, 3] = -np.inf
    key = _write(tmp_path, pts)
    sweep = _write(tmp_path, pts[:5], name="sweep")
    res = _results(key, sweeps=[{"path": str(sweep), "timestamp": 9.95, "sensor2lidar": np.eye(4)}])
    step = LoadPoints(time_lag=False)
    with caplog.at_level(logging.WARNING, logger="nsmae.pipelines.loading"):
        for _ in range(3):  # three samples: still one warning per kind (lidar .bin, sweep .bin)
            out = step(dict(res))
            assert out["num_nonfinite_points"] == 3 + 2
            assert out["num_points_per_cloud"].tolist() == [7, 3]
            np.testing.assert_array_equal(out["points"][:7], pts[[0, 2, 3, 5, 6, 8, 9]])
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 2, msgs
    assert "dropped 3 of 10 points with a NaN / inf value from lidar point file" in msgs[0] and str(key) in msgs[0]
    assert "the only warning for lidar .bin files" in msgs[0]
    assert "dropped 2 of 5 points" in msgs[1] and "sweep .bin files" in msgs[1]


# -------------------------------------------------------------------------------------------------- fuzzing
def _model(raw: bytes, nf: int, irange=IRANGE) -> np.ndarray | None:
    """The policy, written plainly: the finite rows of ``raw`` (float32 rows of ``nf``), or None for an error."""
    if len(raw) % (4 * nf) or not raw:
        return None
    rows = np.frombuffer(raw, "<f4").reshape(-1, nf).astype(np.float64)
    rows = rows[np.isfinite(rows).all(axis=1)]
    if not len(rows):
        return None
    bounds = [(-1e4, 1e4)] * 3 + [irange] + [(-OTHER_VALUE_BOUND, OTHER_VALUE_BOUND)] * (nf - 4)
    for c, (lo, hi) in enumerate(bounds):
        tol = 1e-6 * max(abs(lo), abs(hi), 1.0)
        if ((rows[:, c] < lo - tol) | (rows[:, c] > hi + tol)).any():
            return None
    return rows.astype(np.float32)


_corruption = st.fixed_dictionaries({
    "seed": st.integers(0, 2**31), "n": st.integers(1, 12), "ext": st.sampled_from([".bin", ".npy", ".pcd"]),
    "cut": st.one_of(st.none(), st.floats(0, 1, exclude_max=True)),
    "flips": st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=4),
    "record_count": st.booleans(),
})


@FUZZ
@pytest.mark.fuzz
@given(case=_corruption)
def test_fuzz_point_file_reader(tmp_path_factory, case):
    """A corrupted valid file gives the original's intact rows (and the model's rows for the flipped ones) or a
    DataError naming the file; no other exception."""
    orig = _cloud(case["n"], case["seed"])
    raw, head = _file_bytes(orig, case["ext"])
    data = bytearray(raw)
    touched = set()
    for where, mask in case["flips"]:
        i = int(where * len(data))
        data[i] ^= mask
        touched.add(i)
    if case["cut"] is not None:
        data = data[: int(case["cut"] * len(data))]
    path = tmp_path_factory.getbasetemp() / f"fuzz{case['ext']}"
    path.write_bytes(bytes(data))
    res = _results(path, **({"lidar_num_points": case["n"]} if case["record_count"] else {}))
    try:
        out = LoadPoints(time_lag=False)(res)["points"]
    except DataError as e:
        out, err = None, str(e)
        assert str(path) in err and err.startswith("sample 'tok7'"), err
    header_hit = any(i < head for i in touched)
    if header_hit:  # a corrupt header: an error, or a cloud that passes the policy
        if out is not None:
            assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] == 5 and len(out) >= 1
            assert _model(out.tobytes(), 5) is not None
        return
    body = bytes(data[head:])
    if case["ext"] != ".bin" and len(data) < len(raw):
        want = None  # the header declares the rows: any cut is an error
    elif case["record_count"] and len(body) != len(raw) - head:
        want = None
    else:
        want = _model(body, 5)
    if want is None:
        assert out is None, f"expected a DataError, got {out!r}"
        return
    assert out is not None, f"expected {want!r}, got the error {err!r}"
    np.testing.assert_array_equal(out, want)
    # the rows no flip touched come through unchanged, in order
    rows = len(body) // 20
    intact = [r for r in range(rows) if not any(head + 20 * r <= i < head + 20 * (r + 1) for i in touched)]
    decoded = np.frombuffer(body[: rows * 20], "<f4").reshape(-1, 5)
    kept = np.flatnonzero(np.isfinite(decoded).all(axis=1))
    pos = {int(r): k for k, r in enumerate(kept)}
    for r in intact:
        np.testing.assert_array_equal(out[pos[r]], orig[r])


@FUZZ
@pytest.mark.fuzz
@given(seed=st.integers(0, 2**31), n=st.integers(1, 12), cut=st.integers(0, 400))
def test_fuzz_read_point_file_never_reads_past_a_cut(tmp_path_factory, seed, n, cut):
    """The structural reader alone: a prefix of a valid .bin / .npy / .pcd is its whole rows or a DataError."""
    orig = _cloud(n, seed)
    for ext in (".bin", ".npy", ".pcd"):
        raw, head = _file_bytes(orig, ext)
        path = tmp_path_factory.getbasetemp() / f"prefix{ext}"
        path.write_bytes(raw[: min(cut, len(raw))])
        try:
            pts = read_point_file(path, 5, FEATURES)
        except DataError as e:
            assert str(path) in str(e)
            continue
        k = len(pts)
        assert pts.shape == (k, 5) and (ext == ".bin" or k == n)
        np.testing.assert_array_equal(pts, orig[:k])
