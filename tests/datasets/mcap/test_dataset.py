"""McapDataset on the real Ouster ROS 1 file and on rosbag2-style ROS 2 scenes written with mcap_ros2's writer."""

import math
import pickle

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory

from nsmae.datasets.mcap import McapDataset
from nsmae.errors import ConfigError, DataError
from nsmae.registry import FUNCTIONS

LIDAR = "/os1_cloud_node/points"


def _ouster_reference(path):
    """The two scans by the mcap + mcap_ros1 libraries and the layout SOURCE.md documents (x, y, z float32 at
    0, 4, 8; intensity float32 at 16; t uint32 at 20; ring uint8 at 26; point_step 48)."""
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"], "formats": ["<f4"] * 4 + ["<u4", "u1"],
                   "offsets": [0, 4, 8, 16, 20, 26], "itemsize": 48})
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        return [np.frombuffer(m.data, dt) for *_, m in r.iter_decoded_messages(topics=[LIDAR])]


def test_ouster_ros1_lidar_only(ouster_file, tmp_path):
    ref = _ouster_reference(ouster_file)
    ds = McapDataset(ouster_file, lidar=dict(topic=LIDAR, frame="os1_sensor", features=["x", "y", "z", "intensity",
                                                                                          "ring", "time"],
                                             time_scale=1e-9), index_cache=tmp_path)
    assert len(ds) == 2 and ds.cam_names == []
    for i in range(2):
        r = ds[i]
        raw = ref[i]
        keep = (raw["x"] != 0) | (raw["y"] != 0) | (raw["z"] != 0)
        assert 45000 < keep.sum() < 47000  # SOURCE.md: about 45.7k of the 131072 points have a return
        assert r["points"].shape == (keep.sum(), 6)
        assert r["point_features"] == ["x", "y", "z", "intensity", "ring", "time"]
        # /tf_static: os1_sensor <- os1_lidar is t = (0, 0, 0.03618), q = (0, 0, 1, 0): x, y flip, z + 0.03618
        k = raw[keep]
        want = np.stack([-k["x"], -k["y"], k["z"] + np.float32(0.03618), k["intensity"], k["ring"],
                         k["t"] * 1e-9], axis=1).astype(np.float32)
        np.testing.assert_allclose(r["points"], want, rtol=0, atol=1e-6)
        assert r["points"][:, 4].min() == 0 and r["points"][:, 4].max() == 63
        assert 0 <= r["points"][:, 5].min() and r["points"][:, 5].max() < 0.1  # one 10 Hz revolution
        assert r["lidar_frame"] == "os1_sensor" and r["cam_intrinsic"].shape == (0, 4, 4) and "img" not in r
    assert abs(ds[0]["timestamp"] - 1588075038.629915872) < 1e-6  # the header stamp (the capture), not log time
    raw_all = McapDataset(ouster_file, lidar=dict(topic=LIDAR, drop_invalid=False), index_cache=None,
                          time_source="log")
    r = raw_all[1]
    assert r["points"].shape == (131072, 4) and r["lidar_frame"] == "os1_lidar"
    np.testing.assert_array_equal(r["points"][:, 0], ref[1]["x"])


def test_example_config_builds_and_collates(ouster_file, tmp_path):
    import copy
    from pathlib import Path

    from nsmae import register_all_modules
    from nsmae.apis import build_dataset
    from nsmae.config import Config

    register_all_modules()
    cfg = Config.fromfile(str(Path(__file__).resolve().parents[3] / "configs/_base_/datasets/mcap_example.py"))
    d = copy.deepcopy(cfg.train_dataloader.dataset)
    d["data_root"], d["index_cache"] = str(ouster_file.parent), str(tmp_path)
    cfg.train_dataloader.dataset = d
    ds = build_dataset(cfg, "train")  # with the config's geometry, as the runner builds it
    batch = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])([ds[0], ds[1]])
    assert batch["voxels"].shape[1:] == (10, 5) and batch["voxel_coords"][:, 0].max() == 1
    assert float(batch["voxels"][..., 3].max()) <= 1.0  # normalize_intensity with intensity_range [0, 1000]


# ------------------------------------------------------------------------------------------------ a ROS 2 scene
K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
CAM_Q = {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}  # optical frame (z forward, x right, y down) looking along +x
W, H = 32, 24


def _pattern(i, cam):
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([(xx * 7 + i * 13) % 256, (yy * 11 + cam * 50) % 256, (xx + yy + i) % 256], 2).astype(np.uint8)


def _scene(path, ros2_file, h, n=6, cam_b_upto=4, speed=10.0, corrupt_at=None, wrong_info_at=None):
    """10 Hz lidar on a car at ``speed`` m/s along x; CAM_A (PNG, +10 ms, plus a stray frame at +60 ms, logged
    50 ms late) and CAM_B (raw rgb8, +30 ms, only for the first ``cam_b_upto`` sweeps)."""
    f = ros2_file(path, chunk_size=4096)
    f.tf([h["tf_entry"]("base_link", "lidar_top", 0, (1.0, 0.0, 1.8), h["quat_z"](0.0)),
          h["tf_entry"]("base_link", "cam_a_optical", 0, (1.5, 0.0, 1.5), CAM_Q),
          h["tf_entry"]("base_link", "cam_b_optical", 0, (1.5, 0.2, 1.5), CAM_Q)], 0, static=True)
    t0 = 10 ** 9
    for k in range(int(n * 10) + 2):  # /tf at 100 Hz
        t = t0 - 10 ** 7 + k * 10 ** 7
        f.tf([h["tf_entry"]("map", "base_link", t, (speed * (t - t0) / 1e9, 5.0, 0.0), h["quat_z"](0.3))], t)
    pts = np.array([[10.0, 0.0, 0.0, 1.0], [5.0, 2.0, -1.0, 2.0], [0.0, 0.0, 0.0, 3.0]], np.float32)
    for i in range(n):
        t = t0 + i * 10 ** 8
        f.cloud("/lidar/points", t, "lidar_top", pts + [0.0, 0.0, 0.0, i])
        ta = t + 10 ** 7
        ok, png = cv2.imencode(".png", _pattern(i, 0)[..., ::-1])
        data = png.tobytes() if i != corrupt_at else cv2.imencode(".jpg", _pattern(i, 0))[1].tobytes()[:200]
        f.compressed("/cam_a/image/compressed", ta, "cam_a_optical", data, "png" if i != corrupt_at else "jpeg",
                     log_time=ta + 5 * 10 ** 7)
        f.compressed("/cam_a/image/compressed", t + 6 * 10 ** 7, "cam_a_optical",
                     cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))[1].tobytes(), "png",
                     log_time=t + 11 * 10 ** 7)
        f.camera_info("/cam_a/camera_info", ta, "cam_a_optical", K, W + 8 * (i == wrong_info_at), H)
        if i < cam_b_upto:
            tb = t + 3 * 10 ** 7
            f.raw_image("/cam_b/image_raw", tb, "cam_b_optical", _pattern(i, 1).tobytes(), "rgb8", W, H, 3 * W)
            f.camera_info("/cam_b/camera_info", tb, "cam_b_optical", K * [[2], [2], [1]], W, H)
    return f.close()


CAMS = {"CAM_A": dict(image_topic="/cam_a/image/compressed", info_topic="/cam_a/camera_info"),
        "CAM_B": dict(image_topic="/cam_b/image_raw", info_topic="/cam_b/camera_info")}


def _ds(path, **kw):
    args = dict(lidar="/lidar/points", cameras=CAMS, ego_frame="base_link", global_frame="map", index_cache=None)
    args.update(kw)
    return McapDataset(path, **args)


def test_ros2_scene_calibration_poses_and_matching(tmp_path, ros2_file, ros2_helpers, caplog):
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers)
    caplog.set_level("WARNING")
    ds = _ds(p)
    # the last 2 sweeps have no CAM_B image within 0.05 s (the nearest is 0.07 s and 0.17 s away): skipped
    assert len(ds) == 4 and ds.num_sweeps_total == 6
    assert ds.skipped["CAM_B (/cam_b/image_raw)"]["count"] == 2
    assert "kept 4 of 6 lidar sweeps, skipped 2" in caplog.text and "CAM_B" in caplog.text
    r = ds.get_data_info(2)
    assert r["sample_token"] == "drive_000002" and r["scene_token"] == "drive"
    assert abs(r["timestamp"] - 1.2) < 1e-9
    np.testing.assert_allclose(r["cam_timestamps"], [1.21, 1.23], atol=1e-9)
    # the image nearest in header time (+10 ms), not the stray +60 ms frame, and bit-exact
    np.testing.assert_array_equal((r["img"][0] * 255).round().astype(np.uint8), _pattern(2, 0))
    np.testing.assert_array_equal((r["img"][1] * 255).round().astype(np.uint8), _pattern(2, 1))
    np.testing.assert_array_equal(r["cam_intrinsic"][0, :3, :3], K)
    np.testing.assert_array_equal(r["cam_intrinsic"][1, :3, :3], K * [[2], [2], [1]])
    # poses by hand: lidar 1 m ahead of and 1.8 m above base_link; base_link at (10 * 0.2, 5, 0) with yaw 0.3
    np.testing.assert_allclose(r["lidar2ego"][:3, 3], [1.0, 0.0, 1.8], atol=1e-12)
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(r["ego2global"][:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(r["ego2global"][:3, 3], [2.0, 5.0, 0.0], atol=1e-9)
    # cam2lidar with the car's motion: CAM_A is 0.5 m ahead of the lidar, 0.3 m lower; in 10 ms the car drove
    # 0.1 m along its heading (yaw 0.3 in map = along +x of base_link: the motion is along the map x axis, which
    # is (cos 0.3, -sin 0.3) in base_link)
    motion = 10.0 * 0.01 * np.array([c, -s, 0.0])
    np.testing.assert_allclose(r["cam2lidar"][0, :3, 3], np.array([0.5, 0.0, -0.3]) + motion, atol=1e-6)
    np.testing.assert_allclose(r["cam2lidar"][1, :3, 3], np.array([0.5, 0.2, -0.3]) + 3 * motion, atol=1e-6)
    np.testing.assert_allclose(r["cam2lidar"][0, :3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-6)
    np.testing.assert_allclose(r["cam2ego"][0, :3, 3], [1.5, 0.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(r["lidar2img"], r["cam_intrinsic"] @ r["lidar2cam"], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(r["lidar2cam"] @ r["cam2lidar"], np.tile(np.eye(4), (2, 1, 1)), atol=1e-6)
    # log time: CAM_A is logged 50 ms late, so the same tolerance now finds no image for any sweep
    with pytest.raises(DataError, match="no sample"):
        _ds(p, time_source="log", tolerance=0.02)


def test_sweeps_are_motion_compensated(tmp_path, ros2_file, ros2_helpers):
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers, speed=0.0)
    ds = _ds(p, cameras=None, max_sweeps=2, lidar=dict(topic="/lidar/points", time_lag=True, drop_invalid=False))
    r = ds.get_data_info(3)
    assert r["num_points_per_cloud"].tolist() == [3, 3, 3]
    np.testing.assert_allclose(r["points"][:, 4], [0, 0, 0, 0.1, 0.1, 0.1, 0.2, 0.2, 0.2], atol=1e-6)
    np.testing.assert_allclose(r["sweeps"][0]["sensor2lidar"], np.eye(4), atol=1e-9)  # a parked car: identity
    p2 = _scene(tmp_path / "moving.mcap", ros2_file, ros2_helpers, speed=10.0)
    r = _ds(p2, cameras=None, max_sweeps=2, lidar=dict(topic="/lidar/points", drop_invalid=False)).get_data_info(3)
    # the same world points seen from a car 1 m and 2 m back along its heading: mapped into the keyframe's
    # lidar frame they are 1 m and 2 m behind what the keyframe sees (the test scene's points are fixed in the
    # lidar frame, i.e. they move with the car)
    c, s = math.cos(0.3), math.sin(0.3)
    back = np.array([c, -s, 0.0])  # map +x in the base_link frame
    key = r["points"][:3, :3]
    np.testing.assert_allclose(r["points"][3:6, :3], key - 1.0 * back, atol=1e-5)
    np.testing.assert_allclose(r["points"][6:9, :3], key - 2.0 * back, atol=1e-5)


def test_random_access_reads_only_its_chunks(tmp_path, ros2_file, ros2_helpers):
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers)
    ds = _ds(p)
    ix = ds._files[0].index
    assert ix.has_summary and len(ix.chunk_start) > 5
    ix.close()
    ds.get_data_info(3)
    used = set(ix._chunks_lru)
    needed = {int(ix.msg_chunk[q]) for q in [ds._files[0].lidar_pos[ds._s_rank[3]], *ds._s_cam[3], *ds._s_info[3]]}
    assert used == needed and len(used) < len(ix.chunk_start)
    clone = pickle.loads(pickle.dumps(ds))  # DataLoader workers get a copy: it reopens the file itself
    np.testing.assert_array_equal(clone.get_data_info(1)["points"], ds.get_data_info(1)["points"])


def test_pipeline_with_cameras(tmp_path, ros2_file, ros2_helpers):
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers)
    geometry = dict(point_cloud_range=[-20.0, -20.0, -3.0, 20.0, 20.0, 3.0], voxel_size=[0.5, 0.5, 0.5])
    pipe = [dict(type="ImageAug3D", final_dim=[16, 24], resize_lim=[0.75, 0.75], bot_pct_lim=[0.0, 0.0],
                 rot_lim=[0.0, 0.0], rand_flip=False, is_train=False),
            dict(type="PointsRangeFilter"),  # the dataset hands its geometry to both steps
            dict(type="Voxelize", max_num_points=4, max_voxels=100),
            dict(type="NormalizeImages", mean=[0.5, 0.5, 0.5], std=[0.25, 0.25, 0.25])]
    ds = _ds(p, pipeline=pipe, geometry=geometry)
    batch = FUNCTIONS.get("multimodal_collate")([ds[0], ds[1]])
    assert tuple(batch["img"].shape) == (2, 2, 3, 16, 24) and tuple(batch["cam2lidar"].shape) == (2, 2, 4, 4)
    assert batch["sample_token"] == ["drive_000000", "drive_000001"]


def test_bad_input_errors(tmp_path, ros2_file, ros2_helpers):
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers, corrupt_at=1)
    with pytest.raises(DataError, match=r"lidar topic '/velodyne_points' is not in the file; its topics: "
                                        r".*/cam_a/camera_info \(sensor_msgs/msg/CameraInfo, 6 msgs\)"):
        _ds(p, lidar="/velodyne_points")
    with pytest.raises(DataError, match=r"carries 'sensor_msgs/CompressedImage' messages, expected pointcloud"):
        _ds(p, lidar="/cam_a/image/compressed")
    with pytest.raises(DataError, match=r"ego_frame.*'base_footprint' is not in the TF tree; frames there: "
                                        r"\['base_link', 'cam_a_optical', 'cam_b_optical', 'lidar_top', 'map'\]"):
        _ds(p, ego_frame="base_footprint")
    with pytest.raises(DataError, match=r"no TF path between 'cam_optical' and 'lidar_top'.*rooted at "
                                        r"'camera_link'.*rooted at 'base_link'"):
        _island(ros2_file, ros2_helpers, tmp_path)
    with pytest.raises(ConfigError, match="info_topic"):
        _ds(p, cameras={"CAM_A": dict(image_topic="/cam_a/image/compressed")})
    with pytest.raises(ConfigError, match="no 3D box labels"):
        _ds(p, test_mode=False)
    ds = _ds(p, cameras={"CAM_A": CAMS["CAM_A"]})
    ds.get_data_info(0)
    with pytest.raises(DataError, match=r"sample drive_000001 \(index 1\): camera CAM_A topic "
                                        r"'/cam_a/image/compressed'.*corrupt JPEG"):
        ds.get_data_info(1)


def _island(ros2_file, ros2_helpers, tmp_path):
    """A camera whose optical frame hangs in a separate tree: the error names both frames."""
    h = ros2_helpers
    f = ros2_file(tmp_path / "island.mcap")
    f.tf([h["tf_entry"]("base_link", "lidar_top", 0, (0, 0, 0), h["quat_z"](0.0)),
          h["tf_entry"]("camera_link", "cam_optical", 0, (0, 0, 0), CAM_Q)], 0, static=True)
    f.cloud("/lidar/points", 10 ** 9, "lidar_top", np.ones((2, 4), np.float32))
    f.compressed("/cam/image", 10 ** 9, "cam_optical", cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1]
                 .tobytes(), "png")
    f.close()
    McapDataset(tmp_path / "island.mcap", lidar="/lidar/points", cameras={"C": dict(
        image_topic="/cam/image", cam_intrinsic=K)}, index_cache=None)


def test_several_files_are_several_scenes(tmp_path, ros2_file, ros2_helpers):
    a = _scene(tmp_path / "a.mcap", ros2_file, ros2_helpers, n=3, cam_b_upto=3)
    b = _scene(tmp_path / "b.mcap", ros2_file, ros2_helpers, n=2, cam_b_upto=2)
    ds = McapDataset(["a.mcap", "b.mcap"], data_root=tmp_path, lidar="/lidar/points", cameras=CAMS,
                     ego_frame="base_link", global_frame="map", index_cache=None, load_interval=2)
    assert len(ds) == 2 + 1  # every second sweep of each file
    toks = [ds.get_data_info(i)["sample_token"] for i in range(len(ds))]
    assert toks == ["a_000000", "a_000002", "b_000000"] and a.exists() and b.exists()
    # intensity is 1, 2, 3 plus the sweep number; the third point is at (0, 0, 0): no return, dropped
    np.testing.assert_array_equal(ds.get_data_info(1)["points"][:, 3], [3.0, 4.0])


def test_camera_info_of_every_frame_is_checked_when_indexing(tmp_path, ros2_file, ros2_helpers, caplog):
    """A later frame's camera info that does not fit its image is reported at start (refused, or skipped and
    counted), never mid-epoch."""
    p = _scene(tmp_path / "drive.mcap", ros2_file, ros2_helpers, wrong_info_at=3)
    good = len(_ds(_scene(tmp_path / "ok.mcap", ros2_file, ros2_helpers)))
    with pytest.raises(DataError, match=rf"bad_frames='skip'.*camera CAM_A info.*it is for {W + 8}x{H} \(W x H\) "
                                        rf"but the image on '/cam_a/image/compressed' is {W}x{H}"):
        _ds(p)
    ds = _ds(p, bad_frames="skip")
    assert len(ds) == good - 1 and ds.skipped["camera calibration"]["count"] == 1
    assert all(ds[i]["img"].shape[1:3] == (H, W) for i in range(len(ds)))  # every kept sample loads
