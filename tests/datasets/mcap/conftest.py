"""Independent MCAP test files: written with the ``mcap`` library's own writers and the published message
definitions (ROS 2 ``common_interfaces`` .msg text as rosbag2 stores it; Foxglove's .proto / JSON schemas), not
with nsmae's exporter, so the tests check the reader against the message definitions.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[3] / ".." / "shared" / "data"
OUSTER = SHARED / "ouster_os1_64_ros1_mcap" / "test.mcap"

SEP = "\n" + "=" * 80 + "\n"
HEADER = """# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"""
TIME = """# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"""
POINTCLOUD2 = """# This message holds a collection of N-dimensional points, which may
# contain additional information such as normals, intensity, etc. The
# point data is stored as a binary blob, its layout described by the
# contents of the "fields" array.
#
# The point cloud data may be organized 2d (image-like) or 1d (unordered).
# Point clouds organized as 2d images may be produced by camera depth sensors
# such as stereo or time-of-flight.

# Time of sensor data acquisition, and the coordinate frame ID (for 3d points).
std_msgs/Header header

# 2D structure of the point cloud. If the cloud is unordered, height is
# 1 and width is the length of the point cloud.
uint32 height
uint32 width

# Describes the channels and their layout in the binary data blob.
PointField[] fields

bool    is_bigendian # Is this data bigendian?
uint32  point_step   # Length of a point in bytes
uint32  row_step     # Length of a row in bytes
uint8[] data         # Actual point data, size is (row_step*height)

bool is_dense        # True if there are no invalid points
""" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME + SEP + \
    """MSG: sensor_msgs/PointField
# This message holds the description of one point entry in the
# PointCloud2 message format.
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8

# Common PointField names are x, y, z, intensity, rgb, rgba
string name      # Name of field
uint32 offset    # Offset from start of point struct
uint8  datatype  # Datatype enumeration, see above
uint32 count     # How many elements in the field
"""
IMAGE = """# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

std_msgs/Header header # Header timestamp should be acquisition time of image

uint32 height                # image height, that is, number of rows
uint32 width                 # image width, that is, number of columns

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)
""" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME
COMPRESSED = """# This message contains a compressed image.

std_msgs/Header header # Header timestamp should be acquisition time of image

string format                # Specifies the format of the data
                             #   Acceptable values: jpeg, png, tiff

uint8[] data                 # Compressed image buffer
""" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME
CAMERA_INFO = """# This message defines meta information for a camera.
std_msgs/Header header # Header timestamp should be acquisition time of image
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9]  k # 3x3 row-major matrix
float64[9]  r # 3x3 row-major matrix
float64[12] p # 3x4 row-major matrix
uint32 binning_x
uint32 binning_y
RegionOfInterest roi
""" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME + SEP + \
    """MSG: sensor_msgs/RegionOfInterest
uint32 x_offset  # Leftmost pixel of the ROI
uint32 y_offset  # Topmost pixel of the ROI
uint32 height    # Height of ROI
uint32 width     # Width of ROI
bool do_rectify
"""
TF_MESSAGE = """geometry_msgs/TransformStamped[] transforms
""" + SEP + """MSG: geometry_msgs/TransformStamped
# This expresses a transform from coordinate frame header.frame_id
# to the coordinate frame child_frame_id at the time of header.stamp
std_msgs/Header header

# The frame id of the child frame to which this transform points.
string child_frame_id

# Translation and rotation in 3-dimensions of child_frame_id from header.frame_id.
Transform transform
""" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME + SEP + \
    """MSG: geometry_msgs/Transform
# This represents the transform between two coordinate frames in free space.
Vector3 translation
Quaternion rotation
""" + SEP + """MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
""" + SEP + """MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
MSGDEFS = {"sensor_msgs/msg/PointCloud2": POINTCLOUD2, "sensor_msgs/msg/Image": IMAGE,
           "sensor_msgs/msg/CompressedImage": COMPRESSED, "sensor_msgs/msg/CameraInfo": CAMERA_INFO,
           "tf2_msgs/msg/TFMessage": TF_MESSAGE}
QOS = {"offered_qos_profiles": "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"}


def stamp(ns: int) -> dict:
    return {"sec": int(ns) // 10 ** 9, "nanosec": int(ns) % 10 ** 9}


def quat_z(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}


def tf_entry(parent: str, child: str, t_ns: int, xyz, q: dict) -> dict:
    return {"header": {"stamp": stamp(t_ns), "frame_id": parent}, "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", map(float, xyz))), "rotation": q}}


class Ros2File:
    """A rosbag2-style ROS 2 MCAP written with ``mcap_ros2.writer.Writer`` (schema names ``pkg/msg/Type``)."""

    def __init__(self, path: Path, compression: str = "zstd", chunk_size: int = 256 * 1024):
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        self.path = Path(path)
        self.fh = open(self.path, "wb")  # noqa: SIM115
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self.w = Writer(self.fh, chunk_size=chunk_size, compression=comp)
        self.schemas = {n: self.w.register_msgdef(n, t) for n, t in MSGDEFS.items()}

    def write(self, topic: str, type_name: str, msg: dict, log_time: int) -> None:
        self.w.write_message(topic, self.schemas[type_name], msg, log_time=int(log_time))

    def cloud(self, topic: str, t_ns: int, frame: str, pts: np.ndarray, log_time: int | None = None) -> None:
        """(P, 4) float32 x, y, z, intensity as an unorganised PointCloud2."""
        pts = np.ascontiguousarray(pts, dtype="<f4")
        fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")]
        fields.append({"name": "intensity", "offset": 12, "datatype": 7, "count": 1})
        self.write(topic, "sensor_msgs/msg/PointCloud2",
                   {"header": {"stamp": stamp(t_ns), "frame_id": frame}, "height": 1, "width": len(pts),
                    "fields": fields, "is_bigendian": False, "point_step": 16, "row_step": 16 * len(pts),
                    "data": pts.tobytes(), "is_dense": True}, t_ns if log_time is None else log_time)

    def compressed(self, topic: str, t_ns: int, frame: str, data: bytes, fmt: str, log_time=None) -> None:
        self.write(topic, "sensor_msgs/msg/CompressedImage",
                   {"header": {"stamp": stamp(t_ns), "frame_id": frame}, "format": fmt, "data": data},
                   t_ns if log_time is None else log_time)

    def raw_image(self, topic: str, t_ns: int, frame: str, data: bytes, enc: str, w: int, h: int, step: int,
                  bigendian: int = 0) -> None:
        self.write(topic, "sensor_msgs/msg/Image",
                   {"header": {"stamp": stamp(t_ns), "frame_id": frame}, "height": h, "width": w, "encoding": enc,
                    "is_bigendian": bigendian, "step": step, "data": data}, t_ns)

    def camera_info(self, topic: str, t_ns: int, frame: str, k: np.ndarray, w: int, h: int) -> None:
        p = np.concatenate([k, np.zeros((3, 1))], axis=1)
        self.write(topic, "sensor_msgs/msg/CameraInfo",
                   {"header": {"stamp": stamp(t_ns), "frame_id": frame}, "height": h, "width": w,
                    "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k.reshape(-1).tolist(),
                    "r": np.eye(3).reshape(-1).tolist(), "p": p.reshape(-1).tolist(), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t_ns)

    def tf(self, entries: list[dict], t_ns: int, static: bool = False) -> None:
        self.write("/tf_static" if static else "/tf", "tf2_msgs/msg/TFMessage", {"transforms": entries}, t_ns)

    def close(self) -> Path:
        self.w.finish()
        self.fh.close()
        return self.path


# ------------------------------------------------------------------------------------------------ Foxglove protobuf
def foxglove_descriptor_set():
    """A FileDescriptorSet of Foxglove's published .proto files (foxglove-sdk ``schemas/proto/foxglove``), built
    field by field with ``descriptor_pb2`` as the Foxglove SDK embeds it in its MCAP schemas."""
    from google.protobuf import descriptor_pb2, timestamp_pb2

    F = descriptor_pb2.FieldDescriptorProto
    fds = descriptor_pb2.FileDescriptorSet()
    ts = fds.file.add()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)

    def file(name, deps, messages, enums=()):
        f = fds.file.add(name=f"foxglove/{name}.proto", package="foxglove", syntax="proto3")
        f.dependency.extend(deps)
        for mname, fields, nested in messages:
            m = f.message_type.add(name=mname)
            for ename, values in nested:
                e = m.enum_type.add(name=ename)
                for vn, vv in values:
                    e.value.add(name=vn, number=vv)
            for fname, number, ftype, label, tname in fields:
                fd = m.field.add(name=fname, number=number, type=ftype, label=label)
                if tname:
                    fd.type_name = tname
        return f

    opt, rep = F.LABEL_OPTIONAL, F.LABEL_REPEATED
    file("Vector3", [], [("Vector3", [("x", 1, F.TYPE_DOUBLE, opt, ""), ("y", 2, F.TYPE_DOUBLE, opt, ""),
                                      ("z", 3, F.TYPE_DOUBLE, opt, "")], [])])
    file("Quaternion", [], [("Quaternion", [("x", 1, F.TYPE_DOUBLE, opt, ""), ("y", 2, F.TYPE_DOUBLE, opt, ""),
                                            ("z", 3, F.TYPE_DOUBLE, opt, ""), ("w", 4, F.TYPE_DOUBLE, opt, "")], [])])
    file("Pose", ["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
         [("Pose", [("position", 1, F.TYPE_MESSAGE, opt, ".foxglove.Vector3"),
                    ("orientation", 2, F.TYPE_MESSAGE, opt, ".foxglove.Quaternion")], [])])
    numeric = [("UNKNOWN", 0), ("UINT8", 1), ("INT8", 2), ("UINT16", 3), ("INT16", 4), ("UINT32", 5), ("INT32", 6),
               ("FLOAT32", 7), ("FLOAT64", 8)]
    file("PackedElementField", [], [("PackedElementField", [
        ("name", 1, F.TYPE_STRING, opt, ""), ("offset", 2, F.TYPE_FIXED32, opt, ""),
        ("type", 3, F.TYPE_ENUM, opt, ".foxglove.PackedElementField.NumericType")], [("NumericType", numeric)])])
    tsn = ".google.protobuf.Timestamp"
    gts = "google/protobuf/timestamp.proto"
    file("PointCloud", ["foxglove/PackedElementField.proto", "foxglove/Pose.proto", gts], [("PointCloud", [
        ("timestamp", 1, F.TYPE_MESSAGE, opt, tsn), ("frame_id", 2, F.TYPE_STRING, opt, ""),
        ("pose", 3, F.TYPE_MESSAGE, opt, ".foxglove.Pose"), ("point_stride", 4, F.TYPE_FIXED32, opt, ""),
        ("fields", 5, F.TYPE_MESSAGE, rep, ".foxglove.PackedElementField"), ("data", 6, F.TYPE_BYTES, opt, "")], [])])
    file("CompressedImage", [gts], [("CompressedImage", [
        ("timestamp", 1, F.TYPE_MESSAGE, opt, tsn), ("frame_id", 4, F.TYPE_STRING, opt, ""),
        ("data", 2, F.TYPE_BYTES, opt, ""), ("format", 3, F.TYPE_STRING, opt, "")], [])])
    file("RawImage", [gts], [("RawImage", [
        ("timestamp", 1, F.TYPE_MESSAGE, opt, tsn), ("frame_id", 7, F.TYPE_STRING, opt, ""),
        ("width", 2, F.TYPE_FIXED32, opt, ""), ("height", 3, F.TYPE_FIXED32, opt, ""),
        ("encoding", 4, F.TYPE_STRING, opt, ""), ("step", 5, F.TYPE_FIXED32, opt, ""),
        ("data", 6, F.TYPE_BYTES, opt, "")], [])])
    file("CameraCalibration", [gts], [("CameraCalibration", [
        ("timestamp", 1, F.TYPE_MESSAGE, opt, tsn), ("frame_id", 9, F.TYPE_STRING, opt, ""),
        ("width", 2, F.TYPE_FIXED32, opt, ""), ("height", 3, F.TYPE_FIXED32, opt, ""),
        ("distortion_model", 4, F.TYPE_STRING, opt, ""), ("D", 5, F.TYPE_DOUBLE, rep, ""),
        ("K", 6, F.TYPE_DOUBLE, rep, ""), ("R", 7, F.TYPE_DOUBLE, rep, ""), ("P", 8, F.TYPE_DOUBLE, rep, "")], [])])
    file("FrameTransform", ["foxglove/Quaternion.proto", "foxglove/Vector3.proto", gts], [("FrameTransform", [
        ("timestamp", 1, F.TYPE_MESSAGE, opt, tsn), ("parent_frame_id", 2, F.TYPE_STRING, opt, ""),
        ("child_frame_id", 3, F.TYPE_STRING, opt, ""), ("translation", 4, F.TYPE_MESSAGE, opt, ".foxglove.Vector3"),
        ("rotation", 5, F.TYPE_MESSAGE, opt, ".foxglove.Quaternion")], [])])
    file("FrameTransforms", ["foxglove/FrameTransform.proto"], [("FrameTransforms", [
        ("transforms", 1, F.TYPE_MESSAGE, rep, ".foxglove.FrameTransform")], [])])
    return fds


class FoxgloveFile:
    """A Foxglove-SDK-style MCAP (no profile) written with ``mcap.writer.Writer``: protobuf or JSON messages."""

    def __init__(self, path: Path, encoding: str):
        from mcap.writer import Writer

        self.path, self.encoding = Path(path), encoding
        self.fh = open(self.path, "wb")  # noqa: SIM115
        self.w = Writer(self.fh)
        self.w.start(profile="", library="foxglove-sdk-test")
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        if encoding == "protobuf":
            from google.protobuf import descriptor_pool, message_factory

            self.fds = foxglove_descriptor_set()
            pool = descriptor_pool.DescriptorPool()
            for f in self.fds.file:
                pool.Add(f)
            self.cls = lambda name: message_factory.GetMessageClass(pool.FindMessageTypeByName(name))

    def write(self, topic: str, schema: str, msg: dict, log_time: int) -> None:
        if schema not in self.schemas:
            data = (self.fds.SerializeToString() if self.encoding == "protobuf"
                    else json.dumps({"title": schema, "type": "object"}).encode())
            self.schemas[schema] = self.w.register_schema(
                name=schema, encoding="protobuf" if self.encoding == "protobuf" else "jsonschema", data=data)
        if topic not in self.channels:
            self.channels[topic] = self.w.register_channel(topic=topic, message_encoding=self.encoding,
                                                           schema_id=self.schemas[schema])
        if self.encoding == "protobuf":
            payload = self.cls(schema)(**_pb_args(msg)).SerializeToString()
        else:
            payload = json.dumps(_json_args(msg)).encode()
        self.w.add_message(channel_id=self.channels[topic], log_time=int(log_time), publish_time=int(log_time),
                           data=payload)

    def close(self) -> Path:
        self.w.finish()
        self.fh.close()
        return self.path


def _pb_args(msg):
    """Foxglove JSON-ish dict -> protobuf constructor kwargs (timestamps as seconds / nanos)."""
    if isinstance(msg, dict):
        out = {}
        for k, v in msg.items():
            if k == "timestamp":
                out[k] = {"seconds": v // 10 ** 9, "nanos": v % 10 ** 9}
            else:
                out[k] = _pb_args(v)
        return out
    if isinstance(msg, list):
        return [_pb_args(v) for v in msg]
    return msg


def _json_args(msg):
    """Foxglove JSON encoding: timestamps ``{sec, nsec}``, bytes as base64."""
    if isinstance(msg, dict):
        out = {}
        for k, v in msg.items():
            if k == "timestamp":
                out[k] = {"sec": v // 10 ** 9, "nsec": v % 10 ** 9}
            else:
                out[k] = _json_args(v)
        return out
    if isinstance(msg, list):
        return [_json_args(v) for v in msg]
    if isinstance(msg, bytes):
        return base64.b64encode(msg).decode()
    return msg


@pytest.fixture
def ros2_file():
    """``ros2_file(path, compression='zstd', chunk_size=...)`` -> a :class:`Ros2File` writer."""
    return Ros2File


@pytest.fixture
def foxglove_file():
    """``foxglove_file(path, 'protobuf' | 'json')`` -> a :class:`FoxgloveFile` writer."""
    return FoxgloveFile


@pytest.fixture
def ros2_helpers():
    """Message helpers: ``stamp``, ``quat_z``, ``tf_entry``."""
    return {"stamp": stamp, "quat_z": quat_z, "tf_entry": tf_entry}


@pytest.fixture
def ouster_file() -> Path:
    if not OUSTER.is_file():
        pytest.skip(f"shared data {OUSTER} is absent")
    return OUSTER
