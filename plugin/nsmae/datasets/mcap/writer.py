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

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nsmae.datasets.infos import load_infos, resolve_path
from nsmae.errors import DataError
from nsmae.structures import rotmat_to_quaternion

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
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n")),
}


def _stamp(ns: int) -> dict:
    ns = int(ns)
    if ns < 0:
        raise DataError(f"Ros2McapWriter: ROS 2 stamps must be >= 0, got {ns} ns (set a later start_time)")
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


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
                         start_time: float = 1.0, scene_gap: float = 10.0, compression: str = "zstd") -> dict:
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
    return {"samples": len(chosen), "scenes": order, "time_offsets": offsets, "path": str(out),
            "topics": [f"/{LIDAR_FRAME}/points"] + [t for c in cams for t in (f"/{c}/image/compressed",
                                                                               f"/{c}/camera_info")] + ["/tf"]}
