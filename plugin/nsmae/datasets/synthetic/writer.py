"""Scenes and frames of the synthetic dataset, written in the nsmae info format (docs/dataset_format.md).

Timing: the lidar spins at ``lidar_hz`` (20 Hz); every ``lidar_hz / keyframe_hz``-th
sweep (default every 10th: 2 Hz keyframes, as in nuScenes) is a keyframe with
camera images, labels and a map raster. The sweeps in between are rendered as
lidar-only sweeps (``sweeps/LIDAR_TOP``); each keyframe lists its ``sweeps``
previous sweeps, newest first (earlier keyframes' point clouds serve as sweeps
when ``sweeps`` exceeds the sweeps between keyframes). A scene starts ``sweeps``
ticks before its first keyframe, so every keyframe has a full set. Scene time
is 0 at the first keyframe (pre-roll sweeps have negative timestamps).

Determinism: everything about scene ``i`` comes from ``SeedSequence([seed, i])``
(world, objects) and ``SeedSequence([seed, i, tick, stream])`` (sensor noise),
and each keyframe (with the sweeps before it) is rendered independently of the
others, so the files do not depend on how the frames are spread over worker
processes. PNGs, ``.bin`` files, the npz rasters (fixed zip timestamps) and the
JSON infos are byte-identical for the same seed and settings.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nsmae.datasets.synthetic.geometry import Solids, pose_matrix
from nsmae.datasets.synthetic.objects import ATTRIBUTE_NAMES, ActorConfig, Actors, generate_actors
from nsmae.datasets.synthetic.sensors import (
    CameraSpec,
    LidarSpec,
    make_rig,
    render_camera,
    scan_lidar,
)
from nsmae.datasets.synthetic.world import EgoRoute, World, WorldConfig, generate_world
from nsmae.errors import ConfigError
from nsmae.fileio import atomic_open, atomic_write_text, npz_bytes
from nsmae.structures import CLASSES, MAP_LAYERS, points_in_boxes, wrap_angle

__all__ = ["SyntheticConfig", "Scene", "build_scene", "render_frame", "generate_dataset", "FORMAT_VERSION"]

FORMAT_VERSION = "1.0"
_CONVENTIONS = ("lidar frame x forward, y left, z up; boxes (x, y, z, dx, dy, dz, yaw) geometric centre, "
                "yaw ccw about +z from +x; a2b maps frame a into frame b")
_OWN_FILE = re.compile(r"^\.?s\d{4,}_[fw]\d+\.(bin|png|npz)(\..*\.tmp)?$")


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that determines the generated dataset (with the seed, it fixes every byte).

    Args:
        scenes: number of scenes; frames_per_scene: keyframes per scene.
        cameras: cameras of the nuScenes rig to render (first ``n`` of ``NUSCENES_CAMERAS``).
        image_size: ``(H, W)``.
        rig: optional custom cameras (:class:`~.sensors.CameraSpec`: name, yaw, mounting, field of view);
            replaces ``cameras`` when given.
        principal_y: row of the principal point as a fraction of the image height (the horizon).
        seed: base seed; scene ``i`` uses ``SeedSequence([seed, i])``.
        val_scenes: scenes in the validation split (the last ones); None: 20 % (at least one when
            there are two or more scenes).
        lidar_beams, azimuth_res, max_range: the lidar (degrees, metres).
        sweeps: previous sweeps listed per keyframe.
        lidar_hz, keyframe_hz: sweep and keyframe rates; their ratio must be an integer.
        map_resolution, map_range: BEV rasters cover ``[-map_range, map_range]^2`` metres around the lidar.
        noise: photometric, range and intensity noise and lidar dropout.
        shadows: sun shadows in the images.
        label_range: boxes whose centre lies within this BEV distance of the lidar are labelled.
        count_margin: boxes are grown by this many metres when counting ``num_lidar_pts`` (a noise-free
            surface return lies exactly on the box).
    """

    scenes: int = 20
    frames_per_scene: int = 20
    cameras: int = 6
    image_size: tuple[int, int] = (128, 352)
    seed: int = 0
    val_scenes: int | None = None
    lidar_beams: int = 32
    azimuth_res: float = 0.4
    max_range: float = 70.0
    sweeps: int = 9
    lidar_hz: float = 20.0
    keyframe_hz: float = 2.0
    map_resolution: float = 0.5
    map_range: float = 50.0
    noise: bool = True
    shadows: bool = True
    label_range: float = 80.0
    count_margin: float = 0.05
    rig: tuple[CameraSpec, ...] | None = None
    principal_y: float = 0.4

    def __post_init__(self):
        checks = [
            (self.scenes >= 1, "scenes", "at least 1"),
            (self.frames_per_scene >= 1, "frames_per_scene", "at least 1"),
            (len(self.image_size) == 2 and min(self.image_size) >= 2, "image_size", "(H, W) of at least 2 x 2"),
            (self.lidar_beams >= 1, "lidar_beams", "at least 1"),
            (0 < self.azimuth_res <= 45, "azimuth_res", "in (0, 45] degrees"),
            (self.max_range > 1.0, "max_range", "more than 1 m"),
            (self.sweeps >= 0, "sweeps", "0 or more"),
            (self.lidar_hz > 0 and self.keyframe_hz > 0, "lidar_hz / keyframe_hz", "positive"),
            (self.map_resolution > 0, "map_resolution", "positive"),
            (self.map_range > 0, "map_range", "positive"),
            (self.label_range > 0, "label_range", "positive"),
        ]
        for ok, key, expected in checks:
            if not ok:
                raise ConfigError(f"synthetic dataset: {key} must be {expected}, got {getattr(self, key, None)!r}")
        ratio = self.lidar_hz / self.keyframe_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"synthetic dataset: lidar_hz / keyframe_hz must be a whole number >= 1, got "
                              f"{self.lidar_hz} / {self.keyframe_hz}")
        if self.val_scenes is not None and not 0 <= self.val_scenes <= self.scenes:
            raise ConfigError(f"synthetic dataset: val_scenes must be in [0, scenes={self.scenes}], got "
                              f"{self.val_scenes}")
        if round(2 * self.map_range / self.map_resolution) < 1:
            raise ConfigError("synthetic dataset: map_range / map_resolution gives an empty raster")
        if self.rig is not None and (len(self.rig) == 0 or len({c.name for c in self.rig}) != len(self.rig)):
            raise ConfigError("synthetic dataset: rig must list at least one camera, with unique names")
        self.make_rig()  # validates the camera count and image size

    def make_rig(self):
        """The calibrated cameras of this dataset."""
        return make_rig(self.rig if self.rig is not None else self.cameras, self.image_size, self.principal_y)

    @property
    def ticks_per_keyframe(self) -> int:
        return int(round(self.lidar_hz / self.keyframe_hz))

    @property
    def n_val(self) -> int:
        if self.val_scenes is not None:
            return self.val_scenes
        return 0 if self.scenes < 2 else max(1, int(round(0.2 * self.scenes)))

    @property
    def lidar(self) -> LidarSpec:
        return LidarSpec(beams=self.lidar_beams, azimuth_res_deg=self.azimuth_res, max_range=self.max_range,
                         range_noise=0.02 if self.noise else 0.0, dropout=0.05 if self.noise else 0.0,
                         intensity_noise=0.02 if self.noise else 0.0)

    def tick_time(self, tick: int) -> float:
        return tick / self.lidar_hz


@dataclass
class Scene:
    """One scene: the static world, the ego's route and the objects (all a function of the seeds).

    Args:
        index: scene index (names its files and seeds its noise).
        world: a :class:`~.world.World`; route: the ego's :class:`~.world.EgoRoute` in it.
        actors: the labelled :class:`~.objects.Actors`.
    """

    index: int
    world: World
    route: EgoRoute
    actors: Actors

    @property
    def token(self) -> str:
        return f"s{self.index:04d}"


def build_scene(config: SyntheticConfig, index: int) -> Scene:
    """The world, ego route and objects of scene ``index`` (deterministic in ``config.seed`` and ``index``)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), int(index)]))
    K = config.ticks_per_keyframe
    t0 = config.tick_time(-config.sweeps)
    t1 = config.tick_time((config.frames_per_scene - 1) * K)
    world, route, centre = generate_world(rng, (t0, t1), WorldConfig())
    actors = generate_actors(rng, world, route, (t0, t1), centre,
                             ActorConfig(radius=config.label_range + 15.0))
    return Scene(index, world, route, actors)


_SCENE_CACHE: dict = {}


def _scene(config: SyntheticConfig, index: int) -> Scene:
    key = (config, index)
    if key not in _SCENE_CACHE:
        _SCENE_CACHE.clear()  # one scene at a time per process (workers take frames in scene order)
        _SCENE_CACHE[key] = build_scene(config, index)
    return _SCENE_CACHE[key]


def _ego2global(scene: Scene, t: float) -> np.ndarray:
    x, y, yaw = scene.route.pose(scene.world, t)[0]
    return pose_matrix(x, y, 0.0, yaw)


def _write_bytes(path: Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def _noise_rng(config: SyntheticConfig, scene: int, tick: int, stream: int):
    if not config.noise:
        return None
    return np.random.default_rng(np.random.SeedSequence([int(config.seed), int(scene), int(tick + config.sweeps),
                                                         int(stream)]))


def _sweep_name(scene: Scene, config: SyntheticConfig, tick: int) -> str:
    K = config.ticks_per_keyframe
    if tick >= 0 and tick % K == 0:
        return f"samples/LIDAR_TOP/{scene.token}_f{tick // K:04d}.bin"
    return f"sweeps/LIDAR_TOP/{scene.token}_w{tick + config.sweeps:05d}.bin"


def _m(a) -> list:
    return np.asarray(a, np.float64).tolist()


def render_frame(config: SyntheticConfig, scene: int | Scene, frame: int, root: str | os.PathLike | None,
                 return_arrays: bool = False):
    """Render keyframe ``frame`` of a scene and the non-key sweeps before it; write them under ``root``.

    Args:
        config: the dataset settings.
        scene: a scene index (built with :func:`build_scene`) or a :class:`Scene` (e.g. built by hand).
        frame: keyframe index within the scene.
        root: the dataset root; None renders without writing.
        return_arrays: also return the rendered arrays (images, hit buffers, points, masks) for tests.

    Returns:
        ``(info, arrays)``: the frame's info dict (``sample_idx`` is set by the caller) and a dict of
        arrays (empty unless ``return_arrays``).
    """
    scene = _scene(config, scene) if isinstance(scene, int | np.integer) else scene
    scene_index = scene.index
    K = config.ticks_per_keyframe
    lidar = config.lidar
    lidar2ego = lidar.lidar2ego
    ego2lidar = np.linalg.inv(lidar2ego)
    tick = frame * K
    t = config.tick_time(tick)
    ego2global = _ego2global(scene, t)
    lidar2global = ego2global @ lidar2ego
    global2lidar = np.linalg.inv(lidar2global)
    root = None if root is None else Path(root)
    arrays: dict = {}
    # Non-key sweeps owned by this keyframe: ticks after the previous keyframe (pre-roll for frame 0).
    first = -config.sweeps if frame == 0 else (frame - 1) * K + 1
    for tk in range(max(first, tick - config.sweeps), tick):
        if tk >= 0 and tk % K == 0:
            continue
        ts = config.tick_time(tk)
        l2g = _ego2global(scene, ts) @ lidar2ego
        solids = Solids.concat([scene.world.scenery, scene.actors.solids_at(ts)])
        scan = scan_lidar(scene.world, solids, l2g, lidar, rng=_noise_rng(config, scene_index, tk, 0))
        if root is not None:
            _write_bytes(root / _sweep_name(scene, config, tk), scan["points"].astype("<f4").tobytes())
        if return_arrays:
            arrays[f"sweep_{tk}"] = scan
    solids = Solids.concat([scene.world.scenery, scene.actors.solids_at(t)])
    n_scenery = len(scene.world.scenery)
    scan = scan_lidar(scene.world, solids, lidar2global, lidar, rng=_noise_rng(config, scene_index, tick, 0))
    points = scan["points"]
    token = f"{scene.token}_f{frame:04d}"
    lidar_path = f"samples/LIDAR_TOP/{token}.bin"
    if root is not None:
        _write_bytes(root / lidar_path, points.astype("<f4").tobytes())
    if return_arrays:
        arrays["lidar"] = scan
        arrays["solids"] = solids
        arrays["n_scenery"] = n_scenery
    # Cameras.
    cams = {}
    for k, cam in enumerate(config.make_rig()):
        out = render_camera(scene.world, solids, ego2global @ cam.cam2ego, cam.K, cam.height, cam.width,
                            shadows=config.shadows, rng=_noise_rng(config, scene_index, tick, 1 + k))
        path = f"samples/{cam.name}/{token}.png"
        if root is not None:
            import cv2

            ok, png = cv2.imencode(".png", out["image"][..., ::-1])  # OpenCV writes BGR
            if not ok:
                raise RuntimeError(f"cv2.imencode failed for {path}")
            _write_bytes(root / path, png.tobytes())
        if return_arrays:
            arrays[cam.name] = out
        cams[cam.name] = {
            "path": path, "width": int(cam.width), "height": int(cam.height), "cam_intrinsic": _m(cam.K),
            "cam2lidar": _m(ego2lidar @ cam.cam2ego), "cam2ego": _m(cam.cam2ego), "timestamp": t,
        }
    # Labels in the lidar frame.
    act = scene.actors
    boxes_g = act.boxes_at(t)
    R_g2l = global2lidar[:3, :3]
    centres = boxes_g[:, :3] @ R_g2l.T + global2lidar[:3, 3]
    ego_yaw = math.atan2(lidar2global[1, 0], lidar2global[0, 0])
    yaw = wrap_angle(boxes_g[:, 6] - ego_yaw)
    vel = act.velocity @ R_g2l[:2, :2].T
    sel = np.flatnonzero(np.hypot(centres[:, 0], centres[:, 1]) <= config.label_range)
    boxes_l = np.concatenate([centres[sel], boxes_g[sel, 3:6], yaw[sel, None]], 1)
    n_pts = points_in_boxes(points, boxes_l, margin=config.count_margin)
    annos = {
        # Metric columns rounded to a micrometre; yaw kept exact (rounding could leave [-pi, pi)).
        "gt_boxes": np.concatenate([np.round(boxes_l[:, :6], 6), boxes_l[:, 6:]], 1).tolist(),
        "gt_velocity": np.round(vel[sel], 6).tolist(),
        "gt_names": [CLASSES[i] for i in act.labels[sel]],
        "gt_attrs": [ATTRIBUTE_NAMES[i] for i in act.attrs[sel]],
        "num_lidar_pts": n_pts.tolist(),
        "instance_ids": [f"{scene.token}_o{i:04d}" for i in sel],
    }
    # Map rasters.
    mr = float(config.map_range)
    map_box = (-mr, -mr, mr, mr)
    masks = scene.world.rasterize(lidar2global, map_box, config.map_resolution)
    map_path = f"maps/{token}.npz"
    if root is not None:
        _write_bytes(root / map_path, npz_bytes(masks=masks))
    if return_arrays:
        arrays["masks"] = masks
        arrays["actor_index"] = sel
    sweeps = []
    for tk in range(tick - 1, tick - config.sweeps - 1, -1):
        ts = config.tick_time(tk)
        s2g = _ego2global(scene, ts) @ lidar2ego
        sweeps.append({"path": _sweep_name(scene, config, tk), "timestamp": ts, "sensor2lidar": _m(global2lidar @ s2g)})
    info = {
        "sample_idx": -1,
        "token": token,
        "scene_token": scene.token,
        "frame_idx": int(frame),
        "timestamp": t,
        "ego2global": _m(ego2global),
        "lidar": {"path": lidar_path, "num_features": 5, "num_points": int(len(points)), "lidar2ego": _m(lidar2ego)},
        "sweeps": sweeps,
        "cameras": cams,
        "annos": annos,
        "map": {"path": map_path, "range": list(map_box), "resolution": float(config.map_resolution)},
    }
    return info, arrays


def _task(args):
    config, scene, frame, root = args
    info, _ = render_frame(config, scene, frame, root)
    return scene, frame, info


def metainfo(config: SyntheticConfig, split: str) -> dict:
    return {
        "version": FORMAT_VERSION,
        "dataset": "nsmae-synthetic",
        "classes": list(CLASSES),
        "map_layers": list(MAP_LAYERS),
        "point_features": ["x", "y", "z", "intensity", "ring"],
        "intensity_range": [0.0, 1.0],
        "conventions": _CONVENTIONS,
        "cameras": [c.name for c in config.make_rig()],
        "split": split,
        # Optional extensions (not required by the format):
        "num_lidar_pts_margin": config.count_margin,
        "generator": json.loads(json.dumps(asdict(config))),  # tuples -> lists
    }


def generate_dataset(out: str | os.PathLike, config: SyntheticConfig = SyntheticConfig(), workers: int = 1,
                     progress: bool = True) -> dict:
    """Generate the synthetic dataset under ``out`` (infos_train.json, infos_val.json, samples/, sweeps/, maps/).

    Frames are rendered by ``workers`` processes (0 or 1: in this process). Files are written atomically;
    the info files last, so an interrupted run leaves either the previous infos or none. Files of an
    earlier run into the same folder that this run does not produce are removed.

    Returns:
        a summary dict: ``root``, ``frames`` per split, ``boxes`` per class, ``points_per_frame`` (mean).
    """
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    tasks = [(config, s, f, str(root)) for s in range(config.scenes) for f in range(config.frames_per_scene)]
    results = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="frame", desc=f"synthetic -> {root}")
    try:
        if workers and workers > 1:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(int(workers)) as pool:
                for scene, frame, info in pool.imap(_task, tasks, chunksize=1):
                    results[(scene, frame)] = info
                    if bar is not None:
                        bar.update(1)
        else:
            for task in tasks:
                scene, frame, info = _task(task)
                results[(scene, frame)] = info
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    n_val = config.n_val
    val_from = config.scenes - n_val
    splits = {"train": [], "val": []}
    for (scene, frame) in sorted(results):
        splits["val" if scene >= val_from else "train"].append(results[(scene, frame)])
    for split, infos in splits.items():
        for i, info in enumerate(infos):
            info["sample_idx"] = i
        doc = {"metainfo": metainfo(config, split), "data_list": infos}
        atomic_write_text(root / f"infos_{split}.json", json.dumps(doc, allow_nan=False) + "\n")
    _remove_stale(root, results.values())
    boxes = Counter(name for info in results.values() for name in info["annos"]["gt_names"])
    return {
        "root": str(root),
        "frames": {k: len(v) for k, v in splits.items()},
        "boxes": {c: boxes.get(c, 0) for c in CLASSES},
    }


def _remove_stale(root: Path, infos) -> None:
    """Delete generator-named files (and leftover temporaries) of earlier runs that no info refers to."""
    keep = set()
    for info in infos:
        keep.add(info["lidar"]["path"])
        keep.update(s["path"] for s in info["sweeps"])
        keep.update(c["path"] for c in info["cameras"].values())
        keep.add(info["map"]["path"])
    folders = [root / "sweeps" / "LIDAR_TOP", root / "maps"]
    if (root / "samples").is_dir():
        folders += [p for p in (root / "samples").iterdir() if p.is_dir()]
    for folder in folders:
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            rel = p.relative_to(root).as_posix()
            if p.is_file() and _OWN_FILE.match(p.name) and rel not in keep:
                p.unlink()
