"""nuScenes (and nuScenes-format tables such as Lyft's) -> nsmae info files (docs/dataset_format.md).

:func:`convert_nuscenes` reads the official JSON tables of a release
(``<root>/<version>/*.json``: sample, sample_data, calibrated_sensor, sensor,
ego_pose, sample_annotation, instance, category, attribute, scene, log; map is
optional) directly, without nuscenes-devkit (which pins ``numpy < 2``), and
writes one info file per official split (:mod:`.nusc_splits`, by scene name).
:func:`convert_mmdet3d_info_json` converts an mmdetection3d v1.1 info file
(read from its JSON dump, never from the pickle) into the same format.

The frame change
----------------
Our lidar frame is x forward, y left, z up (docs/conventions.md, "Frames"); nuScenes'
LIDAR_TOP is x right, y forward, z up. Every quantity written is in OUR frame:
boxes, velocities, ``cam2lidar``, ``lidar2ego`` (``= lidartop2ego @
inv(sensor2lidar)``), each sweep's ``sensor2lidar`` and the map rasters. The
point files stay untouched in the raw sensor frame, so the keyframe's
``lidar.sensor2lidar`` (4x4) maps raw keyframe points into our frame and a
sweep's ``sensor2lidar`` maps raw sweep points into our keyframe frame.
:func:`sensor_frame_rotation` picks that rotation about z: the multiple of
90 degrees nearest to the sensor's mounting yaw, so that our frame's axes are
the ego's (for nuScenes' LIDAR_TOP exactly ``p_ours = R p_top`` with
``R = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]``; for Lyft's, mounted backwards, a
half turn).

What each field is
------------------
- ``timestamp`` (sample, camera, sweep): absolute seconds (the tables' microseconds / 1e6).
- ``ego2global``: the ego pose of the keyframe LIDAR_TOP sample_data.
- cameras: the six keyframe images, ``cam_intrinsic`` K, ``cam2ego`` (the
  calibration) and ``cam2lidar`` through the global frame with the camera's
  own ego pose (as mmdetection3d's ``obtain_sensor2top``).
- sweeps: up to ``max_sweeps`` previous LIDAR_TOP sample_data (the ``prev``
  chain, earlier keyframes included), newest first, with ``sensor2lidar``
  through both ego poses.
- boxes: the sample's annotations whose category maps to a detection class
  (:data:`NAME_MAPPING`, mmdetection3d's ``NameMapping``; other categories are
  left out, as the schema requires), in our lidar frame (:func:`~nsmae.structures.nuscenes.global_boxes_to_lidar`:
  ``dx`` = length = ``size[1]``, ``dy`` = width = ``size[0]``, yaw the
  heading of the box's x axis, the devkit's ``quaternion_yaw``); velocity as
  the devkit's ``box_velocity`` (:func:`annotation_velocities`) rotated into
  our frame, NaN (``null``) where unknown; ``gt_attrs`` the annotation's
  attribute (``""`` when none); ``num_lidar_pts`` and ``instance_ids``
  (instance tokens) from the annotation.
- maps: with the map expansion (``<root>/maps/expansion/<location>.json``,
  v1.3) the six BEV layers are rasterised in the keyframe lidar frame
  (:class:`MapExpansion`) and written to ``<root>/<map_dir>/<token>.npz``;
  without it the converter says so once per location and writes no ``map``
  key (the targets are absent, not empty).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.datasets.infos import SUPPORTED_VERSIONS, check_relative_path, resolve_path, write_infos
from nsmae.errors import DataError
from nsmae.fileio import atomic_open, json_safe, npz_bytes
from nsmae.structures import (
    ATTRIBUTES,
    CLASSES,
    MAP_LAYERS,
    NUSCENES_CAMERAS,
    global_boxes_to_lidar,
    quaternion_to_rotmat,
    wrap_angle,
)

from .nusc_splits import version_splits

__all__ = [
    "LIDAR_CHANNEL",
    "REQUIRED_TABLES",
    "NAME_MAPPING",
    "MMDET3D_ATTRIBUTES",
    "MAP_RANGE",
    "MAP_RESOLUTION",
    "NuScenesTables",
    "load_tables",
    "pose_matrix",
    "sensor_frame_rotation",
    "annotation_velocities",
    "MapExpansion",
    "find_map_expansion",
    "convert_nuscenes",
    "convert_mmdet3d_info_json",
    "image_size",
]

#: The lidar whose keyframes become samples.
LIDAR_CHANNEL = "LIDAR_TOP"
#: Tables a release folder must hold (``map`` is optional: only its log links are in it).
REQUIRED_TABLES = ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "sample_annotation",
                   "instance", "category", "attribute", "scene", "log")
#: nuScenes category -> detection class: mmdetection3d's ``NuScenesDataset.NameMapping``, plus the Lyft
#: categories that are one of the ten classes (Lyft names have no dot, so the two sets cannot clash).
NAME_MAPPING = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
    # Lyft Level 5 (nuScenes-format tables)
    "car": "car", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle", "bicycle": "bicycle",
    "pedestrian": "pedestrian",
}
#: mmdetection3d's ``attr_label`` order (``NuScenesDataset.AttrMapping``); index 8 is "no attribute".
MMDET3D_ATTRIBUTES = ("cycle.with_rider", "cycle.without_rider", "pedestrian.moving", "pedestrian.standing",
                      "pedestrian.sitting_lying_down", "vehicle.moving", "vehicle.parked", "vehicle.stopped")
#: BEV map raster extent ``[x_min, y_min, x_max, y_max]`` in the lidar frame and cell size (BEVFusion's).
MAP_RANGE = (-50.0, -50.0, 50.0, 50.0)
MAP_RESOLUTION = 0.5
#: Our map layer -> the map-expansion layers drawn into it.
_EXPANSION_LAYERS = {"drivable_area": ("drivable_area",), "ped_crossing": ("ped_crossing",),
                     "walkway": ("walkway",), "stop_line": ("stop_line",), "carpark_area": ("carpark_area",),
                     "divider": ("road_divider", "lane_divider")}
_LINE_LAYERS = frozenset({"divider"})
_POINT_FEATURES = ["x", "y", "z", "intensity", "ring"]
_CONVENTIONS = ("lidar frame x forward, y left, z up; boxes (x, y, z, dx, dy, dz, yaw) geometric centre, yaw ccw "
                "about +z from +x; a2b maps frame a into frame b; point files in the raw sensor frame "
                "(lidar.sensor2lidar / sweeps[].sensor2lidar map them into the lidar frame)")
_ATTRS = frozenset(ATTRIBUTES)


def _log_print(msg: str) -> None:
    print(msg, flush=True)


# ------------------------------------------------------------------------------------------------ geometry
def pose_matrix(rotation: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """The 4x4 float64 transform of a nuScenes pose: quaternion ``(w, x, y, z)`` and translation (3,)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_rotmat(np.asarray(rotation, np.float64))[0]
    m[:3, 3] = np.asarray(translation, np.float64)
    return m


def sensor_frame_rotation(sensor2ego: np.ndarray) -> np.ndarray:
    """The 4x4 rotation ``sensor2lidar`` from a lidar's raw frame into ours (x forward, y left, z up).

    It is the rotation about z by the multiple of 90 degrees nearest to the
    sensor's yaw in the ego frame, so that ``lidar2ego = sensor2ego @
    inv(sensor2lidar)`` has (nearly) the identity rotation. nuScenes' LIDAR_TOP
    (yaw about -90 degrees) gives exactly ``[[0, 1, 0], [-1, 0, 0], [0, 0, 1]]``.

    Args:
        sensor2ego: (4, 4) (or 3x3) mounting of the sensor.
    Returns:
        (4, 4) float64, entries exactly 0 and +-1.
    """
    r = np.asarray(sensor2ego, np.float64)[:3, :3]
    quarter = int(np.round(math.atan2(r[1, 0], r[0, 0]) / (math.pi / 2))) % 4
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[quarter]
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


# ------------------------------------------------------------------------------------------------ tables
class NuScenesTables:
    """The JSON tables of one release folder, each a list of records plus a token index.

    Args:
        folder: the version folder (``<root>/v1.0-trainval``).
        tables: table name -> list of records (each with a ``token``).
    """

    def __init__(self, folder: Path, tables: dict[str, list[dict]]):
        self.folder = Path(folder)
        self.tables = tables
        self._index: dict[str, dict[str, dict]] = {}

    def rows(self, table: str) -> list[dict]:
        """All records of ``table`` (an empty list for an absent optional table)."""
        return self.tables.get(table, [])

    def index(self, table: str) -> dict[str, dict]:
        """token -> record of ``table`` (built once)."""
        if table not in self._index:
            self._index[table] = {r["token"]: r for r in self.rows(table)}
        return self._index[table]

    def get(self, table: str, token: str, referrer: str) -> dict:
        """The ``table`` record of ``token``; DataError naming who referred to it when there is none."""
        rec = self.index(table).get(token)
        if rec is None:
            raise DataError(f"nuScenes tables {self.folder}: {referrer} refers to {table} token {token!r}, which "
                            f"{self.folder / (table + '.json')} does not hold (incomplete or mixed-up tables)")
        return rec


def load_tables(root: str | os.PathLike, version: str, tables: Sequence[str] = REQUIRED_TABLES,
                optional: Sequence[str] = ("map",)) -> NuScenesTables:
    """Read the JSON tables of ``<root>/<version>/``.

    Args:
        root: the dataset root (holding ``samples/``, ``sweeps/``, ``maps/`` and the version folder).
        version: the release folder name (``v1.0-trainval``, ``v1.0-mini``, ``v1.0-test``, ``v1.01-train``).
        tables: tables that must be present.
        optional: tables read when present.
    Returns:
        the tables.
    Raises:
        DataError naming the folder or the file: a missing version folder or table, a file that is not
        JSON, not a list of records, or a record without a ``token``.
    """
    folder = Path(root) / version
    if not folder.is_dir():
        found = sorted(p.name for p in Path(root).iterdir() if p.is_dir()) if Path(root).is_dir() else None
        where = f"{root} holds folders {found}" if found is not None else f"{root} does not exist"
        raise DataError(f"nuScenes version folder {folder} does not exist ({where}); pass --root DATA --version "
                        f"<the folder holding sample.json, sample_data.json, ...>")
    missing = [t for t in tables if not (folder / f"{t}.json").is_file()]
    if missing:
        raise DataError(f"nuScenes tables {folder}: missing {', '.join(f'{t}.json' for t in missing)} "
                        f"(a release folder holds {', '.join(f'{t}.json' for t in tables)})")
    out: dict[str, list[dict]] = {}
    for t in list(tables) + [t for t in optional if (folder / f"{t}.json").is_file()]:
        path = folder / f"{t}.json"
        try:
            rows = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DataError(f"nuScenes table {path} is not valid JSON: {e.msg} at line {e.lineno}") from e
        except (OSError, UnicodeDecodeError) as e:
            raise DataError(f"nuScenes table {path} cannot be read: {e}") from e
        if not isinstance(rows, list) or not all(isinstance(r, dict) and "token" in r for r in rows):
            raise DataError(f"nuScenes table {path}: expected a JSON list of records, each with a 'token'")
        out[t] = rows
    return NuScenesTables(folder, out)


def annotation_velocities(tables: NuScenesTables, max_time_diff: float = 1.5) -> tuple[dict[str, int], np.ndarray]:
    """Global velocities (m/s) of every sample_annotation, as the devkit's ``NuScenes.box_velocity``.

    The centred difference of the previous and next annotation of the
    instance over their time difference (sample timestamps), or the one-sided
    difference with the current one at a track's end; NaN for a lone
    annotation or when the time difference exceeds ``max_time_diff`` (twice
    that for a centred difference). A ``prev`` / ``next`` token that the
    tables do not hold (a subset of a release) counts as absent.

    Returns:
        ``(row_of, velocity)``: annotation token -> row, and (A, 3) float64 velocities in the global frame.
    """
    anns = tables.rows("sample_annotation")
    row_of = {a["token"]: i for i, a in enumerate(anns)}
    n = len(anns)
    if n == 0:
        return row_of, np.zeros((0, 3))
    samples = tables.index("sample")
    trans = np.array([a["translation"] for a in anns], np.float64).reshape(n, 3)
    stamps = np.array([samples[a["sample_token"]]["timestamp"] if a["sample_token"] in samples else np.nan
                       for a in anns], np.float64) * 1e-6
    prev = np.array([row_of.get(a["prev"], -1) for a in anns], np.int64)
    nxt = np.array([row_of.get(a["next"], -1) for a in anns], np.int64)
    cur = np.arange(n)
    first = np.where(prev >= 0, prev, cur)
    last = np.where(nxt >= 0, nxt, cur)
    dt = stamps[last] - stamps[first]
    limit = np.where((prev >= 0) & (nxt >= 0), 2 * max_time_diff, max_time_diff)
    ok = ((prev >= 0) | (nxt >= 0)) & (dt <= limit) & (dt > 0)
    vel = np.full((n, 3), np.nan)
    vel[ok] = (trans[last[ok]] - trans[first[ok]]) / dt[ok, None]
    return row_of, vel


# ------------------------------------------------------------------------------------------------ maps
class MapExpansion:
    """The BEV layers of one nuScenes map-expansion file (basemap v1.3 JSON), rasterised around a pose.

    The file's ``node`` table holds the vertices (global x, y); ``polygon``
    records list ``exterior_node_tokens`` and ``holes`` (``[{"node_tokens": [...]}]``),
    ``line`` records ``node_tokens``. Our layers: ``drivable_area`` (records
    with ``polygon_tokens``), ``ped_crossing``, ``walkway``, ``stop_line``,
    ``carpark_area`` (``polygon_token``) and ``divider`` (``road_divider`` and
    ``lane_divider``, ``line_token``).

    Args:
        data: the parsed JSON.
        name: where it came from (for messages).
    """

    def __init__(self, data: Mapping, name: str = "<map>"):
        self.name = name
        self.version = str(data.get("version", "1.0"))
        try:
            nodes = data["node"]
            self._node_row = {n["token"]: i for i, n in enumerate(nodes)}
            self.nodes = np.array([[n["x"], n["y"]] for n in nodes], np.float64).reshape(-1, 2)
            polygons = {p["token"]: p for p in data["polygon"]}
            lines = {ln["token"]: ln for ln in data["line"]}
            # per our layer: a list of geometries, each a list of rings (node-row arrays); polygons: exterior first
            self._geoms: dict[str, list[list[np.ndarray]]] = {}
            for ours, theirs in _EXPANSION_LAYERS.items():
                geoms: list[list[np.ndarray]] = []
                for layer in theirs:
                    for rec in data.get(layer, []):
                        if ours in _LINE_LAYERS:
                            ring = self._rows(lines[rec["line_token"]]["node_tokens"], f"{layer} {rec['token']}")
                            if len(ring) >= 2:  # a few Queenstown lines have no nodes
                                geoms.append([ring])
                            continue
                        tokens = rec["polygon_tokens"] if "polygon_tokens" in rec else [rec["polygon_token"]]
                        for tok in tokens:
                            poly = polygons[tok]
                            rings = [self._rows(poly["exterior_node_tokens"], f"polygon {tok}")]
                            rings += [self._rows(h["node_tokens"], f"polygon {tok} hole")
                                      for h in poly.get("holes", [])]
                            if len(rings[0]) >= 3:
                                geoms.append([r for r in rings if len(r) >= 3])
                self._geoms[ours] = geoms
        except (KeyError, TypeError) as e:
            raise DataError(f"map expansion {name}: not the basemap v1.3 layout (node / polygon / line tables and "
                            f"drivable_area, ped_crossing, walkway, stop_line, carpark_area, road_divider, "
                            f"lane_divider records): missing or malformed {e}") from e
        # per layer: (G, 4) bounding boxes x_min, y_min, x_max, y_max of each geometry's first ring, for culling
        self._bounds = {}
        for ours, geoms in self._geoms.items():
            if not geoms:
                self._bounds[ours] = np.zeros((0, 4))
                continue
            first = [g[0] for g in geoms]
            starts = np.cumsum([0] + [len(r) for r in first[:-1]])
            xy = self.nodes[np.concatenate(first)]
            self._bounds[ours] = np.concatenate([np.minimum.reduceat(xy, starts, axis=0),
                                                 np.maximum.reduceat(xy, starts, axis=0)], axis=1)

    def _rows(self, tokens: Sequence[str], what: str) -> np.ndarray:
        try:
            return np.fromiter((self._node_row[t] for t in tokens), np.int64, len(tokens))
        except KeyError as e:
            raise DataError(f"map expansion {self.name}: {what} names node {e.args[0]!r}, which the node table "
                            f"does not hold") from e

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> MapExpansion:
        """Read a map-expansion JSON file (DataError naming it when it cannot be read or parsed)."""
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DataError(f"map expansion {path} is not valid JSON: {e.msg} at line {e.lineno}") from e
        except (OSError, UnicodeDecodeError) as e:
            raise DataError(f"map expansion {path} cannot be read: {e}") from e
        if not isinstance(data, dict):
            raise DataError(f"map expansion {path}: expected a JSON object of layers")
        return cls(data, str(path))

    def rasterize(self, lidar2global: np.ndarray, map_range: Sequence[float] = MAP_RANGE,
                  resolution: float = MAP_RESOLUTION, line_width: int = 2) -> np.ndarray:
        """(6, Y, X) uint8 0/1 masks of the layers (MAP_LAYERS order) in a lidar frame.

        Cell (row j, column i) covers x in ``x_min + [i, i+1) * resolution`` and
        y in ``y_min + [j, j+1) * resolution`` of the lidar frame: rows along y,
        columns along x, cell (0, 0) at ``(x_min, y_min)``. The frame's ground
        plane is its z = 0 plane: a map vertex ``g`` (global x, y) lands at
        ``A^-1 (g - b)`` with ``A = lidar2global[:2, :2]``, ``b =
        lidar2global[:2, 3]`` (the exact inverse of how the synthetic
        generator samples its cells). Polygons (exterior minus holes) are
        drawn with ``cv2.fillPoly`` and lines with ``cv2.polylines`` (width
        ``line_width`` cells, the devkit's 2) at 1/16-cell vertex precision.
        As in the devkit's ``get_map_mask`` (also cv2), every cell whose
        centre lies inside is set and so are the boundary cells the polygon
        covers part of: for an axis-aligned edge exactly those (a span
        ``[round(u_left), round(u_right)]`` in continuous cell coordinates),
        along a slanted edge to within about a cell. Layers come out up to a
        cell wider than the synthetic generator's centre-inside rule.

        Args:
            lidar2global: (4, 4) pose of the raster's frame.
            map_range: ``[x_min, y_min, x_max, y_max]`` in metres.
            resolution: metres per cell.
            line_width: divider width in cells.
        Returns:
            (6, Y, X) uint8.
        """
        import cv2

        t = np.asarray(lidar2global, np.float64)
        x_min, y_min, x_max, y_max = (float(v) for v in map_range)
        nx = int(round((x_max - x_min) / resolution))
        ny = int(round((y_max - y_min) / resolution))
        a, b = t[:2, :2], t[:2, 3]
        a_inv = np.linalg.inv(a)
        corners = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]]) @ a.T + b
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        shift = 4
        masks = []
        for layer in MAP_LAYERS:
            mask = np.zeros((ny, nx), np.uint8)
            bounds = self._bounds[layer]
            hit = np.flatnonzero((bounds[:, 0] <= hi[0]) & (bounds[:, 2] >= lo[0]) & (bounds[:, 1] <= hi[1])
                                 & (bounds[:, 3] >= lo[1]))
            if hit.size:
                geoms = [self._geoms[layer][k] for k in hit.tolist()]
                rings = [r for g in geoms for r in g]
                xy = self.nodes[np.concatenate(rings)]
                uv = ((xy - b) @ a_inv.T - (x_min, y_min)) / resolution - 0.5  # continuous cell coords, centres at ints
                fixed = np.round(np.clip(uv, -(2**26), 2**26) * (1 << shift)).astype(np.int32)
                pts = np.split(fixed, np.cumsum([len(r) for r in rings])[:-1])
                k = 0
                for g in geoms:
                    parts, k = pts[k:k + len(g)], k + len(g)
                    if layer in _LINE_LAYERS:
                        cv2.polylines(mask, parts, False, 1, thickness=line_width, lineType=cv2.LINE_8, shift=shift)
                    elif len(parts) == 1:
                        cv2.fillPoly(mask, parts[:1], 1, lineType=cv2.LINE_8, shift=shift)
                    else:  # holes are cut from this polygon only, not from the others drawn before it
                        one = np.zeros_like(mask)
                        cv2.fillPoly(one, parts[:1], 1, lineType=cv2.LINE_8, shift=shift)
                        cv2.fillPoly(one, parts[1:], 0, lineType=cv2.LINE_8, shift=shift)
                        mask |= one
            masks.append(mask)
        return np.stack(masks)


def find_map_expansion(root: str | os.PathLike, location: str) -> Path | None:
    """``<root>/maps/expansion/<location>.json`` (the v1.3 layout) or ``<root>/maps/<location>.json``, or None."""
    for p in (Path(root) / "maps" / "expansion" / f"{location}.json", Path(root) / "maps" / f"{location}.json"):
        if p.is_file():
            return p
    return None


# ------------------------------------------------------------------------------------------------ conversion
def _m(a: np.ndarray) -> list:
    return np.asarray(a, np.float64).tolist()


class _Converter:
    """Per-release state of :func:`convert_nuscenes`: indexes, velocities, maps and the notes to report."""

    def __init__(self, root: Path, tables: NuScenesTables, max_sweeps: int, check_files: bool, with_maps: bool,
                 map_dir: str, map_range: Sequence[float], map_resolution: float, log: Callable[[str], None]):
        self.root, self.t, self.max_sweeps, self.check_files = root, tables, max_sweeps, check_files
        self.with_maps, self.map_dir, self.log = with_maps, map_dir.strip("/"), log
        self.map_range, self.map_resolution = [float(v) for v in map_range], float(map_resolution)
        self.notes: Counter = Counter()
        self.channel = {cs["token"]: tables.get("sensor", cs["sensor_token"], f"calibrated_sensor {cs['token']}")[
            "channel"] for cs in tables.rows("calibrated_sensor")}
        self.keyframe: dict[tuple[str, str], dict] = {}  # (sample token, channel) -> its keyframe sample_data
        for sd in tables.rows("sample_data"):
            if sd.get("is_key_frame"):
                if sd["calibrated_sensor_token"] not in self.channel:
                    tables.get("calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
                self.keyframe[(sd["sample_token"], self.channel[sd["calibrated_sensor_token"]])] = sd
        self.anns_of: dict[str, list[int]] = defaultdict(list)
        for i, a in enumerate(tables.rows("sample_annotation")):
            self.anns_of[a["sample_token"]].append(i)
        self.ann_row, self.velocity = annotation_velocities(tables)
        self.class_of_instance = {}
        for inst in tables.rows("instance"):
            cat = tables.get("category", inst["category_token"], f"instance {inst['token']}")["name"]
            self.class_of_instance[inst["token"]] = NAME_MAPPING.get(cat)
        self.attr_name = {a["token"]: a["name"] for a in tables.rows("attribute")}
        self.maps: dict[str, MapExpansion | None] = {}
        self.with_annos = len(tables.rows("sample_annotation")) > 0

    # ------------------------------------------------------------------ helpers
    def _num_points(self, sd: dict) -> dict:
        """``{"num_points": n}`` from the point file's size (float32 rows of the format's 5 features) when the
        files are checked and the size is whole rows; ``{}`` otherwise. LoadPoints compares the file with it."""
        if not self.check_files:
            return {}
        size = (self.root / sd["filename"]).stat().st_size
        row = 4 * len(_POINT_FEATURES)
        return {"num_points": size // row} if size % row == 0 else {}

    def _path(self, sd: dict) -> str:
        rel = sd["filename"]
        field = f"sample_data[{sd['token']}].filename"
        check_relative_path(rel, self.t.folder / "sample_data.json", field)
        if self.check_files:
            p = resolve_path(self.root, rel, self.t.folder / "sample_data.json", field)
            if not p.is_file():
                raise DataError(f"nuScenes sample_data {sd['token']} names {rel}, which does not exist under "
                                f"{self.root} (download the blobs, or convert with --no-check-files)")
        return rel

    def _sensor2global(self, sd: dict) -> tuple[np.ndarray, np.ndarray, dict]:
        cs = self.t.get("calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
        ep = self.t.get("ego_pose", sd["ego_pose_token"], f"sample_data {sd['token']}")
        return pose_matrix(cs["rotation"], cs["translation"]), pose_matrix(ep["rotation"], ep["translation"]), cs

    def _map(self, location: str) -> MapExpansion | None:
        if location not in self.maps:
            path = find_map_expansion(self.root, location) if self.with_maps else None
            if path is None:
                if self.with_maps:
                    self.log(f"map expansion {self.root / 'maps' / 'expansion' / (location + '.json')} not found: "
                             f"map layers are absent for {location} (no 'map' key, no BEV segmentation targets)")
                self.maps[location] = None
            else:
                self.maps[location] = MapExpansion.from_file(path)
        return self.maps[location]

    # ------------------------------------------------------------------ one sample
    def sample(self, s: dict, scene: dict, location: str, sample_idx: int, frame_idx: int) -> dict:
        token = s["token"]
        sd = self.keyframe.get((token, LIDAR_CHANNEL))
        if sd is None:
            raise DataError(f"nuScenes sample {token} (scene {scene['name']}) has no {LIDAR_CHANNEL} keyframe in "
                            f"{self.t.folder / 'sample_data.json'}")
        top2ego, ego2global, _ = self._sensor2global(sd)
        fix = sensor_frame_rotation(top2ego)
        lidar2ego = top2ego @ fix.T
        global2top = np.linalg.inv(ego2global @ top2ego)
        into_ours = fix @ global2top  # global -> our keyframe lidar frame

        sweeps, cur = [], sd
        while len(sweeps) < self.max_sweeps and cur["prev"]:
            prev = self.t.index("sample_data").get(cur["prev"])
            if prev is None:
                self.notes["keyframes whose sweep chain leaves the tables (fewer sweeps listed)"] += 1
                break
            s2e, e2g, _ = self._sensor2global(prev)
            sweeps.append({"path": self._path(prev), "timestamp": prev["timestamp"] * 1e-6,
                           "sensor2lidar": _m(into_ours @ e2g @ s2e), **self._num_points(prev)})
            cur = prev

        cams = {}
        for name in NUSCENES_CAMERAS:
            c = self.keyframe.get((token, name))
            if c is None:
                raise DataError(f"nuScenes sample {token} (scene {scene['name']}) has no {name} keyframe in "
                                f"{self.t.folder / 'sample_data.json'} (the format needs the six cameras "
                                f"{list(NUSCENES_CAMERAS)})")
            cam2ego, e2g, cs = self._sensor2global(c)
            k = np.asarray(cs.get("camera_intrinsic") or [], np.float64)
            if k.shape != (3, 3):
                raise DataError(f"nuScenes calibrated_sensor {cs['token']} ({name}): camera_intrinsic must be 3x3, "
                                f"got {cs.get('camera_intrinsic')!r}")
            cams[name] = {"path": self._path(c), "width": int(c["width"]), "height": int(c["height"]),
                          "cam_intrinsic": _m(k), "cam2lidar": _m(into_ours @ e2g @ cam2ego), "cam2ego": _m(cam2ego),
                          "timestamp": c["timestamp"] * 1e-6}

        info = {
            "sample_idx": sample_idx, "token": token, "scene_token": scene["token"], "frame_idx": frame_idx,
            "timestamp": s["timestamp"] * 1e-6, "ego2global": _m(ego2global),
            "lidar": {"path": self._path(sd), "num_features": len(_POINT_FEATURES), "lidar2ego": _m(lidar2ego),
                      "sensor2lidar": _m(fix), **self._num_points(sd)},
            "sweeps": sweeps, "cameras": cams,
            "scene_name": scene["name"], "location": location,
        }
        if self.with_annos:
            info["annos"] = self._annos(token, lidar2ego, ego2global)
        expansion = self._map(location)
        if expansion is not None:
            masks = expansion.rasterize(ego2global @ lidar2ego, self.map_range, self.map_resolution)
            rel = f"{self.map_dir}/{token}.npz"
            target = resolve_path(self.root, rel, "<converter>", "map.path")
            try:
                with atomic_open(target, "wb") as f:
                    f.write(npz_bytes(masks=masks))
            except OSError as e:
                raise DataError(f"cannot write the map raster {target}: {e} (the rasters go under the data root; "
                                f"make {self.root / self.map_dir} writable, or convert with --no-maps)") from e
            info["map"] = {"path": rel, "range": list(self.map_range), "resolution": self.map_resolution}
        return info

    def _annos(self, token: str, lidar2ego: np.ndarray, ego2global: np.ndarray) -> dict:
        rows = self.t.rows("sample_annotation")
        keep, names = [], []
        for i in self.anns_of.get(token, []):
            inst = rows[i]["instance_token"]
            if inst not in self.class_of_instance:
                self.t.get("instance", inst, f"sample_annotation {rows[i]['token']}")
            cls = self.class_of_instance[inst]
            if cls is None:
                self.notes["annotations of other categories left out"] += 1
                continue
            keep.append(i)
            names.append(cls)
        anns = [rows[i] for i in keep]
        m = len(anns)
        boxes = global_boxes_to_lidar(
            np.array([a["translation"] for a in anns], np.float64).reshape(m, 3),
            np.array([a["size"] for a in anns], np.float64).reshape(m, 3),
            np.array([a["rotation"] for a in anns], np.float64).reshape(m, 4),
            self.velocity[keep][:, :2].reshape(m, 2), lidar2ego, ego2global)
        bad = np.flatnonzero((boxes[:, 3:6] <= 0).any(axis=1))
        if bad.size:
            a = anns[int(bad[0])]
            raise DataError(f"nuScenes sample_annotation {a['token']}: size {a['size']} must be positive (w, l, h)")
        attrs = []
        for a in anns:
            found = [self.attr_name.get(t, "") for t in a.get("attribute_tokens", [])]
            if len(found) > 1:
                self.notes["annotations with several attributes (the first kept)"] += 1
            name = found[0] if found else ""
            if name and name not in _ATTRS:
                self.notes[f"attributes outside the nuScenes set written as '' (e.g. {name})"] += 1
                name = ""
            attrs.append(name)
        counts = [int(a.get("num_lidar_pts", 0)) for a in anns]
        if any(c < 0 for c in counts):
            self.notes["annotations with num_lidar_pts < 0 (not counted, as in Lyft) written as 0"] += sum(
                c < 0 for c in counts)
            counts = [max(c, 0) for c in counts]
        return {"gt_boxes": boxes[:, :7], "gt_velocity": boxes[:, 7:9], "gt_names": names, "gt_attrs": attrs,
                "num_lidar_pts": counts, "instance_ids": [a["instance_token"] for a in anns]}


def _metainfo(dataset_version: str, split: str, max_sweeps: int, map_info: str | None) -> dict:
    return {"version": SUPPORTED_VERSIONS[-1], "dataset": "nuscenes", "classes": list(CLASSES),
            "map_layers": list(MAP_LAYERS), "point_features": list(_POINT_FEATURES), "intensity_range": [0.0, 255.0],
            "conventions": _CONVENTIONS, "cameras": list(NUSCENES_CAMERAS), "split": split,
            "nuscenes_version": dataset_version, "max_sweeps": max_sweeps, "map_expansion": map_info}


def convert_nuscenes(root: str | os.PathLike, version: str, out: str | os.PathLike, max_sweeps: int = 9,
                     splits: Mapping[str, Iterable[str]] | None = None, check_files: bool = True,
                     with_maps: bool = True, map_dir: str = "maps/nsmae", map_range: Sequence[float] = MAP_RANGE,
                     map_resolution: float = MAP_RESOLUTION,
                     progress: Callable[[Iterable, int, str], Iterable] | None = None,
                     log: Callable[[str], None] = _log_print) -> dict:
    """Convert a nuScenes release (or nuScenes-format tables) into ``<out>/infos_<split>.json``.

    Paths in the infos are relative to ``root`` (the ``data_root`` of
    :class:`~nsmae.datasets.MultiModalDataset`); map rasters go to
    ``<root>/<map_dir>/<token>.npz`` (kept apart from nuScenes' own ``maps/``
    files). Each file is validated before it is written.

    Args:
        root: the dataset root (``samples/``, ``sweeps/``, ``maps/``, ``<version>/``).
        version: the release folder, e.g. ``v1.0-trainval`` or ``v1.0-mini``.
        out: folder for the info files.
        max_sweeps: previous lidar sweeps listed per keyframe (>= 0).
        splits: ``{split_name: scene names}``; None takes the official split of the release
            (:func:`~nsmae.datasets.converters.nusc_splits.version_splits`).
        check_files: check that every lidar, sweep and image file exists (inside ``root``).
        with_maps: rasterise the map layers when the map expansion is present.
        map_dir: folder under ``root`` for the rasters.
        map_range, map_resolution: raster extent ``[x_min, y_min, x_max, y_max]`` (m) and cell size (m).
        progress: ``progress(iterable, total, description)`` wrapping the per-sample loop (e.g. tqdm).
        log: where one-line messages go (a missing map expansion, notes on the data).
    Returns:
        ``{"files": {split: path}, "samples": {split: n}, "boxes": {class: n}, "scenes_missing": {split: n},
        "maps": {location: bool}, "notes": {note: count}}``.
    Raises:
        DataError naming the file, table, record or scene: missing tables, broken references, a scene in no
        split, a sample without its lidar or a camera, a missing file (``check_files``), a path leaving the root.
    """
    root = Path(root)
    if max_sweeps < 0:
        raise DataError(f"max_sweeps must be >= 0, got {max_sweeps}")
    tables = load_tables(root, version)
    if splits is None:
        official = version_splits(version)
        named = {out_name: (devkit, set(names)) for out_name, (devkit, names) in official.items()}
    else:
        named = {str(k): (str(k), set(v)) for k, v in splits.items()}
    conv = _Converter(root, tables, max_sweeps, check_files, with_maps, map_dir, map_range, map_resolution, log)

    scenes = tables.rows("scene")
    split_of: dict[str, str] = {}
    for sc in scenes:
        hits = [k for k, (_, names) in named.items() if sc["name"] in names]
        if len(hits) > 1:
            raise DataError(f"scene {sc['name']} is in more than one split: {hits}")
        if not hits:
            raise DataError(f"nuScenes scene {sc['name']} ({tables.folder / 'scene.json'}) is in none of the splits "
                            f"{sorted(named)} of {version}; wrong --version, or pass the splits explicitly")
        split_of[sc["token"]] = hits[0]
    present = {sc["name"] for sc in scenes}
    samples_of: dict[str, list[dict]] = defaultdict(list)
    for s in tables.rows("sample"):
        samples_of[s["scene_token"]].append(s)
    log_of = tables.index("log")

    out = Path(out)
    summary: dict[str, Any] = {"files": {}, "samples": {}, "boxes": Counter(), "scenes_missing": {}, "maps": {},
                               "notes": {}}
    for split, (devkit_name, names) in named.items():
        todo = sorted((sc for sc in scenes if split_of[sc["token"]] == split), key=lambda sc: sc["name"])
        jobs = []
        for sc in todo:
            log_rec = log_of.get(sc["log_token"])
            if log_rec is None:
                tables.get("log", sc["log_token"], f"scene {sc['name']}")
            frames = sorted(samples_of.get(sc["token"], []), key=lambda s: s["timestamp"])
            jobs += [(s, sc, log_rec["location"], f) for f, s in enumerate(frames)]
        it = progress(jobs, len(jobs), f"{version} {split}") if progress is not None else jobs
        data = [conv.sample(s, sc, loc, i, f) for i, (s, sc, loc, f) in enumerate(it)]
        locations = sorted({loc for _, _, loc, _ in jobs})
        map_info = {loc: conv.maps.get(loc) is not None for loc in locations}
        summary["maps"].update(map_info)
        versions = sorted({conv.maps[loc].version for loc in locations if conv.maps.get(loc) is not None})
        meta = _metainfo(version, devkit_name, max_sweeps, ", ".join(versions) if versions else None)
        path = out / f"infos_{split}.json"
        try:
            write_infos(path, {"metainfo": meta, "data_list": data})
        except OSError as e:
            raise DataError(f"cannot write the info file {path}: {e}") from e
        summary["files"][split] = str(path)
        summary["samples"][split] = len(data)
        summary["scenes_missing"][split] = len(names - present)
        for s in data:
            summary["boxes"].update(s.get("annos", {}).get("gt_names", []))
    summary["boxes"] = {c: summary["boxes"].get(c, 0) for c in CLASSES}
    summary["notes"] = dict(conv.notes)
    for note, n in conv.notes.items():
        log(f"note: {n} {note}")
    return summary


# ------------------------------------------------------------------------------------------------ mmdet3d infos
def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG file, read from its header (no decoding).

    Raises:
        DataError naming the file when it is missing or neither a PNG nor a baseline / progressive JPEG.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(26)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] == b"\xff\xd8":
                f.seek(2)
                while True:
                    marker = f.read(2)
                    if len(marker) < 2 or marker[0] != 0xFF:
                        break
                    (length,) = struct.unpack(">H", f.read(2))
                    if marker[1] in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                        h, w = struct.unpack(">xHH", f.read(5))
                        return int(w), int(h)
                    f.seek(length - 2, 1)
    except FileNotFoundError as e:
        raise DataError(f"image {path} does not exist") from e
    except (OSError, struct.error) as e:
        raise DataError(f"image {path} cannot be read: {e}") from e
    raise DataError(f"image {path}: not a PNG or JPEG file (no size in its header)")


def _float(x: Any) -> float:
    return float(x)  # the JSON dumps write NaN as the string "nan"; float() reads both


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(value, np.float64)
    except (TypeError, ValueError) as e:
        raise DataError(f"{where}: expected a {shape[0]}x{shape[1]} matrix, got {value!r:.80}") from e
    if m.shape != shape or not np.isfinite(m).all():
        raise DataError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def _join(prefix: str | None, rel: str) -> str:
    return f"{prefix.rstrip('/')}/{rel}" if prefix else rel


def convert_mmdet3d_info_json(path: str | os.PathLike, data_root: str | os.PathLike | None = None,
                              split: str = "val", prefixes: Mapping[str, str] | None = None,
                              image_sizes: Mapping[str, tuple[int, int]] | None = None) -> dict:
    """Our info dict (not yet written) from an mmdetection3d v1.1 nuScenes info file's JSON dump.

    mmdet3d's ``bbox_3d`` is ``(x, y, z, l, w, h, yaw)`` in the raw LIDAR_TOP
    frame with the geometric centre and yaw counter-clockwise from +x; it is
    rotated into our frame (:func:`sensor_frame_rotation` of ``lidar2ego``):
    centre ``R c``, yaw ``+ angle(R)``, velocity ``R v``, ``lidar2ego @ R^T``,
    ``cam2lidar = R @ inv(lidar2cam)`` and sweeps ``R @ inv(lidar2sensor)``.
    Instances labelled -1 (ignored classes) are left out. Attributes come from
    the ``cam_instances`` whose 3D box (camera frame) coincides with the
    instance (within 1 cm), ``""`` where no camera sees it. The info has no
    scene or instance tokens: ``scene_token`` is the file's stem, ``frame_idx``
    the position in ``data_list`` and ``instance_ids`` ``<sample token>_<k>``.

    Args:
        path: the ``.pkl.json`` file (a JSON dump of the pickle; the pickle itself is never read).
        data_root: the folder the paths are relative to (default: the file's folder); image sizes are read
            from the image headers there.
        split: ``metainfo.split`` of the result.
        prefixes: folder prefixes as mmdet3d's ``data_prefix``: keys ``pts``, ``sweeps`` and camera names
            (default: the paths as written, as in mmdet3d's demo folder).
        image_sizes: camera name -> ``(width, height)`` instead of reading the image headers.
    Returns:
        ``{"metainfo", "data_list"}`` ready for :func:`~nsmae.datasets.infos.write_infos`.
    """
    path = Path(path)
    root = Path(data_root) if data_root is not None else path.parent
    prefixes = dict(prefixes or {})
    try:
        src = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as e:
        raise DataError(f"mmdet3d info {path} does not exist") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"mmdet3d info {path} is not valid JSON: {e}") from e
    if not isinstance(src, dict) or "data_list" not in src or "categories" not in src.get("metainfo", {}):
        raise DataError(f"mmdet3d info {path}: expected mmdet3d v1.1 infos ({{metainfo: {{categories, ...}}, "
                        f"data_list: [...]}}), got keys {sorted(src) if isinstance(src, dict) else type(src).__name__}")
    label_name = {int(v): k for k, v in src["metainfo"]["categories"].items()}
    unknown = sorted(set(label_name.values()) - set(CLASSES))
    if unknown:
        raise DataError(f"mmdet3d info {path}: categories {unknown} are not nuScenes detection classes {list(CLASSES)}")
    data, nf = [], None
    for j, s in enumerate(src["data_list"]):
        where = f"mmdet3d info {path}: data_list[{j}]"
        try:
            lp = s["lidar_points"]
            top2ego = _matrix(lp["lidar2ego"], (4, 4), f"{where}.lidar_points.lidar2ego")
            fix = sensor_frame_rotation(top2ego)
            r, turn = fix[:3, :3], math.atan2(fix[1, 0], fix[0, 0])
            nf_j = int(lp.get("num_pts_feats") or 5)
            nf = nf_j if nf is None else nf
            if nf_j != nf:
                raise DataError(f"{where}.lidar_points.num_pts_feats is {nf_j}, the first sample's {nf}")
            cams = {}
            for name in NUSCENES_CAMERAS:
                c = s["images"][name]
                rel = check_relative_path(_join(prefixes.get(name), c["img_path"]), path, f"{where}.images.{name}")
                if image_sizes is not None and name in image_sizes:
                    w, h = image_sizes[name]
                else:
                    w, h = image_size(resolve_path(root, rel, path, f"{where}.images.{name}.img_path"))
                lidar2cam = _matrix(c["lidar2cam"], (4, 4), f"{where}.images.{name}.lidar2cam")
                cams[name] = {"path": rel, "width": int(w), "height": int(h),
                              "cam_intrinsic": _m(_matrix(c["cam2img"], (3, 3), f"{where}.images.{name}.cam2img")),
                              "cam2lidar": _m(fix @ np.linalg.inv(lidar2cam)),
                              "cam2ego": _m(_matrix(c["cam2ego"], (4, 4), f"{where}.images.{name}.cam2ego")),
                              "timestamp": _float(c["timestamp"])}
            sweeps = []
            for k, sw in enumerate(s.get("lidar_sweeps") or []):
                swp = sw["lidar_points"]
                l2s = swp.get("lidar2sensor", swp.get("lidar2cam"))  # early v1.1 dumps named it lidar2cam
                l2s = _matrix(l2s, (4, 4), f"{where}.lidar_sweeps[{k}].lidar_points.lidar2sensor")
                sweeps.append({"path": check_relative_path(_join(prefixes.get("sweeps"), swp["lidar_path"]), path,
                                                           f"{where}.lidar_sweeps[{k}]"),
                               "timestamp": _float(sw["timestamp"]), "sensor2lidar": _m(fix @ np.linalg.inv(l2s))})
            inst = [i for i in s.get("instances", []) if int(i["bbox_label_3d"]) >= 0]
            m = len(inst)
            b = np.array([[_float(x) for x in i["bbox_3d"]] for i in inst], np.float64).reshape(m, 7)
            vel = np.array([[_float(x) for x in i.get("velocity", [np.nan, np.nan])] for i in inst],
                           np.float64).reshape(m, 2)
            attrs = _mmdet3d_attributes(s, b, [int(i["bbox_label_3d"]) for i in inst])
            boxes = np.concatenate([b[:, :3] @ r.T, b[:, 3:6], wrap_angle(b[:, 6:7] + turn)], axis=1)
            annos = {"gt_boxes": boxes, "gt_velocity": vel @ r[:2, :2].T,  # NaN (unknown) stays NaN -> null
                     "gt_names": [label_name[int(i["bbox_label_3d"])] for i in inst], "gt_attrs": attrs,
                     "num_lidar_pts": [int(i.get("num_lidar_pts", 0)) for i in inst],
                     "instance_ids": [f"{s['token']}_{k}" for k in range(m)]}
            lidar_rel = check_relative_path(_join(prefixes.get("pts"), lp["lidar_path"]), path,
                                            f"{where}.lidar_points.lidar_path")
            data.append({
                "sample_idx": j, "token": s["token"], "scene_token": s.get("scene_token") or path.name.split(".")[0],
                "frame_idx": j, "timestamp": _float(s["timestamp"]),
                "ego2global": _m(_matrix(s["ego2global"], (4, 4), f"{where}.ego2global")),
                "lidar": {"path": lidar_rel, "num_features": nf_j, "lidar2ego": _m(top2ego @ fix.T),
                          "sensor2lidar": _m(fix)},
                "sweeps": sweeps, "cameras": cams, "annos": annos,
            })
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, DataError):
                raise
            raise DataError(f"{where}: not an mmdet3d v1.1 nuScenes sample (missing or malformed {e})") from e
    nf = nf or 5
    meta = _metainfo(str(src["metainfo"].get("version", "unknown")), split, max(len(s["sweeps"]) for s in data)
                     if data else 0, None)
    meta["point_features"] = list(_POINT_FEATURES[:nf]) if nf <= 5 else list(_POINT_FEATURES) + [
        f"f{i}" for i in range(5, nf)]
    meta["source"] = f"mmdetection3d v1.1 info {path.name}"
    return json_safe({"metainfo": meta, "data_list": data})


def _mmdet3d_attributes(s: dict, boxes: np.ndarray, labels: list[int]) -> list[str]:
    """Attribute names of the instances from the camera instances whose 3D centre coincides (1 cm)."""
    attrs = [""] * len(boxes)
    centres = boxes[:, :3]
    for name, cam_insts in (s.get("cam_instances") or {}).items():
        if name not in s["images"] or not cam_insts:
            continue
        l2c = np.asarray(s["images"][name]["lidar2cam"], np.float64)
        in_cam = centres @ l2c[:3, :3].T + l2c[:3, 3]  # (M, 3) instance centres in this camera
        if not len(in_cam):
            break
        cc = np.array([[_float(x) for x in ci["bbox_3d"][:3]] for ci in cam_insts], np.float64).reshape(-1, 3)
        d = np.linalg.norm(cc[:, None, :] - in_cam[None, :, :], axis=2)  # (C, M)
        best = d.argmin(axis=1)
        for ci, k, dist in zip(cam_insts, best.tolist(), d[np.arange(len(cc)), best].tolist()):
            a = int(ci.get("attr_label", len(MMDET3D_ATTRIBUTES)))
            if dist < 0.01 and labels[k] == int(ci["bbox_label_3d"]) and 0 <= a < len(MMDET3D_ATTRIBUTES):
                attrs[k] = MMDET3D_ATTRIBUTES[a]
    return attrs
