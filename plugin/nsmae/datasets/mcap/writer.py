"""Writing nsmae datasets as ROS 2 MCAP logs (the ``ros2`` profile, CDR messages, ``ros2msg`` schemas).

:class:`Ros2McapWriter` writes ``sensor_msgs/msg/PointCloud2`` (float32 fields, little-endian, unorganised),
``sensor_msgs/msg/CompressedImage`` (PNG or JPEG bytes as given), ``sensor_msgs/msg/CameraInfo`` (K, ``P = [K | 0]``,
no distortion: the images are already rectified) and ``tf2_msgs/msg/TFMessage`` (``/tf_static`` and ``/tf``) with
the ``mcap_ros2`` library's writer and the message definitions of ROS 2's ``common_interfaces``
(:data:`ROS2_MSGDEFS`), so any ROS 2 tool (``ros2 bag play``, Foxglove) reads the result.

:func:`export_infos_to_mcap` writes an info file (docs/dataset_format.md; e.g. the synthetic dataset) as one log:
frames ``map`` (global), ``base_link`` (ego), ``LIDAR_TOP`` and one optical frame per camera (named after the
camera). ``lidar2ego`` and each ``cam2ego`` go to ``/tf_static`` when they are the same for every sample, to
``/tf`` otherwise; ``ego2global`` goes to ``/tf`` at every lidar stamp, and, when a camera's stamp differs from
the sweep's, also at the camera stamp, chosen so that the TF tree gives back the info's ``cam2lidar`` exactly
(``ego2global(t_cam) = ego2global(t_lidar) @ lidar2ego @ cam2lidar @ inv(cam2ego)``). Scenes follow each other in
time (each shifted to start ``scene_gap`` seconds after the previous one ended, the first at ``start_time``).
Keyframes only: sweeps are not exported. Reading the file back with :class:`~nsmae.datasets.mcap.McapDataset`
(``lidar=dict(topic='/LIDAR_TOP/points', features=point_features)``, ``ego_frame='base_link'``,
``global_frame='map'``) gives the same points (float32), images (bit-exact for PNG), intrinsics and transforms.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nsmae.datasets.infos import load_infos, resolve_path
from nsmae.errors import DataError
from nsmae.structures import CLASS_COLOURS, rotmat_to_quaternion

__all__ = ["Ros2McapWriter", "export_infos_to_mcap", "ROS2_MSGDEFS", "LIDAR_FRAME", "EGO_FRAME", "GLOBAL_FRAME"]

LIDAR_FRAME, EGO_FRAME, GLOBAL_FRAME = "LIDAR_TOP", "base_link", "map"
_SEP = "\n" + "=" * 80 + "\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_TIME = "int32 sec\nuint32 nanosec\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


#: ROS 2 message definitions (``common_interfaces``) as ``mcap_ros2`` / rosbag2 store them: the type's own
#: definition, then each dependency after a ``MSG: pkg/Type`` separator.
ROS2_MSGDEFS = {
    "sensor_msgs/msg/PointCloud2": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("sensor_msgs/PointField", "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\n"
                                   "uint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
                                   "string name\nuint32 offset\nuint8 datatype\nuint32 count\n")),
    "sensor_msgs/msg/CompressedImage": _msgdef(
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)),
    "sensor_msgs/msg/CameraInfo": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("sensor_msgs/RegionOfInterest", "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
                                         "bool do_rectify\n")),
    # visualization_msgs/Marker as ROS 2 Foxy / Galactic define it (later distributions add texture and mesh-file
    # fields; the definition travels with the file, so every reader decodes it).
    "visualization_msgs/msg/MarkerArray": _msgdef(
        "Marker[] markers\n",
        ("visualization_msgs/Marker",
         "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\n"
         "int32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\n"
         "int32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
         "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
         "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n"
         "bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n"
         "string mesh_resource\nbool mesh_use_embedded_materials\n"),
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n"),
        ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("std_msgs/ColorRGBA", "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"),
        ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n")),
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n")),
}


#: JSON schema of the ``foxglove.SceneUpdate`` messages written here (the fields of Foxglove's published
#: SceneUpdate / SceneEntity / CubePrimitive / TextPrimitive schemas that boxes use; JSON encoding).
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "$comment": "Boxes written by nsmae; field names as Foxglove's published foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": {"$ref": "#/$defs/time"}, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": {"$ref": "#/$defs/duration"}, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": {"type": "object", "properties": {
                "key": {"type": "string"}, "value": {"type": "string"}}}},
            "cubes": {"type": "array", "items": {"type": "object", "properties": {
                "pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/vector3"},
                "color": {"$ref": "#/$defs/color"}}}},
            "texts": {"type": "array", "items": {"type": "object", "properties": {
                "pose": {"$ref": "#/$defs/pose"}, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "color": {"$ref": "#/$defs/color"},
                "text": {"type": "string"}}}},
        }}},
    },
    "$defs": {
        "time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "duration": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "vector3": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
        "pose": {"type": "object", "properties": {
            "position": {"$ref": "#/$defs/vector3"},
            "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}},
        "color": {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}},
    },
}


def _box_poses(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (M, 3) and (x, y, z, w) quaternions (M, 4) of lidar boxes (x, y, z, dx, dy, dz, yaw, ...)."""
    yaw = boxes[:, 6]
    quat = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    return boxes[:, :3], quat


def _stamp(ns: int) -> dict:
    ns = int(ns)
    if ns < 0:
        raise DataError(f"Ros2McapWriter: ROS 2 stamps must be >= 0, got {ns} ns (set a later start_time)")
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


#: the Marker fields a box or text marker leaves at their defaults
_EMPTY_MARKER = {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0,
                                                                                     "w": 1.0}},
                 "scale": {"x": 0.0, "y": 0.0, "z": 0.0}, "color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0},
                 "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [], "colors": [], "text": "",
                 "mesh_resource": "", "mesh_use_embedded_materials": False}


def _tf_entry(parent: str, child: str, child2parent: np.ndarray, stamp_ns: int) -> dict:
    m = np.asarray(child2parent, np.float64)
    w, x, y, z = rotmat_to_quaternion(m[:3, :3])[0]
    return {"header": {"stamp": _stamp(stamp_ns), "frame_id": parent}, "child_frame_id": child,
            "transform": {"translation": {"x": m[0, 3], "y": m[1, 3], "z": m[2, 3]},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}}


class Ros2McapWriter:
    """A ROS 2 MCAP file of point clouds, compressed images, camera infos and TF.

    Args:
        path: output ``.mcap``.
        compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
        chunk_size: bytes of messages per chunk.
    """

    def __init__(self, path: str | os.PathLike, compression: str = "zstd", chunk_size: int = 4 * 2 ** 20):
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise DataError(f"Ros2McapWriter: compression must be one of {sorted(comp)}, got {compression!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp[compression])
        self._schemas = {name: self._w.register_msgdef(name, text) for name, text in ROS2_MSGDEFS.items()}
        self._scene_schema: int | None = None  # foxglove.SceneUpdate (JSON), registered with the first boxes
        self._json_channels: dict[str, int] = {}

    def pointcloud(self, topic: str, stamp_ns: int, frame: str, points: np.ndarray, names: Sequence[str],
                   log_time: int | None = None) -> None:
        """(P, F) points as float32 fields ``names`` (offsets 4 i, point_step 4 F, little-endian, height 1)."""
        pts = np.ascontiguousarray(np.asarray(points, dtype="<f4"))
        if pts.ndim != 2 or pts.shape[1] != len(names):
            raise DataError(f"Ros2McapWriter: points of shape {pts.shape} do not match the fields {list(names)}")
        n, f = pts.shape
        msg = {"header": {"stamp": _stamp(stamp_ns), "frame_id": frame}, "height": 1, "width": n,
               "fields": [{"name": nm, "offset": 4 * i, "datatype": 7, "count": 1} for i, nm in enumerate(names)],
               "is_bigendian": False, "point_step": 4 * f, "row_step": 4 * f * n, "data": pts.tobytes(),
               "is_dense": bool(np.isfinite(pts).all())}
        self._write(topic, "sensor_msgs/msg/PointCloud2", msg, stamp_ns, log_time)

    def compressed_image(self, topic: str, stamp_ns: int, frame: str, data: bytes, fmt: str,
                         log_time: int | None = None) -> None:
        """A CompressedImage with ``format`` ``fmt`` (``png`` / ``jpeg``) and the bytes as given."""
        msg = {"header": {"stamp": _stamp(stamp_ns), "frame_id": frame}, "format": fmt, "data": bytes(data)}
        self._write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns, log_time)

    def camera_info(self, topic: str, stamp_ns: int, frame: str, k: np.ndarray, width: int, height: int,
                    log_time: int | None = None) -> None:
        """A CameraInfo of a rectified pinhole camera: ``k``, ``r = I``, ``p = [k | 0]``, ``plumb_bob`` with d = 0."""
        k = np.asarray(k, np.float64).reshape(3, 3)
        p = np.concatenate([k, np.zeros((3, 1))], axis=1)
        msg = {"header": {"stamp": _stamp(stamp_ns), "frame_id": frame}, "height": int(height), "width": int(width),
               "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k.reshape(-1).tolist(),
               "r": np.eye(3).reshape(-1).tolist(), "p": p.reshape(-1).tolist(), "binning_x": 0, "binning_y": 0,
               "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        self._write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns, log_time)

    def transforms(self, stamp_ns: int, entries: Sequence[tuple[str, str, np.ndarray]], static: bool = False,
                   log_time: int | None = None) -> None:
        """One TFMessage of ``(parent, child, child2parent 4x4)`` entries on ``/tf_static`` or ``/tf``."""
        msg = {"transforms": [_tf_entry(p, c, m, stamp_ns) for p, c, m in entries]}
        self._write("/tf_static" if static else "/tf", "tf2_msgs/msg/TFMessage", msg, stamp_ns, log_time)

    def boxes(self, topic: str, stamp_ns: int, frame: str, boxes: np.ndarray, labels: np.ndarray,
              class_names: Sequence[str], scores: np.ndarray | None = None, log_time: int | None = None,
              lifetime_s: float = 0.0, scene_update: bool = True) -> None:
        """3D boxes as a ``foxglove.SceneUpdate`` on ``<topic>/scene`` and a ``visualization_msgs/MarkerArray``
        on ``<topic>/markers``: one cube per box in its class colour (nsmae.structures.CLASS_COLOURS), and a
        label text (class, and score when given) above it.

        Args:
            boxes: (M, >= 7) lidar-frame boxes (x, y, z gravity centre, dx, dy, dz, yaw, ...) in ``frame``.
            labels: (M,) indices into ``class_names``; scores: optional (M,) confidences (predictions).
            lifetime_s: how long the boxes stay shown (0: until the next message on the topic replaces them).
            scene_update: also write the SceneUpdate. It is JSON-encoded (MCAP allows an encoding per channel and
                Foxglove reads it); a reader that decodes every message with ROS 2's decoder alone should select
                topics, or the file can be written without it.
        """
        boxes = np.asarray(boxes, np.float64).reshape(-1, max(7, np.asarray(boxes).shape[-1] if len(boxes) else 7))
        labels = np.asarray(labels, np.int64).reshape(-1)
        if len(labels) != len(boxes) or (scores is not None and len(scores) != len(boxes)):
            raise DataError(f"Ros2McapWriter.boxes: {len(boxes)} boxes, {len(labels)} labels and "
                            f"{'no' if scores is None else len(scores)} scores on {topic!r}")
        if len(labels) and (labels.min() < 0 or labels.max() >= len(class_names)):
            raise DataError(f"Ros2McapWriter.boxes: labels {labels.min()}..{labels.max()} on {topic!r} do not index "
                            f"the {len(class_names)} class names")
        centre, quat = _box_poses(boxes)
        stamp = _stamp(stamp_ns)
        life = {"sec": int(lifetime_s), "nsec": int(round((lifetime_s % 1) * 1e9))}
        entities, markers = [], [{"header": {"stamp": stamp, "frame_id": frame}, "ns": "", "id": 0, "type": 1,
                                  "action": 3, **_EMPTY_MARKER}]  # DELETEALL, then this message's boxes
        for i in range(len(boxes)):
            name = str(class_names[labels[i]])
            r, g, b = (c / 255.0 for c in CLASS_COLOURS.get(name, (255, 255, 255)))
            text = name if scores is None else f"{name} {float(scores[i]):.2f}"
            pose = {"position": dict(zip("xyz", map(float, centre[i]))),
                    "orientation": dict(zip("xyzw", map(float, quat[i])))}
            top = {"position": {"x": float(centre[i, 0]), "y": float(centre[i, 1]),
                                "z": float(centre[i, 2] + boxes[i, 5] / 2 + 0.3)},
                   "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
            size = {"x": float(boxes[i, 3]), "y": float(boxes[i, 4]), "z": float(boxes[i, 5])}
            entities.append({
                "timestamp": {"sec": stamp["sec"], "nsec": stamp["nanosec"]}, "frame_id": frame, "id": f"{topic}/{i}",
                "lifetime": life, "frame_locked": False,
                "metadata": [{"key": "class", "value": name}]
                + ([] if scores is None else [{"key": "score", "value": f"{float(scores[i]):.4f}"}]),
                "cubes": [{"pose": pose, "size": size, "color": {"r": r, "g": g, "b": b, "a": 0.4}}],
                "texts": [{"pose": top, "billboard": True, "font_size": 14.0, "scale_invariant": True,
                           "color": {"r": r, "g": g, "b": b, "a": 1.0}, "text": text}],
            })
            head = {"header": {"stamp": stamp, "frame_id": frame}, "ns": topic, "action": 0, **_EMPTY_MARKER,
                    "lifetime": {"sec": life["sec"], "nanosec": life["nsec"]}}
            markers.append({**head, "id": 2 * i, "type": 1, "pose": pose, "scale": size,
                            "color": {"r": r, "g": g, "b": b, "a": 0.4}})
            markers.append({**head, "id": 2 * i + 1, "type": 9, "pose": top, "scale": {"x": 0.0, "y": 0.0, "z": 0.6},
                            "color": {"r": r, "g": g, "b": b, "a": 1.0}, "text": text})
        t = int(stamp_ns if log_time is None else log_time)
        self._write(f"{topic}/markers", "visualization_msgs/msg/MarkerArray", {"markers": markers}, stamp_ns, log_time)
        if not scene_update:
            return
        if self._scene_schema is None:
            self._scene_schema = self._w._writer.register_schema(
                name="foxglove.SceneUpdate", encoding="jsonschema", data=json.dumps(SCENE_UPDATE_SCHEMA).encode())
        channel = self._json_channels.get(f"{topic}/scene")
        if channel is None:
            channel = self._w._writer.register_channel(topic=f"{topic}/scene", message_encoding="json",
                                                       schema_id=self._scene_schema)
            self._json_channels[f"{topic}/scene"] = channel
        self._w._writer.add_message(channel_id=channel, log_time=t, publish_time=t,
                                    data=json.dumps({"deletions": [], "entities": entities}).encode())

    def _write(self, topic: str, schema: str, msg: dict, stamp_ns: int, log_time: int | None) -> None:
        t = int(stamp_ns if log_time is None else log_time)
        self._w.write_message(topic, self._schemas[schema], msg, log_time=t, publish_time=t)

    def close(self) -> None:
        """Write the summary and close the file."""
        if self._fh is not None:
            self._w.finish()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> Ros2McapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _image_format(data: bytes, path: str) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    raise DataError(f"export_infos_to_mcap: image {path} is neither PNG nor JPEG (starts {data[:8]!r})")


def _constant(mats: list[np.ndarray], atol: float = 1e-9) -> bool:
    return all(np.allclose(m, mats[0], atol=atol, rtol=0) for m in mats[1:])


def export_infos_to_mcap(infos: str | os.PathLike, out: str | os.PathLike, data_root: str | os.PathLike | None = None,
                         cameras: Sequence[str] | None = None, scenes: Sequence[str] | None = None,
                         start_time: float = 1.0, scene_gap: float = 10.0, compression: str = "zstd",
                         predictions: Sequence[dict] | None = None, score_thr: float = 0.3,
                         class_names: Sequence[str] | None = None, scene_update: bool = True) -> dict:
    """Write the samples of an info file as one ROS 2 MCAP (see the module docstring for the layout).

    Args:
        infos: the info file.
        out: the ``.mcap`` to write.
        data_root: the folder the info's paths are relative to (default: the info file's folder).
        cameras: cameras to export (default: all of ``metainfo.cameras``).
        scenes: scene tokens to export (default: all, in file order).
        start_time: stamp (s) of the first scene's first sample.
        scene_gap: seconds between the end of one scene and the start of the next.
        compression: chunk compression.
        predictions: optional detections (``test.py --out``'s ``predictions``: per sample ``sample_token``,
            ``boxes_3d`` (M, >= 7) in the lidar frame, ``scores_3d``, ``labels_3d``), written with a score of at
            least ``score_thr`` on ``/pred/boxes/scene`` + ``/pred/boxes/markers`` at their samples' lidar stamps.
        class_names: the names ``labels_3d`` index (default: the info file's ``metainfo.classes``).
        scene_update: write the ``foxglove.SceneUpdate`` channels (JSON) beside the MarkerArrays (CDR); False
            keeps the file pure ROS 2.
        The ground truth (``annos``), where present, goes to ``/gt/boxes/scene`` + ``/gt/boxes/markers``.
    Returns:
        ``{"samples", "scenes", "topics", "time_offsets" {scene: seconds added to its timestamps}, "path"}``.
    """
    infos = Path(infos)
    root = Path(data_root) if data_root is not None else infos.parent
    d = load_infos(infos)
    meta, samples = d["metainfo"], d["data_list"]
    cams = list(meta["cameras"] if cameras is None else cameras)
    unknown = [c for c in cams if c not in meta["cameras"]]
    if unknown:
        raise DataError(f"export_infos_to_mcap: cameras {unknown} are not in {infos}'s metainfo.cameras "
                        f"{meta['cameras']}")
    order: list[str] = []
    for s in samples:
        if s["scene_token"] not in order:
            order.append(s["scene_token"])
    if scenes is not None:
        missing = [s for s in scenes if s not in order]
        if missing:
            raise DataError(f"export_infos_to_mcap: scenes {missing} are not in {infos} (it has {order})")
        order = [s for s in order if s in set(scenes)]
    by_scene = {sc: sorted([s for s in samples if s["scene_token"] == sc], key=lambda s: s["timestamp"])
                for sc in order}
    chosen = [s for sc in order for s in by_scene[sc]]
    if not chosen:
        raise DataError(f"export_infos_to_mcap: no samples to export from {infos}")
    f64 = lambda v: np.asarray(v, np.float64)  # noqa: E731
    l2e = [f64(s["lidar"]["lidar2ego"]) for s in chosen]
    static_lidar = _constant(l2e)
    static_cam = {c: _constant([f64(s["cameras"][c]["cam2ego"]) for s in chosen]) for c in cams}
    nf = len(meta["point_features"])
    offsets, t_next = {}, float(start_time)
    for sc in order:
        ts = [s["timestamp"] for s in by_scene[sc]] + [s["cameras"][c]["timestamp"] for s in by_scene[sc] for c in cams]
        offsets[sc] = t_next - min(ts)
        t_next = max(ts) + offsets[sc] + float(scene_gap)
    ns = lambda sec: int(round(sec * 1e9))  # noqa: E731
    t0 = ns(start_time)
    classes = list(meta.get("classes") or []) if class_names is None else list(class_names)
    preds = {}
    for i, p in enumerate(predictions or ()):
        if not isinstance(p, dict) or "sample_token" not in p or "boxes_3d" not in p:
            raise DataError(f"export_infos_to_mcap: prediction {i} needs sample_token and boxes_3d (the "
                            f"predictions of test.py --out), it has {sorted(p) if isinstance(p, dict) else p!r}")
        preds[str(p["sample_token"])] = p
    if predictions is not None:
        unknown = sorted(set(preds) - {str(s["token"]) for s in chosen})
        if unknown:
            raise DataError(f"export_infos_to_mcap: {len(unknown)} predictions are for samples not exported from "
                            f"{infos} (e.g. {unknown[:3]}): use the info file the predictions were made on")
    wrote_gt = False
    with Ros2McapWriter(out, compression=compression) as w:
        statics = [(EGO_FRAME, LIDAR_FRAME, l2e[0])] if static_lidar else []
        statics += [(EGO_FRAME, c, f64(chosen[0]["cameras"][c]["cam2ego"])) for c in cams if static_cam[c]]
        if statics:
            w.transforms(t0, statics, static=True)
        for s in chosen:
            off = offsets[s["scene_token"]]
            t_l = ns(s["timestamp"] + off)
            e2g, s_l2e = f64(s["ego2global"]), f64(s["lidar"]["lidar2ego"])
            dyn = [(GLOBAL_FRAME, EGO_FRAME, e2g)] + ([] if static_lidar else [(EGO_FRAME, LIDAR_FRAME, s_l2e)])
            w.transforms(t_l, dyn)
            lp = resolve_path(root, s["lidar"]["path"], infos, "lidar.path")
            size = os.path.getsize(lp)
            if size % (4 * nf):
                raise DataError(f"export_infos_to_mcap: {lp} has {size} bytes, not a multiple of {4 * nf}")
            pts = np.fromfile(lp, dtype="<f4").reshape(-1, nf)
            w.pointcloud(f"/{LIDAR_FRAME}/points", t_l, LIDAR_FRAME, pts, meta["point_features"])
            a = s.get("annos")
            if a is not None:
                names = list(a["gt_names"])
                known = [n in classes for n in names]
                gt = f64(a["gt_boxes"]).reshape(-1, 7)[known]
                w.boxes("/gt/boxes", t_l, LIDAR_FRAME, gt, [classes.index(n) for n, k in zip(names, known) if k],
                        classes, scene_update=scene_update)
                wrote_gt = True
            p = preds.get(str(s["token"]))
            if p is not None:
                scores = f64(p.get("scores_3d", np.ones(len(p["boxes_3d"])))).reshape(-1)
                keep = scores >= score_thr
                boxes = f64(p["boxes_3d"]).reshape(len(scores), -1)[keep]
                w.boxes("/pred/boxes", t_l, LIDAR_FRAME, boxes,
                        np.asarray(p["labels_3d"], np.int64).reshape(-1)[keep], classes, scores=scores[keep],
                        scene_update=scene_update)
            for c in cams:
                cam = s["cameras"][c]
                t_c = ns(cam["timestamp"] + off)
                c2e = f64(cam["cam2ego"])
                if t_c != t_l:  # the ego pose at the camera stamp that reproduces cam2lidar through the TF tree
                    e2g_c = e2g @ s_l2e @ f64(cam["cam2lidar"]) @ np.linalg.inv(c2e)
                    w.transforms(t_c, [(GLOBAL_FRAME, EGO_FRAME, e2g_c)])
                if not static_cam[c]:
                    w.transforms(t_c, [(EGO_FRAME, c, c2e)])
                ip = resolve_path(root, cam["path"], infos, f"cameras.{c}.path")
                data = Path(ip).read_bytes()
                w.compressed_image(f"/{c}/image/compressed", t_c, c, data, _image_format(data, str(ip)))
                w.camera_info(f"/{c}/camera_info", t_c, c, f64(cam["cam_intrinsic"]), cam["width"], cam["height"])
    kinds = ("scene", "markers") if scene_update else ("markers",)
    boxes_topics = [f"/{w_}/boxes/{k}" for w_, on in (("gt", wrote_gt), ("pred", bool(preds))) if on for k in kinds]
    return {"samples": len(chosen), "scenes": order, "time_offsets": offsets, "path": str(out),
            "topics": [f"/{LIDAR_FRAME}/points"] + [t for c in cams for t in (f"/{c}/image/compressed",
                                                                               f"/{c}/camera_info")] + ["/tf"]
            + boxes_topics}
