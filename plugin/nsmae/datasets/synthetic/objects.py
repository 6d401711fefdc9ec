"""Labelled objects of the synthetic world: the ten nuScenes classes, placed consistently with the map.

Objects move at constant velocity along their heading, ``p(t) = p0 + v t``, so
every frame of a scene (and every lidar sweep between keyframes) is a pure
function of time and instance ids are stable. Objects belong to *tracks* that
make traffic plausible and collision-free:

- family-0 roads (the ego's; green lights): each lane is a platoon of vehicles
  sharing the lane's speed (the ego's lane moves with the ego), so their gaps
  never change; trucks may tow trailers;
- family-1 roads (red): queues of stopped vehicles behind every stop line, and
  moving platoons only where they stay clear of the crossings for the whole scene;
- shoulders: parked vehicles and cycles (parking lanes), work zones of cones,
  barriers and a construction vehicle, and cyclists (bike lanes);
- sidewalks: walking lanes of pedestrians (walkers of family-1 sidewalks wait at
  the kerb instead of walking into a green road), standing pedestrians;
- car parks: parked cars in the bays.

Every candidate's footprint swept over the scene's time span is tested against
every other track's (separating-axis test with a clearance); an object that
conflicts with an object of higher priority is dropped. No two boxes overlap in
any frame. The speeds, spacings, clearances and probabilities of these rules are
the fields of :class:`ActorTuning`; the densities are :class:`ActorConfig`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from nsmae.datasets.synthetic.geometry import Solids, rects_overlap
from nsmae.datasets.synthetic.textures import KIND_INDEX
from nsmae.datasets.synthetic.tuning import ActorConfig, ActorTuning
from nsmae.datasets.synthetic.world import _AISLE, _BAY_DEPTH, _ZONE_MARGIN, CarPark, EgoRoute, Road, World, _road_sides
from nsmae.structures import ATTRIBUTES, CLASSES, wrap_angle

__all__ = ["Actors", "ActorConfig", "ActorTuning", "MEAN_SIZES", "EGO_SIZE", "ATTRIBUTE_NAMES", "generate_actors"]

#: nuScenes mean box sizes ``(dx, dy, dz)`` (length along the heading, width, height) and the spread
#: (log-normal sigma) of the per-instance variation.
MEAN_SIZES = {
    "car": ((4.62, 1.95, 1.73), 0.07),
    "truck": ((6.93, 2.51, 2.84), 0.14),
    "construction_vehicle": ((6.37, 2.85, 3.19), 0.12),
    "bus": ((11.1, 2.94, 3.47), 0.07),
    "trailer": ((12.29, 2.90, 3.87), 0.1),
    "barrier": ((0.50, 2.53, 0.98), 0.08),
    "motorcycle": ((2.11, 0.77, 1.47), 0.06),
    "bicycle": ((1.70, 0.60, 1.28), 0.05),
    "pedestrian": ((0.73, 0.67, 1.77), 0.06),
    "traffic_cone": ((0.41, 0.41, 1.07), 0.1),
}
#: The ego vehicle's footprint (kept free of objects; it is not rendered).
EGO_SIZE = (4.5, 1.85, 1.6)
#: Attribute index -> name; index 0 is "" (barriers and cones).
ATTRIBUTE_NAMES = ("",) + tuple(ATTRIBUTES)
_A = {name: i for i, name in enumerate(ATTRIBUTE_NAMES)}
_C = {name: i for i, name in enumerate(CLASSES)}

#: The boxes each object is built of: (texture kind, x0, x1, y0, y1, z0, z1) as fractions of the object's
#: box (x and y in [-0.5, 0.5] from its centre, z in [0, 1] from its bottom). Keys: class name, or class
#: name and style (car body styles, cycles with / without rider).
PARTS = {
    # Cars: the cabin sits well behind the middle (a long bonnet ahead of the windscreen, a short boot behind the
    # rear window), so front and back differ in shape for the lidar as well as in lights for the cameras: a
    # detector can tell a car's heading from one sweep (docs/dataset_format.md, "Front and back").
    "car/0": (("car_body", -0.5, 0.5, -0.5, 0.5, 0.0, 0.56), ("car_cabin", -0.4, 0.1, -0.45, 0.45, 0.56, 1.0)),
    "car/1": (("car_body", -0.5, 0.5, -0.5, 0.5, 0.0, 0.55), ("car_cabin", -0.47, 0.06, -0.45, 0.45, 0.55, 1.0)),
    "car/2": (("car_body", -0.5, 0.5, -0.5, 0.5, 0.0, 0.52), ("car_cabin", -0.48, 0.2, -0.47, 0.47, 0.52, 1.0)),
    "truck": (("truck_cab", 0.25, 0.5, -0.49, 0.49, 0.0, 0.8), ("truck_cargo", -0.5, 0.23, -0.5, 0.5, 0.0, 1.0)),
    "construction_vehicle": (("cv_body", -0.5, 0.5, -0.5, 0.5, 0.0, 0.45),
                             ("cv_cab", -0.35, 0.1, -0.5, 0.05, 0.45, 1.0),
                             ("cv_boom", 0.1, 0.5, -0.08, 0.08, 0.45, 0.85)),
    # Buses: a roof unit over the rear half; trailers: a low tow bar ahead of the box.
    "bus": (("bus", -0.5, 0.5, -0.5, 0.5, 0.0, 0.93), ("roof_unit", -0.45, 0.05, -0.35, 0.35, 0.93, 1.0)),
    "trailer": (("trailer", -0.5, 0.42, -0.5, 0.5, 0.0, 1.0), ("tow_bar", 0.42, 0.5, -0.12, 0.12, 0.08, 0.16)),
    "barrier": (("barrier", -0.5, 0.5, -0.5, 0.5, 0.0, 1.0),),
    "motorcycle/0": (("cycle_frame", -0.5, 0.5, -0.22, 0.22, 0.0, 0.75),
                     ("handlebar", 0.2, 0.35, -0.5, 0.5, 0.75, 1.0)),
    "motorcycle/1": (("cycle_frame", -0.5, 0.5, -0.22, 0.22, 0.0, 0.5), ("rider", -0.3, 0.12, -0.4, 0.4, 0.5, 0.86),
                     ("head", -0.2, 0.02, -0.15, 0.15, 0.86, 1.0)),
    "bicycle/0": (("cycle_frame", -0.5, 0.5, -0.1, 0.1, 0.0, 0.82), ("handlebar", 0.22, 0.36, -0.5, 0.5, 0.82, 1.0)),
    "bicycle/1": (("cycle_frame", -0.5, 0.5, -0.1, 0.1, 0.0, 0.5), ("rider", -0.25, 0.12, -0.4, 0.4, 0.5, 0.87),
                  ("head", -0.16, 0.04, -0.17, 0.17, 0.87, 1.0)),
    "pedestrian": (("ped_legs", -0.28, 0.28, -0.24, 0.24, 0.0, 0.5), ("ped_torso", -0.24, 0.24, -0.5, 0.5, 0.5, 0.86),
                   ("head", -0.17, 0.17, -0.17, 0.17, 0.86, 1.0)),
    "traffic_cone": (("cone_base", -0.5, 0.5, -0.5, 0.5, 0.0, 0.06), ("cone_body", -0.3, 0.3, -0.3, 0.3, 0.06, 1.0)),
}
_GROUP_KEYS = tuple(PARTS)


def _part_group(labels: np.ndarray, variants: np.ndarray) -> np.ndarray:
    """(M,) index into ``PARTS`` of each object's part template (car styles and rider variants)."""
    base = np.array([next(i for i, k in enumerate(_GROUP_KEYS) if k.split("/")[0] == c) for c in CLASSES])
    group = base[labels]
    group = group + np.where(labels == _C["car"], variants % 3, 0)
    cyc = (labels == _C["motorcycle"]) | (labels == _C["bicycle"])
    return group + np.where(cyc, (variants > 0).astype(np.int64), 0)


_CAR_COLOURS = np.array([
    [0.80, 0.80, 0.80], [0.04, 0.04, 0.045], [0.50, 0.52, 0.55], [0.20, 0.20, 0.22], [0.55, 0.05, 0.04],
    [0.06, 0.15, 0.45], [0.10, 0.28, 0.12], [0.60, 0.50, 0.35], [0.75, 0.60, 0.10], [0.35, 0.10, 0.30],
], np.float32)
_CAR_P = np.array([0.24, 0.2, 0.18, 0.12, 0.07, 0.08, 0.03, 0.03, 0.03, 0.02])
_BUS_COLOURS = np.array([[0.7, 0.1, 0.08], [0.1, 0.3, 0.6], [0.8, 0.8, 0.75], [0.2, 0.5, 0.2]], np.float32)
_PANTS = np.array([[0.05, 0.07, 0.15], [0.03, 0.03, 0.03], [0.45, 0.38, 0.25], [0.3, 0.3, 0.32],
                   [0.15, 0.2, 0.4]], np.float32)


@dataclass
class Actors:
    """M labelled objects moving at constant velocity (global frame; ``p(t) = p0 + velocity * t``).

    Attributes:
        labels: (M,) int class index (``nsmae.structures.CLASSES``).
        sizes: (M, 3) ``(dx, dy, dz)``; the box stands on the ground (centre z = dz / 2).
        p0: (M, 2) BEV centre at t = 0; ``yaws``: (M,) headings; ``velocity``: (M, 2) m/s.
        attrs: (M,) int index into :data:`ATTRIBUTE_NAMES`.
        variants, colours, colours2, seeds: appearance (see :class:`~.geometry.Solids`).
    """

    labels: np.ndarray
    sizes: np.ndarray
    p0: np.ndarray
    yaws: np.ndarray
    velocity: np.ndarray
    attrs: np.ndarray
    variants: np.ndarray
    colours: np.ndarray
    colours2: np.ndarray
    seeds: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    @classmethod
    def make(cls, labels, sizes, p0, yaws, velocity=(0.0, 0.0), attrs=0, variants=0, colours=(0.5, 0.5, 0.5),
             colours2=None, seeds=None) -> Actors:
        """Build from broadcastable arrays (hand-built test scenes)."""
        labels = np.atleast_1d(np.asarray(labels, np.int64))
        M = len(labels)
        colours = np.broadcast_to(np.asarray(colours, np.float32), (M, 3))
        return cls(labels, np.broadcast_to(np.asarray(sizes, np.float64), (M, 3)).copy(),
                   np.broadcast_to(np.asarray(p0, np.float64), (M, 2)).copy(),
                   np.broadcast_to(np.asarray(yaws, np.float64), (M,)).copy(),
                   np.broadcast_to(np.asarray(velocity, np.float64), (M, 2)).copy(),
                   np.broadcast_to(np.asarray(attrs), (M,)).copy(), np.broadcast_to(np.asarray(variants), (M,)).copy(),
                   colours.copy(), (colours if colours2 is None else np.broadcast_to(np.asarray(colours2, np.float32),
                                                                                     (M, 3))).copy(),
                   np.arange(M) if seeds is None else np.broadcast_to(np.asarray(seeds), (M,)).copy())

    def take(self, index) -> Actors:
        return Actors(*[getattr(self, f.name)[index] for f in fields(Actors)])

    def centres_at(self, t: float) -> np.ndarray:
        """(M, 3) geometric box centres at time ``t`` (global frame)."""
        xy = self.p0 + self.velocity * t
        return np.concatenate([xy, self.sizes[:, 2:3] / 2], axis=1)

    def boxes_at(self, t: float) -> np.ndarray:
        """(M, 7) boxes ``(x, y, z, dx, dy, dz, yaw)`` at time ``t`` (global frame)."""
        return np.concatenate([self.centres_at(t), self.sizes, self.yaws[:, None]], axis=1)

    def solids_at(self, t: float) -> Solids:
        """The boxes the sensors see at time ``t``: every object built of the parts of :data:`PARTS`.

        Each part lies inside its object's box; ``owners`` maps a part back to its object.
        """
        centres = self.centres_at(t)
        parts = []
        group = _part_group(self.labels, self.variants)
        for key in np.unique(group):
            idx = np.flatnonzero(group == key)
            template = PARTS[_GROUP_KEYS[key]]
            for kind, x0, x1, y0, y1, z0, z1 in template:
                lo = np.array([x0, y0, z0 - 0.5])
                hi = np.array([x1, y1, z1 - 0.5])
                size = self.sizes[idx] * (hi - lo)
                off = self.sizes[idx] * (hi + lo) / 2  # part centre in the object's frame
                c, s = np.cos(self.yaws[idx]), np.sin(self.yaws[idx])
                ctr = centres[idx] + np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1],
                                               off[:, 2]], -1)
                parts.append(Solids(ctr, size, self.yaws[idx], np.full(len(idx), KIND_INDEX[kind]),
                                    self.variants[idx], self.colours[idx], self.colours2[idx], self.seeds[idx], idx))
        return Solids.concat(parts)


#: Conflict priorities of the track types (lower wins when two swept footprints overlap).
_P_EGO, _P_GREEN, _P_QUEUE, _P_RED, _P_PARKED, _P_WORK, _P_BIKE, _P_WALK, _P_STAND, _P_KERB = range(10)


class _Pool:
    """Candidate objects accumulated as arrays (one append per group, no per-object loop)."""

    def __init__(self):
        self.cols = {k: [] for k in ("label", "size", "p0", "yaw", "vel", "attr", "variant", "track", "prio")}
        self.next_track = 1

    def track(self, n: int = 1) -> np.ndarray:
        ids = np.arange(self.next_track, self.next_track + n)
        self.next_track += n
        return ids

    def add(self, label, size, p0, yaw, vel, attr, variant, track, prio):
        n = len(label)
        if n == 0:
            return
        self.cols["label"].append(np.asarray(label, np.int64))
        self.cols["size"].append(np.asarray(size, np.float64).reshape(n, 3))
        self.cols["p0"].append(np.asarray(p0, np.float64).reshape(n, 2))
        self.cols["yaw"].append(np.broadcast_to(np.asarray(yaw, np.float64), (n,)))
        self.cols["vel"].append(np.broadcast_to(np.asarray(vel, np.float64), (n, 2)))
        self.cols["attr"].append(np.broadcast_to(np.asarray(attr, np.int64), (n,)))
        self.cols["variant"].append(np.broadcast_to(np.asarray(variant, np.int64), (n,)))
        self.cols["track"].append(np.broadcast_to(np.asarray(track, np.int64), (n,)))
        self.cols["prio"].append(np.broadcast_to(np.asarray(prio, np.int64), (n,)))

    def arrays(self):
        if not self.cols["label"]:
            return None
        return {k: np.concatenate(v) for k, v in self.cols.items()}


def _sizes(rng, labels: np.ndarray) -> np.ndarray:
    """(M, 3) per-instance sizes around the class means (shared scale and per-dimension jitter)."""
    names = [CLASSES[i] for i in labels]
    mean = np.array([MEAN_SIZES[n][0] for n in names]).reshape(-1, 3)
    sigma = np.array([MEAN_SIZES[n][1] for n in names])
    common = np.exp(rng.normal(0, 1, len(labels)) * sigma)
    per = np.exp(rng.normal(0, 1, (len(labels), 3)) * sigma[:, None] * 0.5)
    return mean * np.clip(common[:, None] * per, 0.72, 1.35)


def _chain(rng, start: float, end: float, direction: int, lengths: np.ndarray, gap_min: float, gap_mean: float):
    """Centres along a line: bumper-to-bumper chain of units from ``start`` towards ``end``.

    Returns (n,) centre positions and the index of each unit used (units that fit before ``end``).
    """
    gaps = gap_min + rng.exponential(gap_mean, len(lengths))
    far = np.cumsum(gaps + lengths)
    centre = start + direction * (far - lengths / 2)
    keep = np.nonzero(far <= abs(end - start))[0]
    return centre[keep], keep


def _draw_mix(rng, mix, n):
    names = [m[0] for m in mix]
    p = np.array([m[1] for m in mix])
    return np.asarray(names)[rng.choice(len(names), size=n, p=p / p.sum())]


def _units(rng, kinds, lane_width: float):
    """Expand unit kinds into boxes: a towing truck is a truck followed by a trailer 0.4 m behind.

    Returns (labels (K,), sizes (K, 3), unit index (K,), offset of the box centre behind the unit's
    centre (K,)) and the unit lengths (n,).
    """
    n = len(kinds)
    tow = kinds == "tow"
    base = np.where(tow, "truck", kinds)
    labels = np.array([_C[k] for k in base], np.int64)
    sizes = _sizes(rng, labels)
    trailer = _sizes(rng, np.full(n, _C["trailer"]))
    width_cap = lane_width - 0.55
    sizes[:, 1] = np.minimum(sizes[:, 1], width_cap)
    trailer[:, 1] = np.minimum(trailer[:, 1], width_cap)
    unit_len = sizes[:, 0] + np.where(tow, 0.4 + trailer[:, 0], 0.0)
    # Front box: offset from the unit centre (towards the back is positive).
    off_front = -(unit_len / 2 - sizes[:, 0] / 2)
    off_trailer = unit_len / 2 - trailer[:, 0] / 2
    t_idx = np.nonzero(tow)[0]
    labels_all = np.concatenate([labels, np.full(len(t_idx), _C["trailer"])])
    sizes_all = np.concatenate([sizes, trailer[t_idx]])
    unit_all = np.concatenate([np.arange(n), t_idx])
    off_all = np.concatenate([off_front, off_trailer[t_idx]])
    return labels_all, sizes_all, unit_all, off_all, unit_len


def _cycle_variants(labels, moving):
    """Rider variant (1 = with rider) for cycles; moving cycles always carry a rider."""
    return np.where(np.isin(labels, [_C["bicycle"], _C["motorcycle"]]) & moving, 1, 0)


def _attr(labels, state: str) -> np.ndarray:
    """Attribute per label for a state in {"moving", "stopped", "parked", "standing"}."""
    out = np.zeros(len(labels), np.int64)
    veh = np.isin(labels, [_C[c] for c in ("car", "truck", "construction_vehicle", "bus", "trailer")])
    cyc = np.isin(labels, [_C["bicycle"], _C["motorcycle"]])
    ped = labels == _C["pedestrian"]
    out[veh] = _A[{"moving": "vehicle.moving", "stopped": "vehicle.stopped"}.get(state, "vehicle.parked")]
    out[cyc] = _A["cycle.with_rider" if state in ("moving", "stopped") else "cycle.without_rider"]
    out[ped] = _A["pedestrian.moving" if state == "moving" else "pedestrian.standing"]
    return out


def _zones(world: World, road_index: int, u: float, family: int, lo_pad: float, hi_pad: float):
    """(K, 2) ``s`` intervals of the line ``u`` of a road inside other-family roads (``family``)'s strips."""
    r = world.roads[road_index]
    out = []
    for b in world.roads:
        if b.family != family or b is r:
            continue
        iv = r.crossing_interval(b, u, b.outer_right - lo_pad, b.outer_left + hi_pad)
        if iv is not None:
            out.append(iv)
    return np.array(out).reshape(-1, 2)


def _in_zones(s_lo, s_hi, zones) -> np.ndarray:
    """(n,) whether the intervals [s_lo, s_hi] meet any of the (K, 2) zones."""
    if len(zones) == 0:
        return np.zeros(np.shape(s_lo), bool)
    return ((np.asarray(s_lo)[:, None] <= zones[None, :, 1]) & (np.asarray(s_hi)[:, None] >= zones[None, :, 0])).any(1)


@dataclass
class _Scene:
    """What every placement step of :func:`generate_actors` shares."""

    rng: np.random.Generator
    world: World
    route: EgoRoute
    config: ActorConfig
    tuning: ActorTuning
    pool: _Pool
    t0: float
    t1: float
    ego_track: int

    @property
    def span(self) -> float:
        return self.t1 - self.t0


@dataclass
class _Side:
    """One side of one road, sampled over ``[s_lo, s_hi]``; its lanes travel along ``tau`` (+1: towards +s)."""

    index: int
    road: Road
    side: int
    s_lo: float
    s_hi: float

    @property
    def tau(self) -> int:
        return -self.side  # lanes right of the centre line (side -1) travel towards +s

    @property
    def heading(self) -> float:
        return self.road.angle if self.tau > 0 else self.road.angle + math.pi

    @property
    def dvec(self) -> np.ndarray:
        return self.road.direction * self.tau

    def pick(self, left, right):
        return left if self.side > 0 else right


def generate_actors(rng, world: World, route: EgoRoute, t_range, centre, config: ActorConfig | None = None,
                    tuning: ActorTuning | None = None):
    """Sample the labelled objects of a scene.

    Args:
        rng: the scene's random generator.
        world, route: from :func:`~.world.generate_world`.
        t_range: ``(t0, t1)`` first and last time the scene is rendered at (seconds).
        centre: the ego's position at mid-scene (objects are sampled around it).
        config: densities (default :class:`ActorConfig`'s).
        tuning: speeds, spacings, clearances and probabilities (default :class:`ActorTuning`'s).

    Returns:
        :class:`Actors` (positions at t = 0), collision-free over ``t_range`` and clear of the ego.
    """
    config = ActorConfig() if config is None else config
    tuning = ActorTuning() if tuning is None else tuning
    t0, t1 = (float(v) for v in t_range)
    radius = config.radius + route.speed * (t1 - t0) / 2
    pool = _Pool()
    sc = _Scene(rng, world, route, config, tuning, pool, t0, t1, pool.track()[0])
    # The ego: highest priority, part of its lane's platoon.
    ego_road = world.roads[route.road]
    ego_xy = route.pose(world, 0.0)[0, :2]
    pool.add([-1], [EGO_SIZE], ego_xy, ego_road.angle, ego_road.direction * route.speed, 0, 0, sc.ego_track, _P_EGO)
    for i, side, s_lo, s_hi in _road_sides(world, centre, radius):
        sd = _Side(i, world.roads[i], side, s_lo, s_hi)
        for k in range(sd.road.lanes):
            u = sd.road.lane_centre(k, side)
            if sd.road.family == 0:
                _green_lane(sc, sd, u, is_ego_lane=i == route.road and side == -1 and k == route.lane)
            else:
                _red_lane(sc, sd, u)
        _shoulder(sc, sd)
        _sidewalk(sc, sd)
    for lot in world.carparks:
        if np.hypot(*(np.asarray(lot.centre) - centre)) <= radius + tuning.carpark_reach:
            _carpark(sc, lot)
    return _resolve(rng, pool, t0, t1, config.clearance)


def _green_lane(sc: _Scene, sd: _Side, u: float, is_ego_lane: bool):
    """A family-0 lane: one platoon at the lane's speed (the ego's lane: the ego's platoon, at its speed)."""
    rng, T, r, tau = sc.rng, sc.tuning, sd.road, sd.tau
    speed = sc.route.speed if is_ego_lane else float(rng.uniform(*T.green_speed))
    pad = speed * sc.span
    lo, hi = sd.s_lo - pad, sd.s_hi + pad
    n = int((hi - lo) / T.green_draw_spacing) + 2
    kinds = _draw_mix(rng, T.lane_mix, n)
    labels, sizes, unit, off, unit_len = _units(rng, kinds, r.lane_width)
    gap_mean = (T.green_gap + T.gap_per_speed * speed) / max(sc.config.traffic, T.density_floor)
    centres = np.full(n, np.nan)
    if is_ego_lane:
        s_e = sc.route.s0
        fwd, kf = _chain(rng, s_e + EGO_SIZE[0] / 2 + T.ego_gap, hi, 1, unit_len, T.platoon_gap_min, gap_mean)
        rest = np.setdiff1d(np.arange(n), kf)
        bwd, kb = _chain(rng, s_e - EGO_SIZE[0] / 2 - T.ego_gap, lo, -1, unit_len[rest], T.platoon_gap_min,
                         gap_mean)
        centres[kf] = fwd
        centres[rest[kb]] = bwd
        track = sc.ego_track
    else:
        start = lo if tau > 0 else hi
        c_, kk = _chain(rng, start + tau * float(rng.uniform(0, gap_mean)), hi if tau > 0 else lo, tau,
                        unit_len, T.platoon_gap_min, gap_mean)
        centres[kk] = c_
        track = sc.pool.track()[0]
    s_box = centres[unit] - tau * off  # offsets point backwards along the travel direction
    ok = np.isfinite(s_box)
    lab = labels[ok]
    sc.pool.add(lab, sizes[ok], r.point(s_box[ok], np.full(ok.sum(), u)), sd.heading, sd.dvec * speed,
                _attr(lab, "moving" if speed > T.moving_speed else "stopped"),
                _cycle_variants(lab, np.ones(len(lab), bool)), track, _P_GREEN)


def _red_lane(sc: _Scene, sd: _Side, u: float):
    """A family-1 lane: queues behind its stop lines, and a platoon that stays clear of every crossing."""
    rng, T, r, tau = sc.rng, sc.tuning, sd.road, sd.tau
    s_lo, s_hi = sd.s_lo, sd.s_hi
    zones = _zones(sc.world, sd.index, u, 0, _ZONE_MARGIN + T.queue_zone_pad, _ZONE_MARGIN + T.queue_zone_pad)
    # Queues behind the stop lines of this lane (its travel direction approaches each zone).
    stop_fronts = zones[:, 0] if tau > 0 else zones[:, 1]
    for z, s_stop in enumerate(stop_fronts):
        q = int(min(rng.poisson(T.queue_rate * sc.config.traffic), T.queue_max))
        if q == 0 or not (s_lo - T.queue_reach < s_stop < s_hi + T.queue_reach):
            continue
        kinds = _draw_mix(rng, T.queue_mix, q)
        labels, sizes, unit, off, unit_len = _units(rng, kinds, r.lane_width)
        c_, kk = _chain(rng, s_stop - tau * T.queue_stop_gap, s_stop - tau * T.queue_length, -tau, unit_len,
                        T.queue_gap_min, T.queue_gap_mean)
        centres = np.full(q, np.nan)
        centres[kk] = c_
        s_box = centres[unit] - tau * off
        ok = np.isfinite(s_box) & ~_in_zones(s_box - T.queue_clear, s_box + T.queue_clear, np.delete(zones, z, 0))
        lab = labels[ok]
        sc.pool.add(lab, sizes[ok], r.point(s_box[ok], np.full(ok.sum(), u)), sd.heading, (0.0, 0.0),
                    _attr(lab, "stopped"), _cycle_variants(lab, np.ones(ok.sum(), bool)), sc.pool.track()[0],
                    _P_QUEUE)
    # A moving platoon: only the units whose whole swept stretch stays out of the crossings.
    speed = float(rng.uniform(*T.red_speed))
    pad = speed * sc.span
    n = int((s_hi - s_lo + 2 * pad) / T.red_draw_spacing) + 2
    kinds = _draw_mix(rng, T.lane_mix, n)
    labels, sizes, unit, off, unit_len = _units(rng, kinds, r.lane_width)
    gap_mean = (T.red_gap + T.gap_per_speed * speed) / max(sc.config.traffic, T.density_floor)
    start = (s_lo - pad) if tau > 0 else (s_hi + pad)
    c_, kk = _chain(rng, start, (s_hi + pad) if tau > 0 else (s_lo - pad), tau, unit_len, T.platoon_gap_min,
                    gap_mean)
    centres = np.full(n, np.nan)
    centres[kk] = c_
    s_box = centres[unit] - tau * off
    ok = np.isfinite(s_box)
    s_box = np.where(ok, s_box, 0.0)
    half = sizes[:, 0] / 2
    a = s_box + tau * speed * sc.t0
    b = s_box + tau * speed * sc.t1
    ok &= ~_in_zones(np.minimum(a, b) - half, np.maximum(a, b) + half, zones)
    lab = labels[ok]
    sc.pool.add(lab, sizes[ok], r.point(s_box[ok], np.full(ok.sum(), u)), sd.heading, sd.dvec * speed,
                _attr(lab, "moving"), _cycle_variants(lab, np.ones(ok.sum(), bool)), sc.pool.track()[0], _P_RED)


def _shoulder(sc: _Scene, sd: _Side):
    """The shoulder of a road side: a parking lane (maybe with a work zone), a bike lane, or nothing."""
    r, T = sd.road, sc.tuning
    kind = sd.pick(r.shoulder_left_kind, r.shoulder_right_kind)
    width = sd.pick(r.shoulder_left, r.shoulder_right)
    u_sh = sd.side * (r.lanes_half + width / 2)
    pad = _ZONE_MARGIN + T.shoulder_zone_pad
    zones = _zones(sc.world, sd.index, u_sh, 1 - r.family, pad, pad)
    if kind == "parking":
        _parking_lane(sc, sd, width, u_sh, zones)
    elif kind == "bike":
        _bike_lane(sc, sd, u_sh, zones)


def _parking_lane(sc: _Scene, sd: _Side, width: float, u_sh: float, zones: np.ndarray):
    """Parked vehicles and cycles along the shoulder, clear of the crossings (and of a work zone)."""
    rng, T, r = sc.rng, sc.tuning, sd.road
    n = int((sd.s_hi - sd.s_lo) / T.park_draw_spacing) + 2
    kinds = _draw_mix(rng, T.park_mix, n)
    labels = np.array([_C[k] for k in kinds], np.int64)
    sizes = _sizes(rng, labels)
    sizes[:, 1] = np.minimum(sizes[:, 1], width + T.park_width_slack)
    c_, kk = _chain(rng, sd.s_lo, sd.s_hi, 1, sizes[:, 0], T.park_gap_min, T.park_gap_mean)
    lab, sz = labels[kk], sizes[kk]
    ok = (rng.random(len(kk)) < sc.config.parking) & ~_in_zones(c_ - sz[:, 0] / 2, c_ + sz[:, 0] / 2, zones)
    if rng.random() < sc.config.work_zones:
        ok &= _work_zone(sc, sd, width, u_sh, zones, c_, sz)
    lab, sz, c_ = lab[ok], sz[ok], c_[ok]
    m = len(lab)
    yaw = sd.heading + rng.normal(0, T.park_yaw_noise, m)
    u_p = u_sh + sd.side * rng.uniform(-T.park_u_jitter, T.park_u_jitter, m) * (width - sz[:, 1]).clip(0, None)
    sc.pool.add(lab, sz, r.point(c_, u_p), yaw, (0.0, 0.0), _attr(lab, "parked"),
                _cycle_variants(lab, np.zeros(m, bool)), sc.pool.track(m), _P_PARKED)


def _work_zone(sc: _Scene, sd: _Side, width: float, u_sh: float, zones: np.ndarray, c_: np.ndarray,
               sz: np.ndarray) -> np.ndarray:
    """A work zone on a parking lane: cones along the lane edge, barriers at both ends, a machine inside.

    Returns the (n,) mask of the parked candidates (centres ``c_``, sizes ``sz``) that stay clear of it
    (all True when the drawn zone would come too close to a crossing and is left out).
    """
    rng, T, r, pool, side = sc.rng, sc.tuning, sd.road, sc.pool, sd.side
    length = float(rng.uniform(*T.work_zone_length))
    zs = float(rng.uniform(sd.s_lo + T.work_zone_clear, max(sd.s_lo + (T.work_zone_clear + 1.0),
                                                              sd.s_hi - T.work_zone_clear - length)))
    if _in_zones([zs - T.work_zone_buffer], [zs + length + T.work_zone_buffer], zones)[0]:
        return np.ones(len(c_), bool)
    clear = ((c_ + sz[:, 0] / 2 < zs - T.work_zone_park_gap)
             | (c_ - sz[:, 0] / 2 > zs + length + T.work_zone_park_gap))
    cs = np.arange(zs + T.cone_start, zs + length - T.cone_end, float(rng.uniform(*T.cone_spacing)))
    u_c = side * (r.lanes_half + T.cone_u)
    m = len(cs)
    cl = np.full(m, _C["traffic_cone"])
    pool.add(cl, _sizes(rng, cl), r.point(cs, np.full(m, u_c)), rng.uniform(-T.cone_yaw, T.cone_yaw, m),
             (0.0, 0.0), 0, 0, pool.track(m), _P_WORK)
    bl = np.full(2, _C["barrier"])
    bsz = _sizes(rng, bl)
    bsz[:, 1] = np.minimum(bsz[:, 1], width - T.barrier_width_margin)
    pool.add(bl, bsz, r.point(np.array([zs, zs + length]), np.full(2, u_sh + side * T.barrier_u)), r.angle,
             (0.0, 0.0), 0, int(rng.integers(0, T.barrier_styles)), pool.track(2), _P_WORK)
    ml = np.array([_C["construction_vehicle" if rng.random() < T.machine_cv_p else "truck"]])
    msz = _sizes(rng, ml)
    msz[:, 0] = np.minimum(msz[:, 0], length - T.machine_length_margin)
    msz[:, 1] = np.minimum(msz[:, 1], width + T.machine_width_slack)
    pool.add(ml, msz, r.point(np.array([zs + length / 2]), np.array([u_sh + side * T.machine_u])), sd.heading,
             (0.0, 0.0), _attr(ml, "parked"), 0, pool.track()[0], _P_WORK)
    return clear


def _bike_lane(sc: _Scene, sd: _Side, u_sh: float, zones: np.ndarray):
    """Cyclists riding the bike lane as one platoon (on red roads: only those that stay clear of crossings)."""
    rng, T, r, tau = sc.rng, sc.tuning, sd.road, sd.tau
    s_lo, s_hi = sd.s_lo, sd.s_hi
    speed = float(rng.uniform(*T.bike_speed))
    pad = speed * sc.span
    n = int((s_hi - s_lo + 2 * pad) / T.bike_draw_spacing) + 2
    labels = np.full(n, _C["bicycle"])
    sizes = _sizes(rng, labels)
    sizes[:, 2] = np.maximum(sizes[:, 2], T.rider_height)  # with rider
    start = (s_lo - pad) if tau > 0 else (s_hi + pad)
    c_, kk = _chain(rng, start, (s_hi + pad) if tau > 0 else (s_lo - pad), tau, sizes[:, 0], T.bike_gap_min,
                    T.bike_gap_mean / max(sc.config.pedestrians, T.density_floor))
    sz = sizes[kk]
    a, b = c_ + tau * speed * sc.t0, c_ + tau * speed * sc.t1
    ok = ~_in_zones(np.minimum(a, b) - sz[:, 0] / 2, np.maximum(a, b) + sz[:, 0] / 2, zones) | (r.family == 0)
    m = int(ok.sum())
    sc.pool.add(labels[kk][ok], sz[ok], r.point(c_[ok], np.full(m, u_sh)), sd.heading, sd.dvec * speed,
                _A["cycle.with_rider"], 1, sc.pool.track()[0], _P_BIKE)


def _sidewalk(sc: _Scene, sd: _Side):
    """Walking lanes of pedestrians, then standing pedestrians, kerb objects and parked bicycles."""
    r, T = sd.road, sc.tuning
    walk = sd.pick(r.sidewalk_left, r.sidewalk_right)
    edge = sd.pick(r.edge_left, r.edge_right)
    if walk < T.sidewalk_min_width:
        return
    kerb_zones = np.zeros((0, 2))
    if r.family == 1:
        # Walkers stop at the kerb of green roads: zones are those roads' carriageways.
        u_mid = edge + sd.side * walk / 2
        kerb_zones = np.array([iv for b in sc.world.roads if b.family == 0
                               for iv in [r.crossing_interval(b, u_mid, b.edge_right - T.kerb_inset,
                                                              b.edge_left + T.kerb_inset)] if iv is not None])
        kerb_zones = kerb_zones.reshape(-1, 2)
    for off_u in np.arange(T.walk_lane_first, walk - T.walk_lane_margin, T.walk_lane_step):
        _walk_lane(sc, sd, edge + sd.side * off_u, kerb_zones)
    _sidewalk_extras(sc, sd, walk, edge)


def _walk_lane(sc: _Scene, sd: _Side, u_w: float, kerb_zones: np.ndarray):
    """One walking lane: a platoon of walkers; on red roads those that would walk into a green road wait."""
    rng, T, r = sc.rng, sc.tuning, sd.road
    s_lo, s_hi = sd.s_lo, sd.s_hi
    direction = int(rng.choice([-1, 1]))
    speed = float(rng.uniform(*T.walk_speed))
    pad = speed * sc.span
    n = int((s_hi - s_lo + 2 * pad) / T.walk_draw_spacing) + 2
    labels = np.full(n, _C["pedestrian"])
    sizes = _sizes(rng, labels)
    child = rng.random(n) < T.child_p
    sizes[child] *= np.array(T.child_scale)
    start = (s_lo - pad) if direction > 0 else (s_hi + pad)
    c_, kk = _chain(rng, start, (s_hi + pad) if direction > 0 else (s_lo - pad), direction, sizes[:, 0],
                    T.walk_gap_min, T.walk_gap_mean / max(sc.config.pedestrians, T.density_floor))
    sz, lab = sizes[kk], labels[kk]
    a, b = c_ + direction * speed * sc.t0, c_ + direction * speed * sc.t1
    hd = r.angle if direction > 0 else r.angle + math.pi
    if r.family == 1:
        blocked = _in_zones(np.minimum(a, b) - T.kerb_wait, np.maximum(a, b) + T.kerb_wait, kerb_zones)
        inside = _in_zones(c_ - T.kerb_wait, c_ + T.kerb_wait, kerb_zones)
    else:
        blocked = inside = np.zeros(len(c_), bool)
    walking = ~blocked
    m = int(walking.sum())
    sc.pool.add(lab[walking], sz[walking], r.point(c_[walking], np.full(m, u_w)), hd,
                r.direction * direction * speed, _A["pedestrian.moving"], rng.integers(0, T.ped_styles, m),
                sc.pool.track()[0], _P_WALK)
    stand = blocked & ~inside
    m = int(stand.sum())
    sc.pool.add(lab[stand], sz[stand], r.point(c_[stand], np.full(m, u_w)), rng.uniform(-math.pi, math.pi, m),
                (0.0, 0.0), _A["pedestrian.standing"], rng.integers(0, T.ped_styles, m), sc.pool.track(m),
                _P_STAND)


def _sidewalk_extras(sc: _Scene, sd: _Side, walk: float, edge: float):
    """Standing pedestrians near the outer edge, a few cones / barriers at the kerb, parked bicycles."""
    rng, T, r, pool, side = sc.rng, sc.tuning, sd.road, sc.pool, sd.side
    s_lo, s_hi = sd.s_lo, sd.s_hi
    n = rng.poisson(sc.config.pedestrians * (s_hi - s_lo) / T.stand_spacing)
    lab = np.full(n, _C["pedestrian"])
    sz = _sizes(rng, lab)
    sitting = rng.random(n) < T.sitting_p
    sz[sitting, 2] *= T.sitting_height
    attr = np.where(sitting, _A["pedestrian.sitting_lying_down"], _A["pedestrian.standing"])
    u_s = edge + side * rng.uniform(T.stand_u_inner, walk - T.stand_u_outer, n)
    pool.add(lab, sz, r.point(rng.uniform(s_lo, s_hi, n), u_s), rng.uniform(-math.pi, math.pi, n), (0.0, 0.0),
             attr, rng.integers(0, T.ped_styles, n), pool.track(n), _P_STAND)
    n = rng.poisson((s_hi - s_lo) / T.kerb_object_spacing)
    lab = np.where(rng.random(n) < T.kerb_cone_p, _C["traffic_cone"], _C["barrier"])
    sz = _sizes(rng, lab)
    pool.add(lab, sz, r.point(rng.uniform(s_lo, s_hi, n), np.full(n, edge + side * T.kerb_object_u)),
             np.where(lab == _C["barrier"], r.angle + math.pi / 2, rng.uniform(-T.cone_yaw, T.cone_yaw, n)),
             (0.0, 0.0), 0, rng.integers(0, T.barrier_styles, n), pool.track(n), _P_KERB)
    # Parked bicycles along the outer edge of the sidewalk.
    n = rng.poisson((s_hi - s_lo) / T.parked_cycle_spacing)
    lab = np.full(n, _C["bicycle"])
    sz = _sizes(rng, lab)
    sz[:, 2] = np.minimum(sz[:, 2], T.parked_cycle_height)
    pool.add(lab, sz, r.point(rng.uniform(s_lo, s_hi, n), np.full(n, edge + side * (walk - T.parked_cycle_u))),
             r.angle + math.pi / 2 + rng.normal(0, T.parked_cycle_yaw_noise, n), (0.0, 0.0),
             _A["cycle.without_rider"], 0, pool.track(n), _P_STAND)


def _carpark(sc: _Scene, lot: CarPark):
    """Vehicles in a lot's bays, and a few people walking along the aisle or standing by the cars."""
    rng, T, pool, config = sc.rng, sc.tuning, sc.pool, sc.config
    bc, by, _ = lot.bays()
    n = len(bc)
    occ = rng.random(n) < rng.uniform(*config.carpark_occupancy)
    kinds = _draw_mix(rng, T.carpark_mix, n)
    lab = np.array([_C[k] for k in kinds], np.int64)
    sz = _sizes(rng, lab)
    sz[:, 0] = np.minimum(sz[:, 0], T.bay_max_length)
    sz[:, 1] = np.minimum(sz[:, 1], T.bay_max_width)
    flip = np.where(rng.random(n) < T.bay_flip_p, math.pi, 0.0)
    yaw = by + flip + rng.normal(0, T.bay_yaw_noise, n)
    pos = bc + rng.normal(0, T.bay_pos_noise, (n, 2))
    pool.add(lab[occ], sz[occ], pos[occ], yaw[occ], (0.0, 0.0), _attr(lab[occ], "parked"), 0,
             pool.track(int(occ.sum())), _P_PARKED)
    m = rng.poisson(T.lot_peds * config.pedestrians)
    lab = np.full(m, _C["pedestrian"])
    sz = _sizes(rng, lab)
    a = rng.uniform(-lot.length / 2 + T.aisle_end_margin, lot.length / 2 - T.aisle_end_margin, m)
    aisle = lot.depth / 2 - _BAY_DEPTH - _AISLE / 2 if lot.rows == 2 else -lot.depth / 2 + _AISLE / 2
    b = rng.uniform(-T.aisle_spread, T.aisle_spread, m) + aisle
    c, s = math.cos(lot.yaw), math.sin(lot.yaw)
    p = np.stack([lot.centre[0] + a * c - b * s, lot.centre[1] + a * s + b * c], -1)
    dirn = np.where(rng.random(m) < 0.5, 1.0, -1.0)
    speed = rng.uniform(*T.aisle_speed, m)
    # Walk along the aisle only if the walk stays inside the lot for the whole scene.
    ends = a[:, None] + dirn[:, None] * speed[:, None] * np.array([sc.t0, sc.t1])[None]
    walking = (rng.random(m) < T.aisle_walk_p) & (np.abs(ends) < lot.length / 2 - T.aisle_walk_margin).all(1)
    speed = speed * walking
    hd = np.where(walking, lot.yaw + np.where(dirn > 0, 0.0, math.pi), rng.uniform(-math.pi, math.pi, m))
    vel = np.stack([np.cos(hd), np.sin(hd)], -1) * speed[:, None]
    pool.add(lab, sz, p, hd, vel, np.where(walking, _A["pedestrian.moving"], _A["pedestrian.standing"]),
             rng.integers(0, T.ped_styles, m), pool.track(m), _P_STAND)


def _resolve(rng, pool: _Pool, t0: float, t1: float, clearance: float) -> Actors:
    """Drop every candidate whose swept footprint conflicts with a higher-priority one; add appearance."""
    arr = pool.arrays()
    label, size, p0, yaw, vel = arr["label"], arr["size"], arr["p0"], arr["yaw"], arr["vel"]
    track, prio = arr["track"], arr["prio"]
    M = len(label)
    # Swept footprints over [t0, t1]: objects move along their heading.
    a, b = p0 + vel * t0, p0 + vel * t1
    centre = (a + b) / 2
    length = size[:, 0] + np.linalg.norm(b - a, axis=1)
    moving = np.linalg.norm(vel, axis=1) > 1e-9
    sweep_yaw = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), yaw)
    # A moving box's footprint swept along its own heading is a rectangle; the sweep axis is the heading.
    sweep_size = np.stack([np.where(moving, length, size[:, 0]), size[:, 1]], -1)
    rank = prio * (M + 1) + rng.permutation(M)
    conflict = rects_overlap(centre, sweep_size, sweep_yaw, centre, sweep_size, sweep_yaw, margin=clearance)
    conflict &= track[:, None] != track[None, :]
    conflict &= rank[None, :] < rank[:, None]
    keep = ~conflict.any(axis=1) & (label >= 0)
    idx = np.nonzero(keep)[0]
    label, size, p0, yaw, vel = label[idx], size[idx], p0[idx], yaw[idx], vel[idx]
    attr, variant = arr["attr"][idx], arr["variant"][idx]
    m = len(idx)
    variant = np.where(label == _C["car"], rng.choice(3, m, p=[0.5, 0.3, 0.2]), variant)
    colours, colours2 = _appearance(rng, label, variant)
    return Actors(label, size, p0, wrap_angle(yaw), vel, attr, variant, colours, colours2, rng.integers(0, 2**31, m))


def _appearance(rng, label, variant):
    """(M, 3), (M, 3) primary and secondary albedo per object."""
    m = len(label)
    car = _CAR_COLOURS[rng.choice(len(_CAR_COLOURS), m, p=_CAR_P)] * rng.uniform(0.85, 1.1, (m, 1))
    cargo = np.where(rng.random((m, 1)) < 0.6, np.array([[0.82, 0.82, 0.8]]), car[rng.permutation(m)])
    hsv_h = rng.uniform(0, 1, m)
    shirt = np.stack([0.5 + 0.45 * np.cos(2 * np.pi * (hsv_h + k / 3)) for k in range(3)], -1)
    shirt *= rng.uniform(0.25, 1.0, (m, 1))
    pants = _PANTS[rng.integers(0, len(_PANTS), m)] * rng.uniform(0.8, 1.2, (m, 1))
    col, col2 = car.copy(), car * 0.9
    sel = np.isin(label, [_C["truck"], _C["trailer"]])
    col2[sel] = cargo[sel]
    sel = label == _C["bus"]
    col[sel] = _BUS_COLOURS[rng.integers(0, len(_BUS_COLOURS), m)][sel]
    col2[sel] = np.array([0.9, 0.9, 0.9])
    sel = label == _C["construction_vehicle"]
    yellow = np.where(rng.random((m, 1)) < 0.6, np.array([[0.8, 0.58, 0.05]]), np.array([[0.85, 0.33, 0.05]]))
    col[sel] = yellow[sel]
    col2[sel] = yellow[sel] * 0.85
    sel = label == _C["pedestrian"]
    col[sel], col2[sel] = shirt[sel], pants[sel]
    sel = np.isin(label, [_C["bicycle"], _C["motorcycle"]])
    col[sel], col2[sel] = car[sel], shirt[sel]
    sel = label == _C["traffic_cone"]
    col[sel] = np.array([0.9, 0.3, 0.03])
    col2[sel] = col[sel]
    sel = label == _C["barrier"]
    barrier = np.array([[0.7, 0.08, 0.06], [0.55, 0.55, 0.52], [0.85, 0.7, 0.1]])[np.clip(variant, 0, 2)]
    col[sel], col2[sel] = barrier[sel], barrier[sel]
    return np.clip(col, 0, 1).astype(np.float32), np.clip(col2, 0, 1).astype(np.float32)
