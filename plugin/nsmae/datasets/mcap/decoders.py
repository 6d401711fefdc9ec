"""Decoding MCAP messages into arrays: point clouds, images, camera calibration and transforms.

One :class:`ChannelDecoder` per channel turns message bytes into a native object with the decoder of the
channel's message encoding, then into the plain records below, whatever the schema family:

==========================  ======================================  ==========================================
record                      ROS 1 (``ros1``) and ROS 2 (``cdr``)    Foxglove (``protobuf`` or ``json``)
==========================  ======================================  ==========================================
:class:`PointCloud`         ``sensor_msgs/PointCloud2``             ``foxglove.PointCloud``
:class:`ImageMsg` (raw)     ``sensor_msgs/Image``                   ``foxglove.RawImage``
:class:`ImageMsg` (coded)   ``sensor_msgs/CompressedImage``         ``foxglove.CompressedImage``
:class:`CameraInfo`         ``sensor_msgs/CameraInfo``              ``foxglove.CameraCalibration``
:class:`Transform` list     ``tf2_msgs/TFMessage``                  ``foxglove.FrameTransform(s)``
==========================  ======================================  ==========================================

ROS 1 messages are decoded with ``mcap_ros1`` and ROS 2 CDR messages with ``mcap_ros2`` (both from the schema text
stored in the file, so any message definition works); Foxglove JSON with :mod:`json` (``bytes`` fields are base64);
Foxglove protobuf with ``google.protobuf``'s descriptor pool built from the schema's FileDescriptorSet (optional:
``pip install protobuf``). Schema names are compared without ROS 2's ``/msg/`` (``sensor_msgs/msg/Image`` is
``sensor_msgs/Image``).

Point clouds are decoded without a loop over points: the fields become a NumPy structured dtype (names, offsets,
``itemsize = point_step``, the byte order of ``is_bigendian``; ROS ``count > 1`` fields become sub-arrays) read
with :func:`numpy.frombuffer`, and rows padded beyond ``width * point_step`` (``row_step``) are cut first.
Foxglove point clouds are little-endian, packed ``point_stride`` apart, and expressed in ``pose`` within
``frame_id`` (the pose is applied). Transforms map the child frame into the parent: ``p_parent = R p_child + t``
(ROS ``TransformStamped``: ``header.frame_id`` is the parent; Foxglove ``FrameTransform``: ``parent_frame_id``).
Quaternions are ``(x, y, z, w)`` as in both message families.

Images become RGB arrays (:func:`image_to_rgb`): ``rgb8``, ``rgba8``, ``bgr8``, ``bgra8``, ``8UC3`` (BGR),
``mono8``/``8UC1``, ``mono16``/``16UC1`` (either byte order), ``bayer_{rggb,bggr,gbrg,grbg}{8,16}``, ``uyvy`` /
``yuv422`` and ``yuyv`` / ``yuv422_yuy2``; compressed JPEG, PNG and WebP (by format string and magic bytes;
a JPEG without its end marker is refused as corrupt rather than decoded half grey).
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from nsmae.datasets.mcap.reader import ChannelInfo, SchemaInfo
from nsmae.errors import DataError
from nsmae.structures import quaternion_to_rotmat

__all__ = [
    "ChannelDecoder", "PointCloud", "ImageMsg", "CameraInfo", "Transform", "image_to_rgb", "decode_compressed",
    "schema_kind", "transform_matrix", "ROS_POINTFIELD_TYPES", "FOXGLOVE_NUMERIC_TYPES", "IMAGE_ENCODINGS",
]

#: sensor_msgs/PointField datatype -> NumPy base type (INT8=1 ... FLOAT64=8).
ROS_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_ROS_TYPE_NAMES = "INT8=1, UINT8=2, INT16=3, UINT16=4, INT32=5, UINT32=6, FLOAT32=7, FLOAT64=8"
#: foxglove.PackedElementField.NumericType -> NumPy base type (note UINT8=1, INT8=2: not ROS's order).
FOXGLOVE_NUMERIC_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
_FOX_TYPE_NAMES = {"UINT8": 1, "INT8": 2, "UINT16": 3, "INT16": 4, "UINT32": 5, "INT32": 6, "FLOAT32": 7,
                   "FLOAT64": 8}

# Bayer pattern (top-left 2x2, row-major) -> OpenCV code giving RGB. OpenCV names a pattern by the second row's
# two first pixels, so RGGB is "BG" (cv_bridge uses the same mapping).
_BAYER = {"rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB, "gbrg": cv2.COLOR_BayerGR2RGB,
          "grbg": cv2.COLOR_BayerGB2RGB}
IMAGE_ENCODINGS = ("rgb8", "rgba8", "bgr8", "bgra8", "8UC3", "mono8", "8UC1", "mono16", "16UC1", "uyvy", "yuv422",
                   "yuyv", "yuv422_yuy2") + tuple(f"bayer_{p}{b}" for p in _BAYER for b in (8, 16))

_KINDS = {
    "sensor_msgs/PointCloud2": "pointcloud", "foxglove.PointCloud": "pointcloud",
    "sensor_msgs/Image": "image", "foxglove.RawImage": "image",
    "sensor_msgs/CompressedImage": "compressed_image", "foxglove.CompressedImage": "compressed_image",
    "sensor_msgs/CameraInfo": "camera_info", "foxglove.CameraCalibration": "camera_info",
    "tf2_msgs/TFMessage": "tf", "foxglove.FrameTransform": "tf", "foxglove.FrameTransforms": "tf",
}
_HEADER_FIRST = {"sensor_msgs/PointCloud2", "sensor_msgs/Image", "sensor_msgs/CompressedImage",
                 "sensor_msgs/CameraInfo"}
_MISSING = object()


def schema_kind(name: str) -> str | None:
    """``pointcloud``, ``image``, ``compressed_image``, ``camera_info``, ``tf`` or None for a schema name."""
    return _KINDS.get(name.replace("/msg/", "/"))


def _get(obj: Any, *names: str, default: Any = _MISSING) -> Any:
    """The first of ``names`` present on ``obj`` (a dict or an object); ``default`` when none is."""
    for n in names:
        if isinstance(obj, dict):
            if n in obj:
                return obj[n]
        elif hasattr(obj, n):
            return getattr(obj, n)
    if default is _MISSING:
        raise KeyError(names[0])
    return default


def _stamp_ns(st: Any) -> int:
    """Nanoseconds of a ROS 1 / ROS 2 / Foxglove JSON / protobuf timestamp (None -> 0)."""
    if st is None:
        return 0
    sec = _get(st, "sec", "secs", "seconds", default=0)
    nsec = _get(st, "nanosec", "nsecs", "nsec", "nanos", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def _bytes(v: Any) -> bytes:
    if isinstance(v, str):  # JSON encodes bytes as base64
        return base64.b64decode(v)
    if isinstance(v, bytes | bytearray | memoryview):
        return bytes(v)
    return bytes(bytearray(v))  # a list of ints


def _frame(v: Any) -> str:
    return str(v or "").lstrip("/")


def transform_matrix(translation: Sequence[float], rotation_xyzw: Sequence[float]) -> np.ndarray:
    """The 4x4 float64 ``child2parent`` matrix of a translation and an ``(x, y, z, w)`` quaternion."""
    x, y, z, w = (float(v) for v in rotation_xyzw)
    m = np.eye(4)
    m[:3, :3] = quaternion_to_rotmat(np.array([w, x, y, z]))[0]
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def _vec(obj: Any, keys: str, default: float = 0.0) -> list[float]:
    return [float(_get(obj, k, default=default) or 0.0) if obj is not None else default for k in keys]


# ------------------------------------------------------------------------------------------------ records
@dataclass
class PointCloud:
    """A decoded point cloud, still packed: ``fields`` are ``(name, offset, numpy base type, count)``."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    point_step: int
    row_step: int
    is_bigendian: bool
    fields: list[tuple[str, int, str | int, int]]
    data: bytes
    pose: np.ndarray | None = None  # foxglove: points are in this pose within frame_id
    type_names: str = _ROS_TYPE_NAMES

    @property
    def num_points(self) -> int:
        return self.height * self.width

    def field_names(self) -> list[str]:
        return [f[0] for f in self.fields]

    def structured(self, names: Sequence[str], where: str) -> np.ndarray:
        """The (H * W,) structured array of the fields ``names`` (a view of ``data`` when rows are unpadded).

        Raises:
            DataError naming ``where`` and the field for an unknown field, an unsupported datatype, a field past
            ``point_step``, ``row_step < width * point_step`` or too few bytes.
        """
        by_name = {f[0]: f for f in self.fields}
        order = ">" if self.is_bigendian else "<"
        formats, offsets = [], []
        for n in names:
            if n not in by_name:
                raise DataError(f"{where}: the point cloud has no field {n!r} (fields: {self.field_names()})")
            _, off, base, count = by_name[n]
            if not isinstance(base, str):
                raise DataError(f"{where}: point field {n!r} has datatype {base}, which is not a supported point "
                                f"field type ({self.type_names})")
            count = max(1, int(count))
            size = np.dtype(base).itemsize * count
            if off < 0 or off + size > self.point_step:
                raise DataError(f"{where}: point field {n!r} ({base} x {count} at offset {off}) does not fit in "
                                f"point_step {self.point_step}")
            formats.append((order + base, (count,)) if count > 1 else order + base)
            offsets.append(int(off))
        dtype = np.dtype({"names": list(names), "formats": formats, "offsets": offsets, "itemsize": self.point_step})
        h, w, ps, rs = self.height, self.width, self.point_step, self.row_step
        if rs < w * ps:
            raise DataError(f"{where}: row_step {rs} is less than width * point_step = {w} * {ps}")
        if len(self.data) < h * rs - (rs - w * ps):  # the last row's padding may be left out
            raise DataError(f"{where}: the point cloud has {len(self.data)} data bytes, but height * row_step = "
                            f"{h} * {rs} = {h * rs} are needed (a truncated message?)")
        if rs == w * ps:
            return np.frombuffer(self.data, dtype=dtype, count=h * w)
        full = np.frombuffer(self.data, dtype=np.uint8, count=min(len(self.data), h * rs))
        if len(full) < h * rs:
            full = np.concatenate([full, np.zeros(h * rs - len(full), np.uint8)])
        rows = np.ascontiguousarray(full.reshape(h, rs)[:, : w * ps])  # cut the row padding
        return rows.view(dtype).reshape(h * w)

    def columns(self, names: Sequence[str], where: str) -> np.ndarray:
        """(P, len(names)) float64 of the given fields (first element of multi-count fields), pose applied to xyz."""
        arr = self.structured(list(dict.fromkeys(names)), where)
        out = np.empty((len(arr), len(names)), dtype=np.float64)
        for i, n in enumerate(names):
            col = arr[n]
            out[:, i] = col[:, 0] if col.ndim == 2 else col
        if self.pose is not None and {"x", "y", "z"} <= set(names) and not np.allclose(self.pose, np.eye(4)):
            ix = [list(names).index(c) for c in "xyz"]
            out[:, ix] = out[:, ix] @ self.pose[:3, :3].T + self.pose[:3, 3]
        return out


@dataclass
class ImageMsg:
    """A decoded image message: raw (``encoding``, ``step``) or compressed (``format``; width/height 0)."""

    stamp_ns: int
    frame_id: str
    compressed: bool
    data: bytes
    encoding: str = ""
    format: str = ""
    width: int = 0
    height: int = 0
    step: int = 0
    is_bigendian: bool = False


@dataclass
class CameraInfo:
    """Calibration: ``K`` (3, 3), ``P`` (3, 4), ``D``, ``distortion_model``, image ``width`` x ``height``."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    P: np.ndarray
    D: np.ndarray
    distortion_model: str


@dataclass
class Transform:
    """One transform: child frame into parent frame at ``stamp_ns``; ``rotation`` is ``(x, y, z, w)``."""

    stamp_ns: int
    parent: str
    child: str
    translation: np.ndarray
    rotation: np.ndarray


# ------------------------------------------------------------------------------------------------ images
def _check_magic(data: bytes, fmt: str, where: str) -> str:
    if data[:3] == b"\xff\xd8\xff":
        if b"\xff\xd9" not in data[-4096:].rstrip(b"\x00")[-64:]:  # end-of-image marker (zero padding allowed)
            raise DataError(f"{where}: corrupt JPEG ({len(data)} bytes): no end-of-image marker, the data is cut")
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            raise DataError(f"{where}: corrupt PNG ({len(data)} bytes): no IEND chunk, the data is cut")
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    f = fmt.lower()
    if "jpeg" in f or "jpg" in f:
        raise DataError(f"{where}: corrupt JPEG ({len(data)} bytes): it does not start with the JPEG marker "
                        f"(starts {data[:4]!r})")
    if "png" in f:
        raise DataError(f"{where}: corrupt PNG ({len(data)} bytes): no PNG signature (starts {data[:8]!r})")
    raise DataError(f"{where}: unsupported compressed image format {fmt!r} (supported: jpeg, png, webp)")


def decode_compressed(data: bytes, fmt: str, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a JPEG / PNG / WebP message (``fmt`` is the message's format string).

    Raises:
        DataError naming ``where`` for an unsupported format (``compressedDepth``, ``avif``, ...) or corrupt data.
    """
    if "compresseddepth" in fmt.lower().replace(" ", ""):
        raise DataError(f"{where}: unsupported compressed image format {fmt!r} (compressedDepth depth images are "
                        f"not camera images; supported: jpeg, png, webp)")
    _check_magic(data, fmt, where)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{where}: corrupt {fmt or 'compressed'} image ({len(data)} bytes): OpenCV cannot decode it")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_to_rgb(img: ImageMsg, where: str) -> np.ndarray:
    """(H, W, 3) RGB of an image message: uint8, or uint16 for 16-bit encodings.

    Raises:
        DataError naming ``where`` and the encoding when it is unsupported or the data is too short.
    """
    if img.compressed:
        return decode_compressed(img.data, img.format, where)
    enc, h, w, step = img.encoding, img.height, img.width, img.step
    el = enc.lower()
    if el in ("rgb8", "bgr8", "8uc3"):
        ch, dt = 3, np.uint8
    elif el in ("rgba8", "bgra8", "8uc4"):
        ch, dt = 4, np.uint8
    elif el in ("mono8", "8uc1") or (el.startswith("bayer_") and el.endswith("8")):
        ch, dt = 1, np.uint8
    elif el in ("mono16", "16uc1") or (el.startswith("bayer_") and el.endswith("16")):
        ch, dt = 1, np.dtype(">u2" if img.is_bigendian else "<u2")
    elif el in ("uyvy", "yuv422", "yuyv", "yuv422_yuy2"):
        ch, dt = 2, np.uint8
    else:
        raise DataError(f"{where}: unsupported image encoding {enc!r} (supported: {', '.join(IMAGE_ENCODINGS)})")
    if el.startswith("bayer_") and el[6:10] not in _BAYER:
        raise DataError(f"{where}: unsupported image encoding {enc!r} (supported: {', '.join(IMAGE_ENCODINGS)})")
    itemsize = np.dtype(dt).itemsize
    row = w * ch * itemsize
    step = step or row
    if step < row or len(img.data) < (h - 1) * step + row or h <= 0 or w <= 0:
        raise DataError(f"{where}: {enc} image {w}x{h} (step {step}) needs {(h - 1) * step + row} bytes, the "
                        f"message has {len(img.data)}")
    buf = np.frombuffer(img.data, np.uint8, count=min(len(img.data), h * step))
    if len(buf) < h * step:
        buf = np.concatenate([buf, np.zeros(h * step - len(buf), np.uint8)])
    rows = np.ascontiguousarray(buf.reshape(h, step)[:, :row])
    arr = rows.view(dt).reshape(h, w, ch) if ch > 1 else rows.view(dt).reshape(h, w)
    if dt not in (np.uint8,):
        arr = arr.astype(np.uint16)  # native byte order
    if el in ("rgb8",):
        return arr
    if el in ("bgr8", "8uc3"):
        return arr[..., ::-1].copy()
    if el == "rgba8":
        return arr[..., :3].copy()
    if el in ("bgra8", "8uc4"):
        return arr[..., 2::-1].copy()
    if el.startswith("bayer_"):
        return cv2.cvtColor(np.ascontiguousarray(arr), _BAYER[el[6:10]])
    if el in ("uyvy", "yuv422"):
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_YUV2RGB_UYVY)
    if el in ("yuyv", "yuv422_yuy2"):
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_YUV2RGB_YUY2)
    return np.repeat(arr[..., None], 3, axis=2)  # mono


# ------------------------------------------------------------------------------------------------ protobuf
def _protobuf_class(schema: SchemaInfo, where: str):
    try:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    except ImportError as e:
        raise DataError(f"{where}: the schema {schema.name!r} is protobuf-encoded; reading it needs the protobuf "
                        f"package: pip install protobuf") from e
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        pending = {f.name: f for f in fds.file}
        added: set[str] = set()
        while pending:  # dependencies first
            ready = [n for n, f in pending.items() if all(d in added or d not in pending for d in f.dependency)]
            if not ready:
                raise DataError(f"{where}: the FileDescriptorSet of {schema.name!r} has circular imports")
            for n in ready:
                for dep in pending[n].dependency:
                    if dep not in added and dep not in pending:
                        _add_well_known(pool, dep, added, where, schema.name)
                pool.Add(pending.pop(n))
                added.add(n)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    except DataError:
        raise
    except Exception as e:  # protobuf raises TypeError / KeyError / DecodeError for a bad descriptor set
        raise DataError(f"{where}: cannot build the protobuf message {schema.name!r} from the schema's "
                        f"FileDescriptorSet: {e}") from e


def _add_well_known(pool, name: str, added: set, where: str, schema: str) -> None:
    """Add a google/protobuf/*.proto that a descriptor set imports without including it."""
    from google.protobuf import descriptor_pb2, duration_pb2, timestamp_pb2

    known = {"google/protobuf/timestamp.proto": timestamp_pb2, "google/protobuf/duration.proto": duration_pb2}
    if name not in known:
        raise DataError(f"{where}: the FileDescriptorSet of {schema!r} imports {name!r} but does not contain it")
    fdp = descriptor_pb2.FileDescriptorProto()
    known[name].DESCRIPTOR.CopyToProto(fdp)
    pool.Add(fdp)
    added.add(name)


def _pb_to_dict(msg) -> dict:
    """A protobuf message as nested dicts (bytes kept as bytes, enums as ints, unset sub-messages as None)."""
    out = {}
    for fd in msg.DESCRIPTOR.fields:
        v = getattr(msg, fd.name)
        repeated = getattr(fd, "is_repeated", None)
        repeated = fd.label == fd.LABEL_REPEATED if repeated is None else repeated
        if fd.message_type is not None:
            if repeated:
                out[fd.name] = [_pb_to_dict(x) for x in v]
            else:
                out[fd.name] = _pb_to_dict(v) if msg.HasField(fd.name) else None
        elif repeated:
            out[fd.name] = list(v)
        else:
            out[fd.name] = v
    return out


# ------------------------------------------------------------------------------------------------ decoder
class ChannelDecoder:
    """Decodes the messages of one channel (picklable: the native decoder is built lazily, per process).

    Args:
        schema: the channel's schema (None for schemaless channels: refused).
        channel: the channel.
        where: a prefix for error messages (file and topic).
    Raises:
        DataError naming the topic and the encoding when the message encoding is not ros1, cdr, json or protobuf.
    """

    ENCODINGS = ("ros1", "cdr", "json", "protobuf")

    def __init__(self, schema: SchemaInfo | None, channel: ChannelInfo, where: str = ""):
        self.schema, self.channel = schema, channel
        self.where = where or f"topic {channel.topic!r}"
        self.name = schema.name.replace("/msg/", "/") if schema else ""
        self.kind = schema_kind(self.name) if schema else None
        if channel.message_encoding not in self.ENCODINGS:
            raise DataError(f"{self.where}: unsupported message encoding {channel.message_encoding!r} "
                            f"(schema {self.name!r}; supported: {', '.join(self.ENCODINGS)})")
        if schema is None:
            raise DataError(f"{self.where}: the channel has no schema; cannot decode {channel.message_encoding} "
                            f"messages without one")
        self._fn: Callable[[bytes], Any] | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_fn": None}

    def _native(self) -> Callable[[bytes], Any]:
        if self._fn is not None:
            return self._fn
        enc = self.channel.message_encoding
        if enc == "ros1":
            from mcap_ros1.decoder import DecoderFactory

            fn = DecoderFactory().decoder_for(enc, self._mcap_schema())
        elif enc == "cdr":
            if self.schema.encoding != "ros2msg":
                raise DataError(f"{self.where}: unsupported schema encoding {self.schema.encoding!r} for CDR "
                                f"messages of {self.name!r} (supported: ros2msg)")
            from mcap_ros2.decoder import DecoderFactory

            fn = DecoderFactory().decoder_for(enc, self._mcap_schema())
        elif enc == "json":
            fn = json.loads
        else:
            cls = _protobuf_class(self.schema, self.where)

            def fn(data: bytes, _cls=cls):
                return _pb_to_dict(_cls.FromString(data))
        if fn is None:
            raise DataError(f"{self.where}: no decoder for {enc} messages with a {self.schema.encoding!r} schema "
                            f"{self.name!r}")
        self._fn = fn
        return fn

    def _mcap_schema(self):
        from mcap.records import Schema

        return Schema(id=self.schema.id, name=self.schema.name, encoding=self.schema.encoding, data=self.schema.data)

    def decode(self, data: bytes) -> Any:
        """The native decoded message (a ROS object, or dicts for JSON / protobuf)."""
        try:
            return self._native()(data)
        except DataError:
            raise
        except Exception as e:  # decoders raise struct.error, ValueError, DecodeError, ... for bad bytes
            raise DataError(f"{self.where}: cannot decode a {self.channel.message_encoding} {self.name!r} message "
                            f"of {len(data)} bytes: {e}") from e

    def _expect(self, *kinds: str) -> None:
        if self.kind not in kinds:
            raise DataError(f"{self.where}: schema {self.name!r} is not a {' / '.join(kinds)} message type "
                            f"(supported: {', '.join(k for k, v in _KINDS.items() if v in kinds)})")

    def stamp(self, data: bytes) -> int:
        """The header / timestamp (ns) of a message; ROS headers are read without decoding the message."""
        enc = self.channel.message_encoding
        if self.name in _HEADER_FIRST:
            if enc == "ros1" and len(data) >= 12:
                secs, nsecs = struct.unpack_from("<II", data, 4)  # after uint32 seq
                return secs * 1_000_000_000 + nsecs
            if enc == "cdr" and len(data) >= 12 and data[1] in (0, 1):  # CDR_BE / CDR_LE encapsulation
                sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
                return sec * 1_000_000_000 + nsec
        msg = self.decode(data)
        if self.kind == "tf":
            tfs = self._transforms(msg)
            return tfs[0].stamp_ns if tfs else 0
        hdr = _get(msg, "header", default=None)
        if hdr is not None:
            return _stamp_ns(_get(hdr, "stamp", default=None))
        return _stamp_ns(_get(msg, "timestamp", default=None))

    def pointcloud(self, data: bytes) -> PointCloud:
        """The :class:`PointCloud` of a PointCloud2 / foxglove.PointCloud message."""
        self._expect("pointcloud")
        m = self.decode(data)
        if self.name == "foxglove.PointCloud":
            stride = int(_get(m, "point_stride"))
            raw = _bytes(_get(m, "data"))
            fields = []
            for f in _get(m, "fields", default=[]) or []:
                t = _get(f, "type", default=0)
                t = _FOX_TYPE_NAMES.get(t, 0) if isinstance(t, str) else int(t)
                fields.append((str(_get(f, "name")), int(_get(f, "offset")), FOXGLOVE_NUMERIC_TYPES.get(t, t), 1))
            if stride <= 0:
                raise DataError(f"{self.where}: foxglove.PointCloud point_stride is {stride}")
            n = len(raw) // stride
            pose = _get(m, "pose", default=None)
            mat = None
            if pose is not None:
                pos, ori = _get(pose, "position", default=None), _get(pose, "orientation", default=None)
                q = _vec(ori, "xyzw")
                if ori is None or not any(q):
                    q = [0.0, 0.0, 0.0, 1.0]
                mat = transform_matrix(_vec(pos, "xyz"), q)
            return PointCloud(_stamp_ns(_get(m, "timestamp", default=None)), _frame(_get(m, "frame_id", default="")),
                              1, n, stride, n * stride, False, fields, raw, mat,
                              "UINT8=1, INT8=2, UINT16=3, INT16=4, UINT32=5, INT32=6, FLOAT32=7, FLOAT64=8")
        hdr = _get(m, "header")
        fields = [(str(_get(f, "name")), int(_get(f, "offset")),
                   ROS_POINTFIELD_TYPES.get(int(_get(f, "datatype")), int(_get(f, "datatype"))),
                   int(_get(f, "count", default=1))) for f in _get(m, "fields")]
        return PointCloud(_stamp_ns(_get(hdr, "stamp")), _frame(_get(hdr, "frame_id")), int(_get(m, "height")),
                          int(_get(m, "width")), int(_get(m, "point_step")), int(_get(m, "row_step")),
                          bool(_get(m, "is_bigendian")), fields, _bytes(_get(m, "data")))

    def image(self, data: bytes) -> ImageMsg:
        """The :class:`ImageMsg` of an Image / CompressedImage / foxglove.RawImage / foxglove.CompressedImage."""
        self._expect("image", "compressed_image")
        m = self.decode(data)
        if self.name.startswith("foxglove."):
            stamp, frame = _stamp_ns(_get(m, "timestamp", default=None)), _frame(_get(m, "frame_id", default=""))
        else:
            hdr = _get(m, "header")
            stamp, frame = _stamp_ns(_get(hdr, "stamp")), _frame(_get(hdr, "frame_id"))
        if self.kind == "compressed_image":
            return ImageMsg(stamp, frame, True, _bytes(_get(m, "data")), format=str(_get(m, "format", default="")))
        return ImageMsg(stamp, frame, False, _bytes(_get(m, "data")), encoding=str(_get(m, "encoding")),
                        width=int(_get(m, "width")), height=int(_get(m, "height")), step=int(_get(m, "step")),
                        is_bigendian=bool(_get(m, "is_bigendian", default=False)))

    def camera_info(self, data: bytes) -> CameraInfo:
        """The :class:`CameraInfo` of a CameraInfo (ROS 1 ``K``/``P``/``D``, ROS 2 ``k``/``p``/``d``) or
        foxglove.CameraCalibration message."""
        self._expect("camera_info")
        m = self.decode(data)
        if self.name.startswith("foxglove."):
            stamp, frame = _stamp_ns(_get(m, "timestamp", default=None)), _frame(_get(m, "frame_id", default=""))
        else:
            hdr = _get(m, "header")
            stamp, frame = _stamp_ns(_get(hdr, "stamp")), _frame(_get(hdr, "frame_id"))
        k = np.asarray(list(_get(m, "k", "K")), dtype=np.float64)
        p = np.asarray(list(_get(m, "p", "P", default=[]) or []), dtype=np.float64)
        if k.size != 9:
            raise DataError(f"{self.where}: camera info K has {k.size} values, expected 9 (3x3 row-major)")
        p = p.reshape(3, 4) if p.size == 12 else np.concatenate([k.reshape(3, 3), np.zeros((3, 1))], axis=1)
        return CameraInfo(stamp, frame, int(_get(m, "width")), int(_get(m, "height")), k.reshape(3, 3), p,
                          np.asarray(list(_get(m, "d", "D", default=[]) or []), dtype=np.float64),
                          str(_get(m, "distortion_model", default="")))

    def _transforms(self, m: Any) -> list[Transform]:
        out = []
        if self.name == "foxglove.FrameTransform":
            items, fox = [m], True
        elif self.name == "foxglove.FrameTransforms":
            items, fox = list(_get(m, "transforms", default=[]) or []), True
        else:
            items, fox = list(_get(m, "transforms")), False
        for t in items:
            if fox:
                stamp, parent, child = (_stamp_ns(_get(t, "timestamp", default=None)),
                                        _get(t, "parent_frame_id"), _get(t, "child_frame_id"))
                tr, rot = _get(t, "translation", default=None), _get(t, "rotation", default=None)
            else:
                hdr = _get(t, "header")
                stamp, parent, child = _stamp_ns(_get(hdr, "stamp")), _get(hdr, "frame_id"), _get(t, "child_frame_id")
                tf = _get(t, "transform")
                tr, rot = _get(tf, "translation"), _get(tf, "rotation")
            q = np.array(_vec(rot, "xyzw"), dtype=np.float64)
            if rot is None:
                q = np.array([0.0, 0.0, 0.0, 1.0])
            out.append(Transform(stamp, _frame(parent), _frame(child), np.array(_vec(tr, "xyz")), q))
        return out

    def transforms(self, data: bytes) -> list[Transform]:
        """The :class:`Transform` list of a TFMessage / foxglove.FrameTransform(s) message."""
        self._expect("tf")
        return self._transforms(self.decode(data))
