"""Export an info-format dataset as a ROS 2 MCAP, read it back exactly; convert_mcap / inspect_mcap / export_mcap."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from nsmae.datasets import MultiModalDataset
from nsmae.datasets.infos import load_infos, write_infos
from nsmae.datasets.mcap import McapDataset, export_infos_to_mcap

REPO = Path(__file__).resolve().parents[3]
LOAD = [dict(type="LoadMultiViewImages"), dict(type="LoadPoints", time_lag=False)]


def _tool(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "data_tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _topics(meta):
    return dict(lidar=dict(topic="/LIDAR_TOP/points", features=meta["point_features"], drop_invalid=False,
                           intensity_range=meta["intensity_range"]),
                cameras={c: dict(image_topic=f"/{c}/image/compressed", info_topic=f"/{c}/camera_info")
                         for c in meta["cameras"]},
                ego_frame="base_link", global_frame="map")


def _assert_same(mc, mm):
    assert len(mc) == len(mm)
    for i in range(len(mm)):
        a, b = mc[i], mm[i]
        np.testing.assert_array_equal(a["points"], b["points"])  # float32, bit for bit
        np.testing.assert_array_equal(a["img"], b["img"])  # PNG: bit-exact
        for k in ("cam_intrinsic", "cam2lidar", "lidar2cam", "cam2ego", "lidar2ego", "ego2global"):
            np.testing.assert_allclose(np.asarray(a[k], np.float64), np.asarray(b[k], np.float64), atol=1e-6,
                                       err_msg=k)
        np.testing.assert_allclose(a["lidar2img"], b["lidar2img"], rtol=1e-5, atol=1e-3)
        assert a["cam_names"] == b["cam_names"] and a["point_features"] == b["point_features"]


def test_export_reads_back_exactly(synthetic_root, tmp_path):
    out = tmp_path / "scene.mcap"
    rep = export_infos_to_mcap(synthetic_root / "infos_train.json", out)
    meta = load_infos(synthetic_root / "infos_train.json")["metainfo"]
    mm = MultiModalDataset(synthetic_root, "infos_train.json", pipeline=LOAD, test_mode=True)
    assert rep["samples"] == len(mm)
    mc = McapDataset(out, **_topics(meta), index_cache=tmp_path)
    _assert_same(mc, mm)
    # the standard ROS 2 decoder reads the file too (schema names, fields, formats as ROS 2 defines them)
    infos = load_infos(synthetic_root / "infos_train.json")
    bins = [np.fromfile(synthetic_root / s["lidar"]["path"], "<f4").reshape(-1, 5) for s in infos["data_list"]]
    seen = {}
    cdr = [t for t in rep["topics"] if not t.endswith("/scene")] + ["/tf_static"]  # the SceneUpdates are JSON
    with open(out, "rb") as f:
        for schema, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=cdr):
            seen.setdefault(channel.topic, schema.name)
            if channel.topic == "/LIDAR_TOP/points":
                assert [fd.name for fd in msg.fields] == meta["point_features"]
                assert any(np.array_equal(np.frombuffer(msg.data, "<f4").reshape(-1, 5), b) for b in bins)
            if channel.topic.endswith("/camera_info"):
                assert len(msg.k) == 9 and msg.k[8] == 1.0
            if channel.topic.endswith("/compressed"):
                assert msg.format == "png"
    assert seen["/LIDAR_TOP/points"] == "sensor_msgs/msg/PointCloud2"
    assert seen["/tf"] == seen["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert seen["/CAM_FRONT/camera_info"] == "sensor_msgs/msg/CameraInfo"


def test_export_with_camera_time_offsets(synthetic_root, tmp_path):
    """Cameras 20 ms after the sweep on a moving car: cam2lidar goes through map at two times, and comes back."""
    d = load_infos(synthetic_root / "infos_train.json")
    for s in d["data_list"]:
        e2g = np.asarray(s["ego2global"])
        l2e = np.asarray(s["lidar"]["lidar2ego"])
        moved = e2g.copy()
        moved[:3, 3] += e2g[:3, :3] @ np.array([0.3, 0.05, 0.0])  # the car advanced 0.3 m in 20 ms
        for cam in s["cameras"].values():
            cam["timestamp"] = s["timestamp"] + 0.02
            cam["cam2lidar"] = (np.linalg.inv(l2e) @ np.linalg.inv(e2g) @ moved @ np.asarray(cam["cam2ego"])).tolist()
    info = tmp_path / "infos_shifted.json"
    write_infos(info, d)
    out = tmp_path / "shifted.mcap"
    export_infos_to_mcap(info, out, data_root=synthetic_root)
    mm = MultiModalDataset(synthetic_root, info, pipeline=LOAD, test_mode=True)
    mc = McapDataset(out, **_topics(d["metainfo"]), index_cache=None)
    _assert_same(mc, mm)
    r = mc.get_data_info(0)
    np.testing.assert_allclose(r["cam_timestamps"] - r["timestamp"], 0.02, atol=1e-6)


def test_convert_tool_gives_the_same_samples(synthetic_root, tmp_path, capsys):
    out = tmp_path / "scene.mcap"
    export_infos_to_mcap(synthetic_root / "infos_train.json", out)
    meta = load_infos(synthetic_root / "infos_train.json")["metainfo"]
    cfg = tmp_path / "topics.py"
    cfg.write_text("mcap_topics = " + repr({**_topics(meta), "index_cache": str(tmp_path)}) + "\n")
    conv = _tool("convert_mcap")
    assert conv.main([str(out), "--config", str(cfg), "--out", str(tmp_path / "conv"), "--split", "val"]) == 0
    mm = MultiModalDataset(tmp_path / "conv", "infos_val.json", pipeline=LOAD, test_mode=True)
    mc = McapDataset(out, **_topics(meta), index_cache=tmp_path)
    _assert_same(mc, mm)
    assert sorted(p.suffix for p in (tmp_path / "conv" / "samples" / "CAM_FRONT").iterdir()) == [".png", ".png"]
    bad = tmp_path / "bad.py"
    bad.write_text("lidar = '/x'\n")
    assert conv.main([str(out), "--config", str(bad), "--out", str(tmp_path / "c2")]) == 2
    # Intensities outside the declared range would be refused by LoadPoints at the first step: said at conversion.
    topics = _topics(meta)
    topics["lidar"]["intensity_range"] = [0.0, 0.25]
    narrow = tmp_path / "narrow.py"
    narrow.write_text("mcap_topics = " + repr({**topics, "index_cache": str(tmp_path)}) + "\n")
    capsys.readouterr()
    assert conv.main([str(out), "--config", str(narrow), "--out", str(tmp_path / "c3")]) == 2
    assert "outside the declared lidar.intensity_range [0.0, 0.25]" in capsys.readouterr().err
    assert not (tmp_path / "c3" / "infos_train.json").exists()


def test_inspect_and_export_tools(synthetic_root, tmp_path, capsys):
    exp = _tool("export_mcap")
    out = tmp_path / "val.mcap"
    assert exp.main(["--infos", str(synthetic_root / "infos_val.json"), "--out", str(out)]) == 0
    assert "mcap_topics = " in capsys.readouterr().out
    insp = _tool("inspect_mcap")
    assert insp.main([str(out)]) == 0
    text = capsys.readouterr().out
    assert "/LIDAR_TOP/points" in text and "sensor_msgs/msg/PointCloud2" in text
    assert "fields x(f4@0), y(f4@4), z(f4@8), intensity(f4@12), ring(f4@16)" in text
    lines = text.splitlines()
    tf = lines.index("TF tree:")
    assert lines[tf + 1].strip() == "map" and "└── base_link  [/tf: 2 samples" in lines[tf + 2]
    assert "'CAM_FRONT': {'image_topic': '/CAM_FRONT/image/compressed'" in text
    assert insp.main([str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    counts = {t["topic"]: t["count"] for t in r["topics"]}
    assert counts["/LIDAR_TOP/points"] == 2 and counts["/CAM_FRONT/camera_info"] == 2
    assert set(r["frames"]) >= {"map", "base_link", "LIDAR_TOP", "CAM_FRONT"}
    assert insp.main([str(tmp_path / "missing.mcap")]) == 2


def test_inspect_real_file(ouster_file, capsys):
    insp = _tool("inspect_mcap")
    assert insp.main([str(ouster_file)]) == 0
    text = capsys.readouterr().out
    assert "profile 'ros1'" in text and "273 messages in 2 chunks (zstd)" in text
    assert "/os1_cloud_node/points: frame 'os1_lidar', 131072 points (64 x 2048), point_step 48" in text
    assert "└── os1_lidar  [static, /tf_static]" in text
    assert not list(ouster_file.parent.glob("*.nsmae-index.npz"))  # nothing written into the shared data


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_export_compressions(synthetic_root, tmp_path, compression):
    out = tmp_path / "c.mcap"
    export_infos_to_mcap(synthetic_root / "infos_val.json", out, compression=compression, cameras=["CAM_FRONT"])
    meta = load_infos(synthetic_root / "infos_val.json")["metainfo"]
    t = _topics({**meta, "cameras": ["CAM_FRONT"]})
    mm = MultiModalDataset(synthetic_root, "infos_val.json", pipeline=LOAD, test_mode=True, cameras=["CAM_FRONT"])
    _assert_same(McapDataset(out, **t, index_cache=None), mm)
