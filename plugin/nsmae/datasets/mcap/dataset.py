"""``McapDataset``: lidar (+ camera) samples read straight from MCAP robot logs, no conversion step.

A sample is one lidar sweep (a ``sensor_msgs/PointCloud2`` or ``foxglove.PointCloud`` message) plus, for each
configured camera, the image (``sensor_msgs/Image`` / ``CompressedImage``, ``foxglove.RawImage`` /
``CompressedImage``) nearest to it in time, if it is within ``tolerance`` seconds; a sweep for which some camera
has no image that close is skipped, counted, and reported in one summary at the end of construction
(``logging`` warning and :attr:`McapDataset.skipped`). Intrinsics come from the camera's ``CameraInfo`` /
``foxglove.CameraCalibration`` topic (the message nearest in log time to the image); extrinsics and ego motion
from the TF tree (``/tf_static`` and ``/tf`` as ``tf2_msgs/TFMessage`` or ``foxglove.FrameTransform(s)``),
resolved at the sensors' own header stamps (:mod:`nsmae.datasets.mcap.tf_tree`):

- ``lidar2ego`` = lidar frame -> ``ego_frame`` at the sweep time (identity without an ``ego_frame``);
- ``ego2global`` = ``ego_frame`` -> ``global_frame`` at the sweep time (identity without a ``global_frame``);
- ``cam2lidar`` = the camera's optical frame at the image time, through ``global_frame`` (which must not move),
  into the lidar frame at the sweep time: the vehicle's motion between the two stamps is accounted for, as in
  nuScenes. Without a ``global_frame`` the path is taken at the image time;
- ``cam2ego`` = optical frame -> ``ego_frame`` at the image time;
- sweeps (``max_sweeps``) are the previous lidar messages, mapped into the sample's lidar frame the same way.

Points are returned in the configured lidar ``frame`` (default: the message's ``frame_id``; set it when the
driver's frame is not x forward, y left, z up, e.g. ``os1_sensor`` for an Ouster whose ``os1_lidar`` frame is
turned 180 degrees), with the columns ``lidar.features`` (``x, y, z, intensity`` and optional ``ring`` / ``time``,
taken from the message fields named in ``lidar.fields``).

What ``__getitem__`` gives the pipeline. The dict that :class:`~nsmae.datasets.MultiModalDataset` gives its
pipeline *after* :class:`~nsmae.pipelines.LoadMultiViewImages` and :class:`~nsmae.pipelines.LoadPoints` ran,
so an MCAP pipeline starts after the loading steps (leave them out; they read files, and an MCAP sample has none):
identity ``sample_idx``, ``sample_token`` (``<scene>_<lidar message rank, 6 digits>``), ``scene_token`` (the file
stem), ``frame_idx``, ``timestamp`` (lidar header stamp, s); ``points`` (P, F) float32 (keyframe first, then
sweeps), ``point_features``, ``num_features``, ``time_lag_dim``, ``num_nonfinite_points``,
``num_points_per_cloud``, ``intensity_range``, ``sweeps`` (``path``, ``timestamp``, ``sensor2lidar``); cameras
(N in ``cam_names`` order) ``img`` (N, H, W, 3) RGB float32 in [0, 1] (uint8 with ``to_float32=False``; a list
when sizes differ), ``img_shape`` / ``ori_img_shape`` / ``img_sizes`` (N, 2) (H, W), float32 ``cam_intrinsic``
(N, 4, 4), ``cam2lidar``, ``lidar2cam``, ``lidar2img``, ``cam2ego``, ``img_aug_matrix``, ``lidar_aug_matrix``;
float64 ``lidar2ego``, ``ego2global``, ``ego_translation``; and ``cam_timestamps`` (N,) s, ``lidar_frame``,
``cam_frames``, ``mcap_file``. ``lidar_path`` / ``img_paths`` name the message (``file#topic@log_time``).
MCAP logs carry no 3D box labels: the dataset is unlabelled (``test_mode=True``), for pre-training and inference.
A lidar-only dataset (no cameras) has no ``img`` and zero-camera (0, 4, 4) matrices; leave image steps out of
its pipeline.

Random access: every file is indexed once (:class:`~nsmae.datasets.mcap.reader.McapIndex`, from the summary
and chunk indexes when the file has them); item ``i`` decompresses only the chunks holding its messages.
With ``time_source="header"`` (default) sweeps and images are matched on their header stamps, which are read
once from the message bytes (a pass over the file, cached beside it); ``"log"`` matches on the recorder's log time
from the index alone. Decoded TF is cached the same way.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from nsmae.datasets.mcap.decoders import ChannelDecoder, image_to_rgb
from nsmae.datasets.mcap.reader import McapIndex
from nsmae.datasets.mcap.tf_tree import TfTree
from nsmae.errors import ConfigError, DataError
from nsmae.pipelines import Compose
from nsmae.registry import DATASETS
from nsmae.structures import CLASSES, MAP_LAYERS, Geometry, camera_block, geometry_context, pose_block

__all__ = ["McapDataset", "LidarConfig", "CameraConfig", "DEFAULT_FIELDS", "mcap_metainfo"]

logger = logging.getLogger(__name__)

#: Message field names tried, in order, for each feature (override with ``lidar.fields``).
DEFAULT_FIELDS = {
    "x": ("x",), "y": ("y",), "z": ("z",),
    "intensity": ("intensity", "i", "reflectivity"),
    "ring": ("ring", "channel", "laser_id", "line"),
    "time": ("time", "t", "timestamp", "time_offset", "offset_time"),
}
_LIDAR_KEYS = {"topic", "frame", "features", "fields", "time_scale", "intensity_range", "normalize_intensity",
               "drop_invalid", "remove_close", "time_lag"}
_CAMERA_KEYS = {"image_topic", "info_topic", "frame", "intrinsic", "cam_intrinsic"}


@dataclass
class LidarConfig:
    """The ``lidar`` entry of the config (keys as below; see :class:`McapDataset`)."""

    topic: str
    frame: str | None = None
    features: list[str] = field(default_factory=lambda: ["x", "y", "z", "intensity"])
    fields: dict = field(default_factory=dict)
    time_scale: float = 1.0
    intensity_range: tuple[float, float] = (0.0, 255.0)
    normalize_intensity: bool = False
    drop_invalid: bool = True
    remove_close: float = 0.0
    time_lag: bool = False

    @classmethod
    def parse(cls, cfg: Mapping | str) -> LidarConfig:
        if isinstance(cfg, str):
            cfg = {"topic": cfg}
        if not isinstance(cfg, Mapping) or "topic" not in cfg:
            raise ConfigError(f"McapDataset: lidar must be a dict with at least 'topic', got {cfg!r}")
        unknown = set(cfg) - _LIDAR_KEYS
        if unknown:
            raise ConfigError(f"McapDataset: unknown lidar keys {sorted(unknown)} (known: {sorted(_LIDAR_KEYS)})")
        c = cls(**{k: v for k, v in cfg.items()})
        c.features = list(c.features)
        if c.features[:3] != ["x", "y", "z"]:
            raise ConfigError(f"McapDataset: lidar.features must start with x, y, z, got {c.features}")
        if len(set(c.features)) != len(c.features):
            raise ConfigError(f"McapDataset: lidar.features has duplicates: {c.features}")
        for f in c.features:
            if f not in DEFAULT_FIELDS and f not in c.fields:
                raise ConfigError(f"McapDataset: lidar feature {f!r} has no default message field; name it in "
                                  f"lidar.fields (defaults exist for {sorted(DEFAULT_FIELDS)})")
        lo, hi = (float(v) for v in c.intensity_range)
        if not lo < hi:
            raise ConfigError(f"McapDataset: lidar.intensity_range must be [lo, hi] with lo < hi, got "
                              f"{c.intensity_range}")
        c.intensity_range = (lo, hi)
        c.time_scale = float(c.time_scale)
        c.remove_close = float(c.remove_close)
        return c

    def candidates(self, feature: str) -> tuple[str, ...]:
        v = self.fields.get(feature)
        if v is None:
            return DEFAULT_FIELDS[feature]
        return (v,) if isinstance(v, str) else tuple(v)


@dataclass
class CameraConfig:
    """One entry of ``cameras``: ``image_topic``, ``info_topic`` (or a fixed 3x3 ``cam_intrinsic``), an optional
    optical ``frame`` overriding the messages' ``frame_id``, and ``intrinsic`` ``"K"`` (raw images) or ``"P"``
    (rectified images: the left 3x3 of the projection matrix)."""

    name: str
    image_topic: str
    info_topic: str | None = None
    frame: str | None = None
    intrinsic: str = "K"
    cam_intrinsic: np.ndarray | None = None

    @classmethod
    def parse(cls, name: str, cfg: Mapping | str) -> CameraConfig:
        if isinstance(cfg, str):
            cfg = {"image_topic": cfg}
        if not isinstance(cfg, Mapping) or "image_topic" not in cfg:
            raise ConfigError(f"McapDataset: cameras.{name} must be a dict with at least 'image_topic', got {cfg!r}")
        unknown = set(cfg) - _CAMERA_KEYS
        if unknown:
            raise ConfigError(f"McapDataset: unknown keys {sorted(unknown)} in cameras.{name} "
                              f"(known: {sorted(_CAMERA_KEYS)})")
        c = cls(name=name, **dict(cfg))
        if c.intrinsic not in ("K", "P"):
            raise ConfigError(f"McapDataset: cameras.{name}.intrinsic must be 'K' or 'P', got {c.intrinsic!r}")
        if c.cam_intrinsic is not None:
            k = np.asarray(c.cam_intrinsic, dtype=np.float64)
            if k.shape != (3, 3):
                raise ConfigError(f"McapDataset: cameras.{name}.cam_intrinsic must be 3x3, got shape {k.shape}")
            c.cam_intrinsic = k
        elif c.info_topic is None:
            raise ConfigError(f"McapDataset: cameras.{name} needs an info_topic (CameraInfo / CameraCalibration) "
                              f"or a fixed cam_intrinsic")
        return c


def _name_hash(*parts: str) -> str:
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:12]


class _File:
    """One MCAP file of the dataset: its index, decoders, TF tree and the sensor message tables."""

    def __init__(self, path: Path, ds: McapDataset, scene: str):
        self.path, self.scene = path, scene
        self.index = McapIndex(path, cache=ds.index_cache, chunk_cache_mb=ds.chunk_cache_mb)
        self.decoders: dict[int, ChannelDecoder] = {}
        ix = self.index

        def need(topic: str, kinds: tuple[str, ...], what: str) -> np.ndarray:
            if topic not in ix.topic_channels:
                listing = "; ".join(f"{d['topic']} ({d['schema']}, {d['count']} msgs)" for d in ix.topic_summary())
                raise DataError(f"{path}: {what} topic {topic!r} is not in the file; its topics: {listing or 'none'}")
            for cid in ix.topic_channels[topic]:
                schema, ch = ix.schema_of(cid, is_channel=True)
                dec = ChannelDecoder(schema, ch, f"{path}: topic {topic!r}")
                if dec.kind not in kinds:
                    raise DataError(f"{path}: {what} topic {topic!r} carries {dec.name!r} messages, expected "
                                    f"{' or '.join(kinds)} messages")
                self.decoders[cid] = dec
            pos = ix.topic_positions(topic)
            if len(pos) == 0:
                raise DataError(f"{path}: {what} topic {topic!r} has no messages")
            return pos

        self.lidar_pos = need(ds.lidar.topic, ("pointcloud",), "lidar")
        self.cam_pos, self.info_pos = [], []
        for cam in ds.cameras:
            self.cam_pos.append(need(cam.image_topic, ("image", "compressed_image"), f"camera {cam.name} image"))
            self.info_pos.append(None if cam.info_topic is None else
                                 need(cam.info_topic, ("camera_info",), f"camera {cam.name} info"))
        tf_dyn = list(ds.tf_topics) if ds.tf_topics is not None else [t for t in ("/tf",) if t in ix.topic_channels]
        tf_static = (list(ds.tf_static_topics) if ds.tf_static_topics is not None
                     else [t for t in ("/tf_static",) if t in ix.topic_channels])
        tf_pos = [(t, need(t, ("tf",), "TF"), False) for t in tf_dyn] + \
                 [(t, need(t, ("tf",), "static TF"), True) for t in tf_static]
        self._load_tf_and_stamps(ds, tf_pos)

    def decoder(self, pos: int) -> ChannelDecoder:
        return self.decoders[int(self.index.msg_channel[pos])]

    def _load_tf_and_stamps(self, ds: McapDataset, tf_pos: list) -> None:
        """Decode the TF topics and (header mode) read the sensors' header stamps: one pass, cached."""
        ix = self.index
        tf_key = "tf-" + _name_hash(*[f"{t}:{int(s)}" for t, _, s in tf_pos])
        sensor_topics = [ds.lidar.topic] + [c.image_topic for c in ds.cameras]
        stamp_keys = {t: "stamps-" + _name_hash(t) for t in sensor_topics} if ds.time_source == "header" else {}
        cached_tf = ix.cache_get(tf_key)
        todo_stamps = {t: k for t, k in stamp_keys.items() if ix.cache_get(k) is None}
        wanted: dict[int, tuple] = {}
        if cached_tf is None:
            for topic, pos, static in tf_pos:
                for p in pos.tolist():
                    wanted[p] = ("tf", topic, static)
        for topic in todo_stamps:
            for j, p in enumerate(ix.topic_positions(topic).tolist()):
                wanted.setdefault(p, ("stamp", topic, j))
        tree = TfTree(ds.tf_tolerance, name=str(self.path))
        stamps = {t: np.zeros(len(ix.topic_positions(t)), np.int64) for t in todo_stamps}
        for p, data in ix.read_many(wanted):
            what = wanted[p]
            if what[0] == "tf":
                tree.add(self.decoder(p).transforms(data), static=what[2], topic=what[1])
            else:
                stamps[what[1]][what[2]] = self.decoder(p).stamp(data)
        new = {}
        if cached_tf is None:
            new[tf_key] = tree.to_arrays()
        else:
            tree = TfTree.from_arrays(cached_tf, ds.tf_tolerance, name=str(self.path))
        for t, k in todo_stamps.items():
            new[k] = {"stamp": stamps[t]}
        if new:
            ix.cache_put_many(new)
        self.tree = tree
        self.stamps = {t: ix.cache_get(k)["stamp"] for t, k in stamp_keys.items()}

    def sensor_times(self, topic: str, time_source: str) -> np.ndarray:
        """Times (ns) of a topic's messages, in ``topic_positions`` order."""
        if time_source == "header":
            return self.stamps[topic]
        return self.index.msg_log_time[self.index.topic_positions(topic)]


def _nearest(sorted_times: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``sorted_times`` of the nearest element to each query, and the absolute difference (ns)."""
    j = np.clip(np.searchsorted(sorted_times, queries), 1, max(1, len(sorted_times) - 1))
    left = np.clip(j - 1, 0, len(sorted_times) - 1)
    right = np.clip(j, 0, len(sorted_times) - 1)
    dl, dr = np.abs(queries - sorted_times[left]), np.abs(sorted_times[right] - queries)
    pick = np.where(dr < dl, right, left)
    return pick, np.minimum(dl, dr)


def _image_size(msg) -> tuple[int, int] | None:
    """(W, H) of an image message without decoding its pixels: raw images say it, PNG / JPEG headers hold it."""
    if not msg.compressed:
        return int(msg.width), int(msg.height)
    data = bytes(msg.data[:65536])
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":  # JPEG: the first start-of-frame segment
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
            i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


def point_features(lidar: LidarConfig) -> list[str]:
    """The point columns an McapDataset with this lidar config gives (``time_lag`` last with ``lidar.time_lag``)."""
    return list(lidar.features) + (["time_lag"] if lidar.time_lag else [])


def mcap_metainfo(lidar: LidarConfig, cameras: Sequence[str]) -> dict:
    """An McapDataset's ``metainfo`` from its lidar config and camera names (no file needed)."""
    return {"version": "1.0", "dataset": "mcap", "classes": list(CLASSES), "map_layers": list(MAP_LAYERS),
            "point_features": point_features(lidar), "intensity_range": list(lidar.intensity_range),
            "cameras": [str(c) for c in cameras], "split": "mcap"}


@DATASETS.register_module()
class McapDataset(Dataset):
    """Samples of MCAP files (ROS 1, ROS 2 or Foxglove schemas) through a TRANSFORMS pipeline.

    Args:
        files: MCAP file(s), relative to ``data_root`` or absolute; one scene per file.
        lidar: ``dict(topic=..., frame=None, features=['x', 'y', 'z', 'intensity'], fields={}, time_scale=1.0,
            intensity_range=(0, 255), normalize_intensity=False, drop_invalid=True, remove_close=0.0,
            time_lag=False)``. ``frame``: the lidar frame the points are given in (default: the message's
            ``frame_id``). ``features``: output columns, from ``x, y, z, intensity, ring, time`` (or any name given
            in ``fields``). ``fields``: feature -> message field name(s) to try (defaults in
            :data:`DEFAULT_FIELDS`). ``time_scale``: seconds per unit of the time field (1e-9 for Ouster's
            ``t`` in ns). ``drop_invalid``: drop non-finite points and points at exactly (0, 0, 0) (no return).
            ``remove_close``: drop points within this BEV radius (m). ``time_lag``: append LoadPoints' time-lag
            column (0 for the keyframe, seconds before it for a sweep). A plain string is the topic.
        cameras: ``{name: dict(image_topic=..., info_topic=..., frame=None, intrinsic='K', cam_intrinsic=None)}``
            in output order (see :class:`CameraConfig`); None or empty for a lidar-only dataset.
        data_root: the folder relative ``files`` are in (default: the working directory).
        pipeline: TRANSFORMS steps run on each sample (without the loading steps, see the module docstring).
        ego_frame: the vehicle body frame (e.g. ``base_link``); None: the lidar frame is the ego frame.
        global_frame: a world-fixed frame (``map``, ``odom``) for ``ego2global`` and motion compensation; None:
            ``ego2global`` is the identity.
        tf_topics / tf_static_topics: TF topics (default: ``/tf`` / ``/tf_static`` where the file has them).
        tolerance: seconds an image may be from its sweep; farther: the sweep is skipped.
        tf_tolerance: seconds a TF lookup may fall outside the sampled range of a ``/tf`` transform.
        time_source: ``"header"`` (message header stamps) or ``"log"`` (recorder log time) for matching.
        load_interval: keep every ``load_interval``-th sweep of each file.
        max_sweeps: previous lidar messages stacked onto each keyframe (motion-compensated with a global frame).
        to_float32: images as float32 in [0, 1] (else uint8), as LoadMultiViewImages.
        index_cache: where file indexes are cached (:class:`~nsmae.datasets.mcap.reader.McapIndex`).
        chunk_cache_mb: decompressed chunks kept per file.
        test_mode: must be True (MCAP logs are unlabelled); accepted for config symmetry.
        scene_tokens: one scene token per file (default: the file stems).
        geometry: the config's :class:`~nsmae.structures.Geometry`, handed down to each pipeline step that
            takes it (range filter, voxelisation, depth targets).
        bad_frames: what to do, when the file is indexed, with samples whose camera info has invalid intrinsics or
            does not fit the image size: ``'refuse'`` (one error naming each) or ``'skip'`` (drop and count them
            in :attr:`skipped`).
    Raises:
        ConfigError for a malformed config; DataError naming the file for a missing topic (listing the topics
        that exist), a topic of the wrong type, a missing frame (listing the frames) or a missing TF path (naming
        both frames), an unsupported encoding or point field type.
    """

    def __init__(self, files: str | os.PathLike | Sequence[str | os.PathLike], lidar: Mapping | str,
                 cameras: Mapping | None = None, data_root: str | os.PathLike | None = None,
                 pipeline: Sequence | None = None, ego_frame: str | None = None, global_frame: str | None = None,
                 tf_topics: Sequence[str] | None = None, tf_static_topics: Sequence[str] | None = None,
                 tolerance: float = 0.05, tf_tolerance: float = 0.05, time_source: str = "header",
                 load_interval: int = 1, max_sweeps: int = 0, to_float32: bool = True,
                 index_cache: str | os.PathLike | None = "beside", chunk_cache_mb: float = 256.0,
                 test_mode: bool = True, scene_tokens: Sequence[str] | None = None,
                 geometry: Geometry | Mapping | None = None, bad_frames: str = "refuse"):
        if not test_mode:
            raise ConfigError("McapDataset: test_mode=False asks for labels, but MCAP logs carry no 3D box labels; "
                              "use test_mode=True (pre-training, inference) or convert and label the data")
        if bad_frames not in ("refuse", "skip"):
            raise ConfigError(f"McapDataset: bad_frames must be 'refuse' or 'skip', got {bad_frames!r}")
        self.bad_frames = bad_frames
        if time_source not in ("header", "log"):
            raise ConfigError(f"McapDataset: time_source must be 'header' or 'log', got {time_source!r}")
        if int(load_interval) < 1:
            raise ConfigError(f"McapDataset: load_interval must be >= 1, got {load_interval}")
        if int(max_sweeps) < 0:
            raise ConfigError(f"McapDataset: max_sweeps must be >= 0, got {max_sweeps}")
        if float(tolerance) < 0 or float(tf_tolerance) < 0:
            raise ConfigError(f"McapDataset: tolerance ({tolerance}) and tf_tolerance ({tf_tolerance}) must be >= 0")
        self.lidar = LidarConfig.parse(lidar)
        if cameras is not None and not isinstance(cameras, Mapping):
            raise ConfigError(f"McapDataset: cameras must be a dict name -> camera config, got {cameras!r}")
        self.cameras = [CameraConfig.parse(str(n), c) for n, c in (cameras or {}).items()]
        self.cam_names = [c.name for c in self.cameras]
        self.ego_frame = ego_frame.lstrip("/") if ego_frame else None
        self.global_frame = global_frame.lstrip("/") if global_frame else None
        self.tf_topics, self.tf_static_topics = tf_topics, tf_static_topics
        self.tolerance, self.tf_tolerance = float(tolerance), float(tf_tolerance)
        self.time_source = time_source
        self.load_interval, self.max_sweeps = int(load_interval), int(max_sweeps)
        self.to_float32 = bool(to_float32)
        self.index_cache, self.chunk_cache_mb = index_cache, float(chunk_cache_mb)
        self.test_mode = True
        root = Path(data_root) if data_root is not None else Path.cwd()
        paths = [files] if isinstance(files, str | os.PathLike) else list(files)
        if not paths:
            raise ConfigError("McapDataset: files is empty")
        self.files_paths = [Path(p) if Path(p).is_absolute() else root / p for p in paths]
        if scene_tokens is not None and len(scene_tokens) != len(paths):
            raise ConfigError(f"McapDataset: {len(scene_tokens)} scene_tokens for {len(paths)} files")
        scenes = list(scene_tokens) if scene_tokens is not None else [p.stem for p in self.files_paths]
        if len(set(scenes)) != len(scenes):
            scenes = [f"{s}_{i}" for i, s in enumerate(scenes)]
        self._files = [_File(p, self, s) for p, s in zip(self.files_paths, scenes)]
        self._features: dict[tuple, list[str]] = {}
        self._select()
        self._check_frames()
        self._check_cameras()
        self.metainfo = mcap_metainfo(self.lidar, self.cam_names)
        ctx = geometry_context(geometry, "McapDataset")
        self.geometry = ctx.get("geometry")
        self.pipeline = Compose(pipeline or [], context=ctx)

    # ------------------------------------------------------------------------------------------ selection
    @property
    def point_features(self) -> list[str]:
        """Output point columns (``time_lag`` last with ``lidar.time_lag``)."""
        return point_features(self.lidar)

    def _select(self) -> None:
        rows_file, rows_rank, rows_cam, rows_info = [], [], [], []
        self.skipped: dict[str, dict] = {}
        total = 0
        for fi, f in enumerate(self._files):
            lt = f.sensor_times(self.lidar.topic, self.time_source)
            ranks = np.arange(len(lt))
            order = np.argsort(lt, kind="stable")
            f.lidar_pos, lt = f.lidar_pos[order], lt[order]
            keep_rank = ranks[:: self.load_interval]
            total += len(keep_rank)
            ok = np.ones(len(keep_rank), bool)
            cams, infos = [], []
            for c, (cam, cpos) in enumerate(zip(self.cameras, f.cam_pos)):
                ct = f.sensor_times(cam.image_topic, self.time_source)
                o = np.argsort(ct, kind="stable")
                pick, dt = _nearest(ct[o], lt[keep_rank])
                good = dt <= int(round(self.tolerance * 1e9))
                bad = ~good & ok
                if bad.any():
                    key = f"{cam.name} ({cam.image_topic})"
                    s = self.skipped.setdefault(key, {"count": 0, "files": set(), "min_dt": np.inf, "max_dt": 0.0})
                    s["count"] += int(bad.sum())
                    s["files"].add(f.path.name)
                    s["min_dt"] = min(s["min_dt"], float(dt[bad].min()) / 1e9)
                    s["max_dt"] = max(s["max_dt"], float(dt[bad].max()) / 1e9)
                ok &= good
                img_pos = cpos[o][pick]
                cams.append(img_pos)
                if cam.info_topic is None:
                    infos.append(np.full(len(keep_rank), -1, np.int64))
                else:
                    ipos = f.info_pos[c]
                    it = f.index.msg_log_time[ipos]
                    io = np.argsort(it, kind="stable")
                    ip, _ = _nearest(it[io], f.index.msg_log_time[img_pos])
                    infos.append(ipos[io][ip])
            n = int(ok.sum())
            rows_file.append(np.full(n, fi, np.int64))
            rows_rank.append(keep_rank[ok])
            rows_cam.append(np.stack(cams, 1)[ok] if cams else np.zeros((n, 0), np.int64))
            rows_info.append(np.stack(infos, 1)[ok] if infos else np.zeros((n, 0), np.int64))
        self._s_file = np.concatenate(rows_file)
        self._s_rank = np.concatenate(rows_rank)
        self._s_cam = np.concatenate(rows_cam)
        self._s_info = np.concatenate(rows_info)
        self.num_sweeps_total = total
        self.skip_summary = ""
        if self.skipped:
            parts = [f"{k}: no image within {self.tolerance:g} s of {v['count']} sweeps (the nearest were "
                     f"{v['min_dt']:.3f}-{v['max_dt']:.3f} s away; in {', '.join(sorted(v['files']))})"
                     for k, v in self.skipped.items()]
            self.skip_summary = (f"McapDataset: kept {len(self)} of {total} lidar sweeps, skipped {total - len(self)}"
                                 f"; " + "; ".join(parts))
            logger.warning("%s", self.skip_summary)
        if len(self) == 0:
            raise DataError(f"McapDataset: no sample in {[str(p) for p in self.files_paths]}"
                            f"{': ' + self.skip_summary if self.skip_summary else ''}")

    def _check_frames(self) -> None:
        """Decode the first sweep (and camera info) of each file; check fields and TF paths before training."""
        for f in self._files:
            first = int(f.lidar_pos[0])
            cloud = f.decoder(first).pointcloud(f.index.read(first))
            where = f"{f.path}: lidar topic {self.lidar.topic!r}"
            cloud.columns(self._feature_fields(cloud, where), where)  # field types and layout, before training
            lidar_frame = self.lidar.frame or cloud.frame_id
            tree = f.tree
            tree.check_path(lidar_frame, cloud.frame_id, "lidar.frame <- lidar message frame_id")
            if self.ego_frame:
                tree.check_path(self.ego_frame, lidar_frame, "ego_frame <- lidar frame")
            if self.global_frame:
                tree.check_path(self.global_frame, self.ego_frame or lidar_frame, "global_frame <- ego frame")
            for c, cam in enumerate(self.cameras):
                frame = cam.frame
                if frame is None and f.info_pos[c] is not None:
                    p = int(f.info_pos[c][0])
                    frame = f.decoder(p).camera_info(f.index.read(p)).frame_id
                if frame is None:
                    p = int(f.cam_pos[c][0])
                    frame = f.decoder(p).image(f.index.read(p)).frame_id
                tree.check_path(lidar_frame, frame, f"camera {cam.name} optical frame -> lidar frame")

    def _check_cameras(self) -> None:
        """Every camera info a sample uses, before training: finite intrinsics with positive focal lengths, and
        the size of the images it describes (the first image of each distinct info size, per file and camera).

        A bad sample is refused (``bad_frames='refuse'``: one error naming every bad file, camera and log time) or
        dropped and counted (``'skip'``: :attr:`skipped`, a warning), so it never surfaces mid-epoch.
        """
        bad = np.zeros(len(self), bool)
        problems: list[str] = []
        for c, cam in enumerate(self.cameras):
            if cam.cam_intrinsic is not None or cam.info_topic is None:
                continue
            for fi, f in enumerate(self._files):
                rows = np.nonzero(self._s_file == fi)[0]
                if not len(rows):
                    continue
                infos = self._s_info[rows, c]
                checked_sizes: set[tuple[int, int]] = set()
                for p in np.unique(infos):
                    info = f.decoder(int(p)).camera_info(f.index.read(int(p)))
                    k = info.K if cam.intrinsic == "K" else info.P[:, :3]
                    at = rows[infos == p]
                    where = (f"{f.path}: camera {cam.name} info on {cam.info_topic!r} (log time "
                             f"{int(f.index.msg_log_time[int(p)])}, {len(at)} samples)")
                    if not (np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0):
                        problems.append(f"{where}: invalid intrinsics {np.asarray(k).round(3).tolist()}")
                        bad[at] = True
                        continue
                    size = (int(info.width), int(info.height))
                    if size == (0, 0) or size in checked_sizes:
                        continue
                    checked_sizes.add(size)
                    ipos = int(self._s_cam[at[0], c])
                    msg = f.decoder(ipos).image(f.index.read(ipos))
                    got = _image_size(msg)
                    if got is not None and got != size:
                        problems.append(f"{where}: it is for {size[0]}x{size[1]} (W x H) but the image on "
                                        f"{cam.image_topic!r} is {got[0]}x{got[1]}")
                        bad[at] = True
        if not problems:
            return
        if self.bad_frames == "refuse":
            raise DataError("McapDataset: camera calibration does not fit its images (bad_frames='skip' drops "
                            "these samples instead): " + "; ".join(problems))
        keep = ~bad
        self.skipped["camera calibration"] = {"count": int(bad.sum()), "problems": problems}
        self._s_file, self._s_rank = self._s_file[keep], self._s_rank[keep]
        self._s_cam, self._s_info = self._s_cam[keep], self._s_info[keep]
        logger.warning("McapDataset: skipped %d samples whose camera calibration does not fit: %s", int(bad.sum()),
                       "; ".join(problems))
        if len(self) == 0:
            raise DataError("McapDataset: no sample left after dropping those with bad camera calibration: "
                            + "; ".join(problems))

    def _feature_fields(self, cloud, where: str) -> list[str]:
        key = tuple(cloud.field_names())
        got = self._features.get(key)
        if got is None:
            names = set(key)
            got = []
            for feat in self.lidar.features:
                cand = self.lidar.candidates(feat)
                hit = next((c for c in cand if c in names), None)
                if hit is None:
                    raise DataError(f"{where}: no field for lidar feature {feat!r} (tried {list(cand)}); the "
                                    f"point cloud's fields are {list(key)}; name one in lidar.fields")
                got.append(hit)
            self._features[key] = got
        return got

    # ------------------------------------------------------------------------------------------ loading
    def __len__(self) -> int:
        return len(self._s_file)

    def __repr__(self) -> str:
        return (f"McapDataset({len(self._files)} files, {len(self)} samples of {self.num_sweeps_total} sweeps, "
                f"lidar={self.lidar.topic!r}, cameras={self.cam_names})")

    def _where(self, f: _File, index: int, rank: int) -> str:
        return f"{f.path}: sample {f.scene}_{rank:06d} (index {index})"

    def _points(self, f: _File, pos: int, where: str) -> tuple[np.ndarray, int, int, int, str]:
        """Points of lidar message ``pos`` in the configured lidar frame: ``(points (P, F) float32, non-finite
        dropped, zero dropped, header stamp (ns), lidar frame)``."""
        cloud = f.decoder(pos).pointcloud(f.index.read(pos))
        names = self._feature_fields(cloud, where)
        pts = cloud.columns(names, where)  # (P, F) float64
        if "time" in self.lidar.features:
            pts[:, self.lidar.features.index("time")] *= self.lidar.time_scale
        nonfinite = zero = 0
        if self.lidar.drop_invalid:
            finite = np.isfinite(pts).all(axis=1)
            nonzero = (pts[:, :3] != 0).any(axis=1)
            nonfinite, zero = int((~finite).sum()), int((finite & ~nonzero).sum())
            if nonfinite or zero:
                pts = pts[finite & nonzero]
        lidar_frame = self.lidar.frame or cloud.frame_id
        if cloud.frame_id != lidar_frame:
            t = f.tree.lookup(lidar_frame, cloud.frame_id, cloud.stamp_ns)
            pts[:, :3] = pts[:, :3] @ t[:3, :3].T + t[:3, 3]
        if self.lidar.remove_close > 0:
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) >= self.lidar.remove_close]
        if self.lidar.normalize_intensity and "intensity" in self.lidar.features:
            lo, hi = self.lidar.intensity_range
            col = self.lidar.features.index("intensity")
            pts[:, col] = (pts[:, col] - lo) / (hi - lo)
        return pts.astype(np.float32), nonfinite, zero, cloud.stamp_ns, lidar_frame

    def _lookup(self, f: _File, target: str, source: str, t_source: int, t_target: int | None = None) -> np.ndarray:
        if t_target is not None and self.global_frame:
            return f.tree.lookup(target, source, t_source, target_time_ns=t_target, fixed_frame=self.global_frame)
        return f.tree.lookup(target, source, t_source)

    def _locate(self, index: int) -> tuple[int, _File, int]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"McapDataset index {index} out of range for {len(self)} samples")
        index = int(index) % len(self)
        return index, self._files[int(self._s_file[index])], int(self._s_rank[index])

    def load_frame(self, index: int, raw_images: bool = False) -> dict:
        """The decoded pieces of item ``index`` before they are merged (for converters and tests).

        Returns a dict with ``cloud`` ((P, F) float32 keyframe points), ``sweeps`` (list of dicts ``points``,
        ``stamp_ns``, ``sensor2lidar``, ``log_time``), ``stamp_ns``, ``lidar_frame``, ``lidar2ego``,
        ``ego2global``, ``nonfinite``, ``zero`` and ``cameras`` (list of dicts ``name``, ``image`` (H, W, 3)
        uint8/uint16 RGB, ``K`` (3, 3), ``cam2lidar``, ``cam2ego``, ``stamp_ns``, ``frame``, ``topic``,
        ``log_time``; with ``raw_images`` also ``raw`` (bytes, format) for compressed images).
        """
        index, f, rank = self._locate(index)
        where = self._where(f, index, rank)
        lpos = int(f.lidar_pos[rank])
        cloud, nonfinite, zero, t_l, lidar_frame = self._points(f, lpos, f"{where}: lidar {self.lidar.topic!r}")
        out = {"index": index, "file": f, "rank": rank, "cloud": cloud, "stamp_ns": t_l, "lidar_frame": lidar_frame,
               "lidar_log_time": int(f.index.msg_log_time[lpos]), "nonfinite": nonfinite, "zero": zero}
        sweeps = []
        for k in range(1, self.max_sweeps + 1):
            if rank - k < 0:
                break
            spos = int(f.lidar_pos[rank - k])
            sp, nf, _, t_s, frame_s = self._points(f, spos, f"{where}: sweep -{k} {self.lidar.topic!r}")
            s2l = self._lookup(f, lidar_frame, frame_s, t_s, t_l)
            sweeps.append({"points": sp, "stamp_ns": t_s, "sensor2lidar": s2l, "nonfinite": nf,
                           "log_time": int(f.index.msg_log_time[spos])})
        out["sweeps"] = sweeps
        out["lidar2ego"] = f.tree.lookup(self.ego_frame, lidar_frame, t_l) if self.ego_frame else np.eye(4)
        ego = self.ego_frame or lidar_frame
        out["ego2global"] = f.tree.lookup(self.global_frame, ego, t_l) if self.global_frame else np.eye(4)
        cams = []
        for c, cam in enumerate(self.cameras):
            ipos = int(self._s_cam[index, c])
            cwhere = f"{where}: camera {cam.name} topic {cam.image_topic!r} (log time {f.index.msg_log_time[ipos]})"
            msg = f.decoder(ipos).image(f.index.read(ipos))
            img = image_to_rgb(msg, cwhere)
            if cam.cam_intrinsic is not None:
                k, info_frame = cam.cam_intrinsic, ""
            else:
                p = int(self._s_info[index, c])
                info = f.decoder(p).camera_info(f.index.read(p))
                k, info_frame = (info.K if cam.intrinsic == "K" else info.P[:, :3]), info.frame_id
                if (info.width, info.height) != (0, 0) and (info.width, info.height) != (img.shape[1], img.shape[0]):
                    raise DataError(f"{cwhere}: the image is {img.shape[1]}x{img.shape[0]} (W x H) but its camera "
                                    f"info on {cam.info_topic!r} is for {info.width}x{info.height}")
            if not (np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0):
                raise DataError(f"{cwhere}: invalid intrinsics {np.asarray(k).tolist()} (focal lengths must be > 0)")
            frame = cam.frame or msg.frame_id or info_frame
            t_c = msg.stamp_ns
            cam2lidar = self._lookup(f, lidar_frame, frame, t_c, t_l)
            cam2ego = f.tree.lookup(self.ego_frame, frame, t_c) if self.ego_frame else cam2lidar
            entry = {"name": cam.name, "image": img, "K": np.asarray(k, np.float64), "cam2lidar": cam2lidar,
                     "cam2ego": cam2ego, "stamp_ns": t_c, "frame": frame, "topic": cam.image_topic,
                     "log_time": int(f.index.msg_log_time[ipos])}
            if raw_images and msg.compressed:
                entry["raw"] = (msg.data, msg.format)
            cams.append(entry)
        out["cameras"] = cams
        return out

    def get_data_info(self, index: int) -> dict:
        """The results dict of item ``index`` before the pipeline (keys in the module docstring)."""
        fr = self.load_frame(index)
        f, rank, index = fr["file"], fr["rank"], fr["index"]
        t_l = fr["stamp_ns"]
        clouds, lags = [fr["cloud"]], [0.0]
        nonfinite = fr["nonfinite"]
        sweeps = []
        for sw in fr["sweeps"]:
            p = sw["points"].astype(np.float64)
            t = sw["sensor2lidar"]
            p[:, :3] = p[:, :3] @ t[:3, :3].T + t[:3, 3]
            clouds.append(p.astype(np.float32))
            lags.append((t_l - sw["stamp_ns"]) / 1e9)
            nonfinite += sw["nonfinite"]
            sweeps.append({"path": f"{f.path}#{self.lidar.topic}@{sw['log_time']}", "timestamp": sw["stamp_ns"] / 1e9,
                           "sensor2lidar": t})
        counts = np.array([len(c) for c in clouds], np.int64)
        points = np.concatenate(clouds, axis=0)
        feats = list(self.lidar.features)
        if self.lidar.time_lag:
            lag = np.repeat(np.asarray(lags, np.float32), counts)[:, None]
            points = np.concatenate([points, lag], axis=1)
            feats.append("time_lag")
        images = []
        for c in fr["cameras"]:
            img = c["image"]
            scale = 255.0 if img.dtype == np.uint8 else 65535.0
            if self.to_float32:
                images.append(img.astype(np.float32) / scale)
            else:
                images.append(img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8))
        shapes = np.array([im.shape[:2] for im in images], dtype=np.int64).reshape(-1, 2)
        res = {
            "sample_idx": index,
            "sample_token": f"{f.scene}_{rank:06d}",
            "scene_token": f.scene,
            "frame_idx": rank,
            "timestamp": t_l / 1e9,
            "timestamp_ns": int(t_l),  # exact (a float of seconds since 1970 keeps about 0.1 us; float32 128 s)
            "mcap_file": str(f.path),
            "lidar_path": f"{f.path}#{self.lidar.topic}@{fr['lidar_log_time']}",
            "lidar_frame": fr["lidar_frame"],
            "points": np.ascontiguousarray(points),
            "point_features": feats,
            "num_features": len(feats),
            "time_lag_dim": len(feats) - 1 if self.lidar.time_lag else None,
            "num_nonfinite_points": nonfinite,
            "num_points_per_cloud": counts,
            "intensity_range": tuple(self.lidar.intensity_range),
            "sweeps": sweeps,
            "cam_names": list(self.cam_names),
            "cam_frames": [c["frame"] for c in fr["cameras"]],
            "img_paths": [f"{f.path}#{c['topic']}@{c['log_time']}" for c in fr["cameras"]],
            "cam_timestamps": np.array([c["stamp_ns"] / 1e9 for c in fr["cameras"]], np.float64),
        }
        cams = fr["cameras"]
        res.update(camera_block([c["K"] for c in cams], [c["cam2lidar"] for c in cams], [c["cam2ego"] for c in cams],
                                shapes))
        res.update(pose_block(fr["lidar2ego"], fr["ego2global"]))
        if images:
            same = len({im.shape for im in images}) == 1
            res["img"] = np.stack(images) if same else images  # (N, H, W, 3)
        res["img_shape"], res["ori_img_shape"] = shapes, shapes.copy()
        return res

    def __getitem__(self, index: int) -> dict:
        return self.pipeline(self.get_data_info(index))

    def describe_skips(self) -> str:
        """The summary of skipped sweeps ("" when none was skipped)."""
        return self.skip_summary
