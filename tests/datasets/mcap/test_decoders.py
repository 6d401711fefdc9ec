"""Decoders against the message definitions: PointCloud2 layouts packed by hand, every image encoding, ROS 1 /
ROS 2 camera infos serialised field by field, and Foxglove protobuf / JSON messages."""

import io
import struct

import cv2
import numpy as np
import pytest
from mcap.writer import Writer

from nsmae.datasets.mcap import McapDataset, McapIndex
from nsmae.datasets.mcap.decoders import ChannelDecoder, decode_compressed, image_to_rgb
from nsmae.errors import DataError


def _decoder(ix, topic):
    pos = int(ix.topic_positions(topic)[0])
    schema, ch = ix.schema_of(pos)
    return ChannelDecoder(schema, ch, topic), ix.read(pos)


def _cloud_msg(helpers, fields, step, row_step, h, w, data, bigendian, t_ns=10 ** 9):
    return {"header": {"stamp": helpers["stamp"](t_ns), "frame_id": "lidar"}, "height": h, "width": w,
            "fields": [{"name": n, "offset": o, "datatype": d, "count": c} for n, o, d, c in fields],
            "is_bigendian": bigendian, "point_step": step, "row_step": row_step, "data": data, "is_dense": False}


def test_pointcloud2_big_endian_organised_padded(tmp_path, ros2_file, ros2_helpers):
    # height 2 x width 3, big-endian, point_step 24 (x float64, y/z float32, intensity uint16, ring int8, a pad
    # byte, t uint32), rows padded to 80 bytes: packed with struct from the PointField definition.
    pts = [(1.5 + i, -0.25 * i, 2.0 ** -i, 1000 + i, -i, 7 * i) for i in range(6)]
    rows = []
    for r in range(2):
        row = b"".join(struct.pack(">dffHbxI", *pts[3 * r + c]) for c in range(3))
        rows.append(row + b"\xee" * 8)
    fields = [("x", 0, 8, 1), ("y", 8, 7, 1), ("z", 12, 7, 1), ("intensity", 16, 4, 1), ("ring", 18, 1, 1),
              ("t", 20, 6, 1)]
    f = ros2_file(tmp_path / "be.mcap")
    f.write("/pc", "sensor_msgs/msg/PointCloud2", _cloud_msg(ros2_helpers, fields, 24, 80, 2, 3, b"".join(rows),
                                                             True), 10 ** 9)
    f.close()
    ds = McapDataset(tmp_path / "be.mcap", lidar=dict(topic="/pc", features=["x", "y", "z", "intensity", "ring",
                                                                               "time"], time_scale=1e-3,
                                                      drop_invalid=False), index_cache=None)
    got = ds.get_data_info(0)["points"]
    want = np.array([(x, y, z, i, r, t * 1e-3) for x, y, z, i, r, t in pts], dtype=np.float32)
    np.testing.assert_array_equal(got, want)
    # the ring field is signed (int8): -5 stays -5
    assert got[5, 4] == -5


def test_pointcloud2_little_endian_count_and_padding(tmp_path, ros2_file, ros2_helpers):
    # little-endian, a 3-float 'normal' field (count 3) between xyz and intensity, 4 pad bytes per point
    rng = np.random.default_rng(1)
    vals = rng.normal(size=(50, 7)).astype(np.float32)
    data = b"".join(struct.pack("<7f4x", *v) for v in vals)
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("normal", 12, 7, 3), ("intensity", 24, 7, 1)]
    f = ros2_file(tmp_path / "le.mcap")
    f.write("/pc", "sensor_msgs/msg/PointCloud2", _cloud_msg(ros2_helpers, fields, 32, 32 * 50, 1, 50, data,
                                                             False), 10 ** 9)
    f.close()
    ix = McapIndex(tmp_path / "le.mcap", cache=None)
    dec, raw = _decoder(ix, "/pc")
    cloud = dec.pointcloud(raw)
    np.testing.assert_array_equal(cloud.structured(["normal"], "t")["normal"], vals[:, 3:6])
    np.testing.assert_array_equal(cloud.columns(["x", "y", "z", "intensity"], "t"), vals[:, [0, 1, 2, 6]])
    assert dec.stamp(raw) == 10 ** 9  # header read from the CDR bytes


def test_pointcloud2_unsupported_field_type_is_named(tmp_path, ros2_file, ros2_helpers):
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 9, 1)]  # datatype 9 does not exist
    f = ros2_file(tmp_path / "bad.mcap")
    f.write("/pc", "sensor_msgs/msg/PointCloud2", _cloud_msg(ros2_helpers, fields, 12, 12, 1, 1, b"\0" * 12, False),
            10 ** 9)
    f.close()
    with pytest.raises(DataError, match=r"point field 'z' has datatype 9.*FLOAT64=8"):
        McapDataset(tmp_path / "bad.mcap", lidar=dict(topic="/pc", features=["x", "y", "z"]), index_cache=None)
    with pytest.raises(DataError, match=r"no field for lidar feature 'intensity'.*\['x', 'y', 'z'\]"):
        McapDataset(tmp_path / "bad.mcap", lidar=dict(topic="/pc", fields={"z": "x"}), index_cache=None)


def _raw(enc, w, h, step, data, big=False):
    from nsmae.datasets.mcap.decoders import ImageMsg

    return ImageMsg(0, "cam", False, data, encoding=enc, width=w, height=h, step=step, is_bigendian=big)


def test_raw_image_encodings():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    pad = lambda a, step: b"".join(row.tobytes() + b"\x00" * (step - row.nbytes) for row in a)  # noqa: E731
    np.testing.assert_array_equal(image_to_rgb(_raw("rgb8", 7, 5, 24, pad(rgb, 24)), "t"), rgb)
    np.testing.assert_array_equal(image_to_rgb(_raw("bgr8", 7, 5, 21, rgb[..., ::-1].tobytes()), "t"), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(image_to_rgb(_raw("rgba8", 7, 5, 28, rgba.tobytes()), "t"), rgb)
    np.testing.assert_array_equal(image_to_rgb(_raw("bgra8", 7, 5, 28, rgba[..., [2, 1, 0, 3]].tobytes()), "t"), rgb)
    mono = rgb[..., 0]
    np.testing.assert_array_equal(image_to_rgb(_raw("mono8", 7, 5, 8, pad(mono, 8)), "t"), np.dstack([mono] * 3))
    m16 = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    for big in (False, True):
        data = m16.astype(">u2" if big else "<u2").tobytes()
        np.testing.assert_array_equal(image_to_rgb(_raw("mono16", 7, 5, 14, data, big), "t"), np.dstack([m16] * 3))
    with pytest.raises(DataError, match="unsupported image encoding '32FC1'"):
        image_to_rgb(_raw("32FC1", 7, 5, 28, b"\0" * 140), "cam topic")
    with pytest.raises(DataError, match="needs 105 bytes"):
        image_to_rgb(_raw("rgb8", 7, 5, 21, b"\0" * 50), "cam topic")


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns_demosaic_a_constant_colour(pattern):
    colour = {"r": 200, "g": 100, "b": 50}
    mosaic = np.zeros((8, 10), np.uint8)
    for (dy, dx), ch in zip([(0, 0), (0, 1), (1, 0), (1, 1)], pattern):  # the pattern's 2x2 tile, row-major
        mosaic[dy::2, dx::2] = colour[ch]
    out = image_to_rgb(_raw(f"bayer_{pattern}8", 10, 8, 10, mosaic.tobytes()), "t")
    assert (out[2:-2, 2:-2] == [200, 100, 50]).all()  # away from the borders every pixel is the colour


def test_compressed_images_and_corrupt_data():
    from PIL import Image

    yy, xx = np.mgrid[0:32, 0:48]
    rgb = np.stack([xx * 5, yy * 7, (xx + yy) * 3], axis=2).astype(np.uint8)
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    np.testing.assert_array_equal(decode_compressed(png.tobytes(), "png", "t"), rgb)
    ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    ref = np.asarray(Image.open(io.BytesIO(jpg.tobytes())).convert("RGB"))  # an independent JPEG decoder
    got = decode_compressed(jpg.tobytes(), "rgb8; jpeg compressed bgr8", "t")
    assert np.abs(got.astype(int) - ref).max() <= 2
    with pytest.raises(DataError, match="corrupt JPEG"):
        decode_compressed(jpg.tobytes()[: len(jpg) // 2], "jpeg", "sample s_000003: camera topic '/c'")
    with pytest.raises(DataError, match="corrupt JPEG"):
        decode_compressed(b"\x00" * 100, "jpeg", "t")
    with pytest.raises(DataError, match="unsupported compressed image format '16UC1; compressedDepth png'"):
        decode_compressed(png.tobytes(), "16UC1; compressedDepth png", "t")


def _ros1_string(s):
    b = s.encode()
    return struct.pack("<I", len(b)) + b


ROS1_CAMERA_INFO = """Header header
uint32 height
uint32 width
string distortion_model
float64[] D
float64[9] K
float64[9] R
float64[12] P
uint32 binning_x
uint32 binning_y
RegionOfInterest roi
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""


def test_ros1_and_ros2_camera_info(tmp_path, ros2_file):
    k = np.array([[500.0, 0, 320.5], [0, 501.0, 240.25], [0, 0, 1]])
    p = np.concatenate([k * 0.9, np.array([[0.1], [0.0], [0.0]])], axis=1)
    p[2, 2] = 1.0
    d = [0.1, -0.2, 0.001, 0.002, 0.0]
    data = (struct.pack("<III", 3, 1700000000, 250) + _ros1_string("/cam_optical") + struct.pack("<II", 480, 640)
            + _ros1_string("plumb_bob") + struct.pack("<I5d", 5, *d) + struct.pack("<9d", *k.ravel())
            + struct.pack("<9d", *np.eye(3).ravel()) + struct.pack("<12d", *p.ravel()) + struct.pack("<II", 1, 1)
            + struct.pack("<IIIIB", 0, 0, 0, 0, 0))
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros1", library="test")
        s = w.register_schema(name="sensor_msgs/CameraInfo", encoding="ros1msg", data=ROS1_CAMERA_INFO.encode())
        c = w.register_channel(topic="/cam/info", message_encoding="ros1", schema_id=s)
        w.add_message(channel_id=c, log_time=5, publish_time=5, data=data)
        w.finish()
    dec, raw = _decoder(McapIndex(path, cache=None), "/cam/info")
    info = dec.camera_info(raw)
    assert info.frame_id == "cam_optical" and (info.width, info.height) == (640, 480)
    np.testing.assert_array_equal(info.K, k)
    np.testing.assert_array_equal(info.P, p)
    np.testing.assert_array_equal(info.D, d)
    assert dec.stamp(raw) == 1700000000 * 10 ** 9 + 250 == info.stamp_ns
    f = ros2_file(tmp_path / "ros2.mcap")
    f.camera_info("/cam/info", 7 * 10 ** 9 + 3, "cam", k, 640, 480)
    f.close()
    dec2, raw2 = _decoder(McapIndex(tmp_path / "ros2.mcap", cache=None), "/cam/info")
    info2 = dec2.camera_info(raw2)
    np.testing.assert_array_equal(info2.K, k)
    assert info2.stamp_ns == dec2.stamp(raw2) == 7 * 10 ** 9 + 3


def _foxglove_scene(fx, n=3):
    """A lidar with a pose, a raw camera, a calibration and frame transforms, in Foxglove schemas."""
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(20, 3)) * 5
    inten = rng.integers(0, 256, 20, dtype=np.uint8)  # UINT8 = 1 in Foxglove's NumericType (INT8 = 1 in ROS)
    rec = np.zeros(20, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "u1"), ("pad", "V7")])
    rec["x"], rec["y"], rec["z"], rec["i"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    k = [30.0, 0, 4, 0, 31.0, 3, 0, 0, 1]
    for i in range(n):
        t = 2 * 10 ** 9 + i * 10 ** 8
        fx.write("/tf", "foxglove.FrameTransforms", {"transforms": [
            {"timestamp": t, "parent_frame_id": "odom", "child_frame_id": "base",
             "translation": {"x": float(i), "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            {"timestamp": t, "parent_frame_id": "base", "child_frame_id": "cam",
             "translation": {"x": 0.5, "y": 0.0, "z": 1.0}, "rotation": {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}}]},
                 t)
        fx.write("/pc", "foxglove.PointCloud", {
            "timestamp": t, "frame_id": "base", "point_stride": 32,
            "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sqrt(0.5)), "w": float(np.sqrt(0.5))}},
            "fields": [{"name": "x", "offset": 0, "type": 8}, {"name": "y", "offset": 8, "type": 8},
                       {"name": "z", "offset": 16, "type": 8}, {"name": "intensity", "offset": 24, "type": 1}],
            "data": rec.tobytes()}, t)
        fx.write("/cam/raw", "foxglove.RawImage", {"timestamp": t + 5 * 10 ** 6, "frame_id": "cam", "width": 8,
                                                   "height": 6, "encoding": "rgb8", "step": 24,
                                                   "data": rgb.tobytes()}, t + 5 * 10 ** 6)
        fx.write("/cam/calib", "foxglove.CameraCalibration", {"timestamp": t, "frame_id": "cam", "width": 8,
                                                              "height": 6, "distortion_model": "plumb_bob",
                                                              "D": [0.0] * 5, "K": k, "R": [], "P": []}, t)
    return xyz, inten, rgb, np.array(k).reshape(3, 3)


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_foxglove_schemas_end_to_end(tmp_path, foxglove_file, encoding):
    if encoding == "protobuf":
        pytest.importorskip("google.protobuf")
    fx = foxglove_file(tmp_path / f"fox_{encoding}.mcap", encoding)
    xyz, inten, rgb, k = _foxglove_scene(fx)
    fx.close()
    ds = McapDataset(tmp_path / f"fox_{encoding}.mcap", lidar="/pc",
                     cameras={"CAM": {"image_topic": "/cam/raw", "info_topic": "/cam/calib"}},
                     ego_frame="base", global_frame="odom", index_cache=None)
    assert len(ds) == 3
    r = ds.get_data_info(1)
    # pose: translation (1, 2, 3), 90 degrees about z: (x, y, z) -> (1 - y, 2 + x, 3 + z)
    want = np.stack([1 - xyz[:, 1], 2 + xyz[:, 0], 3 + xyz[:, 2], inten], axis=1)
    np.testing.assert_allclose(r["points"], want.astype(np.float32), rtol=1e-6, atol=1e-5)
    assert r["points"][:, 3].max() == inten.max() > 127  # unsigned
    np.testing.assert_array_equal(r["img"][0], rgb.astype(np.float32) / 255)
    np.testing.assert_array_equal(r["cam_intrinsic"][0, :3, :3], k)
    # ego moves 1 m per 0.1 s along x; the image is 5 ms after the sweep: the camera is 0.05 m further ahead
    np.testing.assert_allclose(r["ego2global"][:3, 3], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(r["cam2lidar"][0, :3, 3], [0.55, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(r["cam2lidar"][0, :3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-6)


def test_protobuf_missing_gives_install_hint(tmp_path, foxglove_file, monkeypatch):
    pytest.importorskip("google.protobuf")
    fx = foxglove_file(tmp_path / "fox.mcap", "protobuf")
    _foxglove_scene(fx, n=1)
    fx.close()
    import sys

    for name in [m for m in sys.modules if m == "google.protobuf" or m.startswith("google.protobuf.")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(DataError, match="pip install protobuf"):
        McapDataset(tmp_path / "fox.mcap", lidar="/pc", index_cache=None)


def test_unsupported_message_encoding_is_named(tmp_path):
    path = tmp_path / "msgpack.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        s = w.register_schema(name="sensor_msgs/msg/PointCloud2", encoding="ros2msg", data=b"uint8 x\n")
        c = w.register_channel(topic="/pc", message_encoding="msgpack", schema_id=s)
        w.add_message(channel_id=c, log_time=5, publish_time=5, data=b"\x00")
        w.finish()
    with pytest.raises(DataError, match=r"topic '/pc'.*unsupported message encoding 'msgpack'.*ros1, cdr, json"):
        McapDataset(path, lidar="/pc", index_cache=None)
