"""The static synthetic world: a road network on a flat ground plane, its BEV map layers and materials.

The world lives in a global frame (x, y on the ground, z up, ground at z = 0).
It is made of:

- **Roads** (:class:`Road`): infinite straight two-way roads in two families of
  near-parallel roads (family 0 carries the ego and has green lights; family 1
  crosses it at 70-110 degrees). A road has ``lanes`` lanes per direction
  (right-hand traffic: the lanes right of the centre line, ``u < 0``, drive
  towards ``+s``), an optional shoulder on each side (a bike lane or a parking
  lane) and a sidewalk on each side.
- **Car parks** (:class:`CarPark`): rectangular lots beside a road with one or
  two rows of marked bays and a driveway across the sidewalk.
- **Scenery**: buildings with window grids and trees (trunk + canopy boxes),
  unlabelled :class:`~.geometry.Solids`.

Every map layer is a signed distance field (negative inside) evaluated point by
point in road coordinates ``(s, u)`` (``s`` along the road, ``u`` to its left),
so layers rasterise exactly at any resolution and the ground colour of a camera
pixel can be anti-aliased by its footprint. The semantic layers follow nuScenes:
``drivable_area`` (roads, shoulders, driveways), ``ped_crossing`` (where a road
crosses the sidewalk band of a crossing road), ``walkway`` (sidewalks),
``stop_line`` (across the approaching lanes before each crossing),
``carpark_area`` and ``divider`` (the centre line and the lane lines, ending
before crossings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nsmae.datasets.synthetic.geometry import Solids, rect_strip_range, rects_overlap
from nsmae.datasets.synthetic.textures import KIND_INDEX, fbm, hash01, value_noise
from nsmae.structures import MAP_LAYERS

__all__ = ["Road", "CarPark", "Lighting", "World", "EgoRoute", "WorldConfig", "generate_world"]

# Geometry of the markings, metres.
_LINE_HALF = 0.07  # lane line / edge line half width
_CENTRE_GAP = 0.18  # offset of each yellow line of the double centre line
_DASH_ON, _DASH_PERIOD = 3.0, 9.0
_STOP_GAP, _STOP_WIDTH = 0.8, 0.45  # stop line: this far beyond the crossing sidewalk band, this wide
_ZONE_MARGIN = _STOP_GAP + _STOP_WIDTH  # lane lines end at the stop line
_ZEBRA_PERIOD, _ZEBRA_HALF = 1.1, 0.28
_BAY_WIDTH, _BAY_DEPTH, _AISLE = 2.6, 5.0, 6.5
_FAR = 1e9  # "no such region" distance


def _band(u, lo, hi):
    """Signed distance to the interval [lo, hi] (negative inside)."""
    return np.maximum(lo - u, u - hi)


@dataclass(frozen=True)
class Road:
    """A straight two-way road; see the module docstring for ``s`` / ``u`` and the traffic side.

    Args:
        origin: a point ``(x, y)`` on the centre line (global frame); ``s = 0`` there.
        angle: direction of ``+s`` (radians, counter-clockwise from +x).
        lanes: lanes per direction.
        lane_width: metres.
        shoulder_right, shoulder_left: width of the shoulder beyond the outer lane on the ``u < 0`` and
            ``u > 0`` side (0: none).
        shoulder_right_kind, shoulder_left_kind: ``"none"``, ``"bike"`` or ``"parking"``.
        sidewalk_right, sidewalk_left: sidewalk widths (0: none).
        family: 0 (the ego's family, green lights) or 1 (crossing roads).
    """

    origin: tuple[float, float]
    angle: float
    lanes: int = 1
    lane_width: float = 3.5
    shoulder_right: float = 0.0
    shoulder_left: float = 0.0
    shoulder_right_kind: str = "none"
    shoulder_left_kind: str = "none"
    sidewalk_right: float = 3.0
    sidewalk_left: float = 3.0
    family: int = 0

    @property
    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.angle), math.sin(self.angle)])

    @property
    def normal(self) -> np.ndarray:
        """Unit vector to the left of the road (``+u``)."""
        return np.array([-math.sin(self.angle), math.cos(self.angle)])

    @property
    def lanes_half(self) -> float:
        return self.lanes * self.lane_width

    @property
    def edge_right(self) -> float:
        return -(self.lanes_half + self.shoulder_right)

    @property
    def edge_left(self) -> float:
        return self.lanes_half + self.shoulder_left

    @property
    def outer_right(self) -> float:
        return self.edge_right - self.sidewalk_right

    @property
    def outer_left(self) -> float:
        return self.edge_left + self.sidewalk_left

    def coords(self, xy: np.ndarray):
        """(P,), (P,) road coordinates ``s`` (along) and ``u`` (left) of (P, 2) global points."""
        rel = np.asarray(xy, np.float64) - np.asarray(self.origin, np.float64)
        c, s = math.cos(self.angle), math.sin(self.angle)
        return rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c

    def point(self, s, u) -> np.ndarray:
        """(..., 2) global points at road coordinates ``(s, u)``."""
        s, u = np.asarray(s, np.float64), np.asarray(u, np.float64)
        return (np.asarray(self.origin, np.float64) + s[..., None] * self.direction
                + u[..., None] * self.normal)

    def lane_centre(self, k: int, side: int) -> float:
        """``u`` of lane ``k`` (0 = next to the centre line) on ``side`` (-1 right, +1 left)."""
        return side * (k + 0.5) * self.lane_width

    def crossing_interval(self, other: Road, u: float, lo: float, hi: float):
        """The ``s`` interval of the line ``u = const`` of this road over which ``lo <= u_other <= hi``.

        Returns ``(s_lo, s_hi)``, or ``None`` when the roads are parallel.
        """
        k = float(self.direction @ other.normal)
        if abs(k) < 1e-6:
            return None
        c0 = float((np.asarray(self.origin) + u * self.normal - np.asarray(other.origin)) @ other.normal)
        a, b = (lo - c0) / k, (hi - c0) / k
        return min(a, b), max(a, b)


@dataclass(frozen=True)
class CarPark:
    """A rectangular lot: centre ``(x, y)``, ``yaw`` of its long side, ``length`` x ``depth``, 1 or 2 bay rows.

    ``driveway`` is an optional drivable rectangle ``(cx, cy, length, width, yaw)`` joining it to a road.
    Bays are ``2.6 m`` wide and ``5 m`` deep along the long sides; the aisle runs along the lot.
    """

    centre: tuple[float, float]
    yaw: float
    length: float
    depth: float
    rows: int = 2
    driveway: tuple[float, float, float, float, float] | None = None

    def coords(self, xy):
        rel = np.asarray(xy, np.float64) - np.asarray(self.centre, np.float64)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c

    def bays(self):
        """(K, 2) bay centres (global), (K,) yaws of a car parked nose-in, (K,) row index (0 far, 1 near).

        Bays of the near row (``b < 0``, the road side) in front of the driveway are left out.
        """
        n = int((self.length - 0.4) // _BAY_WIDTH)
        a = (np.arange(n) - (n - 1) / 2) * _BAY_WIDTH
        rows = [(self.depth / 2 - _BAY_DEPTH / 2, 0)]
        if self.rows == 2:
            rows.append((-self.depth / 2 + _BAY_DEPTH / 2, 1))
        centres, yaws, row_id = [], [], []
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        keep_near = np.ones(n, bool)
        if self.driveway is not None:
            a_dw, _ = self.coords(np.asarray(self.driveway[:2])[None])
            keep_near = np.abs(a - a_dw[0]) > self.driveway[2] / 2 + _BAY_WIDTH / 2
        for b, r in rows:
            keep = keep_near if r == 1 else np.ones(n, bool)
            x = self.centre[0] + a[keep] * c - b * s
            y = self.centre[1] + a[keep] * s + b * c
            centres.append(np.stack([x, y], -1))
            yaws.append(np.full(int(keep.sum()), self.yaw + (math.pi / 2 if b > 0 else -math.pi / 2)))
            row_id.append(np.full(int(keep.sum()), r))
        return np.concatenate(centres), np.concatenate(yaws), np.concatenate(row_id)


@dataclass(frozen=True)
class Lighting:
    """Sun and sky of a scene (linear RGB)."""

    sun_direction: tuple[float, float, float] = (0.4, 0.3, 0.866)  # unit vector towards the sun
    sun: tuple[float, float, float] = (0.75, 0.72, 0.66)
    ambient: tuple[float, float, float] = (0.42, 0.44, 0.48)
    sky_horizon: tuple[float, float, float] = (0.80, 0.85, 0.90)
    sky_zenith: tuple[float, float, float] = (0.30, 0.50, 0.82)
    haze_distance: float = 700.0
    cloud_cover: float = 0.3


@dataclass(frozen=True)
class Palette:
    """Ground material albedos (linear RGB)."""

    asphalt: tuple[float, float, float] = (0.20, 0.20, 0.21)
    carpark: tuple[float, float, float] = (0.30, 0.30, 0.31)
    walkway: tuple[float, float, float] = (0.55, 0.53, 0.50)
    grass: tuple[float, float, float] = (0.20, 0.33, 0.10)
    dirt: tuple[float, float, float] = (0.40, 0.33, 0.23)
    white: tuple[float, float, float] = (0.86, 0.86, 0.83)
    yellow: tuple[float, float, float] = (0.85, 0.65, 0.15)


@dataclass
class World:
    """Roads, car parks, scenery, light and palette of one scene (global frame, ground at z = 0)."""

    roads: tuple[Road, ...] = ()
    carparks: tuple[CarPark, ...] = ()
    scenery: Solids = field(default_factory=Solids.empty)
    lighting: Lighting = field(default_factory=Lighting)
    palette: Palette = field(default_factory=Palette)
    seed: int = 0

    # ------------------------------------------------------------------ fields
    def _fields(self, xy: np.ndarray, paint: bool, grow=None, pad=None):
        """Signed distance fields of the map layers (and, if ``paint``, of the painted markings).

        Args:
            xy: (P, 2) global points.
            paint: also compute the markings (white / yellow paint) and sidewalk-tile coordinates.
            grow: optional (R,) per-road dilation of the thin layers (divider, stop line), metres: the
                half-extent of a raster cell across the line, so a line thinner than a cell still marks
                every cell it passes through.
            pad: optional (P,) how far beyond a region its distance still matters (the anti-aliasing
                footprint); points farther than that from a road skip its fields (they stay "far").

        Returns:
            dict of (P,) float64 fields, negative inside: the six map layers, and with ``paint``
            ``paint_white``, ``paint_yellow``, ``road_s``, ``road_u``.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        P = len(xy)
        roads = self.roads
        R = len(roads)
        grow = np.zeros(R) if grow is None else np.asarray(grow, np.float64)
        pad = np.zeros(P) if pad is None else np.asarray(pad, np.float64)
        # Running minima of every field, all "far" to start with; road_s / road_u: the nearest road's coordinates.
        f = {k: np.full(P, _FAR) for k in ("drivable_roads", "walk", "crossing", "stop", "divider", "white",
                                           "yellow", "nearest", "cp_raw", "driveway", "bays")}
        f["road_s"], f["road_u"] = xy[:, 0].copy(), xy[:, 1].copy()
        if R:
            origin = np.array([r.origin for r in roads])
            dirs = np.array([r.direction for r in roads])
            nrm = np.array([r.normal for r in roads])
            S = xy @ dirs.T - (origin * dirs).sum(1)  # (P, R)
            U = xy @ nrm.T - (origin * nrm).sum(1)
            lo = np.array([r.outer_right for r in roads]) - _ZONE_MARGIN - 1.0
            hi = np.array([r.outer_left for r in roads]) + _ZONE_MARGIN + 1.0
            near = (U >= lo - pad[:, None]) & (U <= hi + pad[:, None])  # (P, R)
            for a in range(R):
                _road_fields(f, roads, a, S, U, near, grow, paint)
        for lot in self.carparks:
            _carpark_fields(f, lot, xy, pad, paint)
        drivable_roads, cp_raw = f["drivable_roads"], f["cp_raw"]
        drivable = np.minimum(drivable_roads, f["driveway"])
        out = {
            "drivable_area": drivable,
            "ped_crossing": f["crossing"],
            # Sidewalks run on across driveways (both layers), not across roads.
            "walkway": np.maximum(np.maximum(f["walk"], -drivable_roads), -cp_raw),
            "stop_line": f["stop"],
            "carpark_area": np.maximum(cp_raw, -drivable),
            "divider": f["divider"],
        }
        if paint:
            out["paint_white"] = np.minimum(f["white"], np.maximum(f["bays"], -drivable))
            out["paint_yellow"] = f["yellow"]
            out["road_s"], out["road_u"] = f["road_s"], f["road_u"]
        return out

    def layer_masks(self, xy: np.ndarray, cell: float = 0.0, grid_angle: float = 0.0) -> np.ndarray:
        """(6, P) bool map layers (order of :data:`nsmae.structures.MAP_LAYERS`) at (P, 2) global points.

        Args:
            xy: points on the ground, global frame.
            cell: side of the raster cell the points are centres of; the thin layers (divider,
                stop_line) are grown by half a cell across their direction, so a 0.15 m line marks every
                cell it passes through instead of only the cells whose centre it covers.
            grid_angle: direction of the raster's x axis in the global frame (radians).
        """
        grow = np.array([cell / 2 * (abs(math.cos(r.angle - grid_angle)) + abs(math.sin(r.angle - grid_angle)))
                         for r in self.roads])
        f = self._fields(xy, paint=False, grow=grow)
        return np.stack([f[name] <= 0 for name in MAP_LAYERS])

    def rasterize(self, lidar2global: np.ndarray, map_range, resolution: float) -> np.ndarray:
        """(6, Y, X) uint8 BEV map rasters around a sensor, in its frame.

        Args:
            lidar2global: 4x4 pose of the (lidar) frame the raster lives in.
            map_range: ``(x_min, y_min, x_max, y_max)`` in that frame, metres.
            resolution: metres per cell.

        Returns:
            masks ``(6, Y, X)``: row index along y, column along x, cell (0, 0) at ``(x_min, y_min)``;
            a cell is set when its centre lies in the layer (thin layers: when the line crosses it).
        """
        x_min, y_min, x_max, y_max = (float(v) for v in map_range)
        nx = int(round((x_max - x_min) / resolution))
        ny = int(round((y_max - y_min) / resolution))
        xs = x_min + (np.arange(nx) + 0.5) * resolution
        ys = y_min + (np.arange(ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys)  # (Y, X)
        pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size), np.ones(gx.size)])
        g = (np.asarray(lidar2global, np.float64) @ pts)[:2].T
        angle = math.atan2(lidar2global[1, 0], lidar2global[0, 0])
        return self.layer_masks(g, cell=resolution, grid_angle=angle).reshape(len(MAP_LAYERS), ny, nx).astype(np.uint8)

    # --------------------------------------------------------------- materials
    def ground_albedo(self, xy: np.ndarray, footprint=None, detail: bool = True):
        """Albedo (P, 3) float32 and retro-reflectivity (P,) of the ground at (P, 2) global points.

        Args:
            footprint: optional (P,) size of the pixel on the ground (metres); edges of regions and
                markings are blended over it (anti-aliasing) and texture finer than it fades out.
                ``None`` gives the exact (point-sampled) material, as the lidar sees it.
            detail: add the fine texture (grain, slabs, wear); the lidar needs only the materials.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        P = len(xy)
        f = self._fields(xy, paint=True, pad=footprint)
        fp = np.full(P, 1e-6) if footprint is None else np.maximum(np.asarray(footprint, np.float64), 1e-6)

        def cov(sdf):
            return np.clip(0.5 - sdf / fp, 0.0, 1.0).astype(np.float32)[:, None]

        pal = self.palette
        seed = self.seed
        fpn = None if footprint is None else fp.astype(np.float32)
        c_drv, c_walk, c_cp = cov(f["drivable_area"]), cov(f["walkway"]), cov(f["carpark_area"])
        c_white, c_yellow = cov(f["paint_white"]), cov(f["paint_yellow"])

        def sub(i):
            return xy[i, 0], xy[i, 1], (None if fpn is None else fpn[i])

        colour = np.zeros((P, 3), np.float32)
        # Each material's texture is evaluated only where that material shows.
        g = np.flatnonzero(((1 - c_drv) * (1 - c_walk) * (1 - c_cp))[:, 0] > 0)
        if len(g):
            x, y, fg = sub(g)
            scales = (18.0, 6.0) if detail else (18.0,)
            mix = np.clip(0.5 + 1.8 * fbm(x, y, seed, scales, fg), 0, 1)[:, None]
            col = np.asarray(pal.grass, np.float32) * (1 - mix) + np.asarray(pal.dirt, np.float32) * mix
            if detail:
                col = col * (1 + 0.6 * fbm(x, y, seed + 1, (0.9, 0.3), fg))[:, None]
            colour[g] = col
        w = np.flatnonzero(c_walk[:, 0] > 0)
        if len(w):
            # Concrete slabs (1.5 m) along the nearest road with dark joints.
            rs, ru = f["road_s"][w], f["road_u"][w]
            slab = hash01(np.floor(rs / 1.5), np.floor(ru / 1.5), seed + 2)
            col = np.asarray(pal.walkway, np.float32) * (0.9 + 0.2 * slab)[:, None]
            if detail:
                q = np.mod(rs, 1.5)
                joint = np.minimum(q, 1.5 - q) - 0.02
                col = col * (1 - 0.45 * np.clip(0.5 - joint / fp[w], 0, 1).astype(np.float32))[:, None]
                x, y, fw = sub(w)
                col = col * (1 + 0.3 * fbm(x, y, seed + 3, (0.7,), fw))[:, None]
            colour[w] += (col - colour[w]) * c_walk[w]
        a = np.flatnonzero(np.maximum(c_drv, c_cp)[:, 0] > 0)
        if len(a):
            grain = 1.0
            if detail:
                x, y, fa = sub(a)
                grain = (1 + 0.35 * fbm(x, y, seed + 4, (6.0, 1.2, 0.3), fa))[:, None]
            cp_col = np.asarray(pal.carpark, np.float32) * grain
            colour[a] += (cp_col - colour[a]) * c_cp[a]
            asph = np.asarray(pal.asphalt, np.float32) * grain
            colour[a] += (asph - colour[a]) * c_drv[a]
        m = np.flatnonzero(np.maximum(c_white, c_yellow)[:, 0] > 0)
        if len(m):
            wear = 1.0
            if detail:
                x, y, _ = sub(m)
                wear = (1 - 0.25 * value_noise(x / 1.5, y / 1.5, seed + 5))[:, None]
            colour[m] += (np.asarray(pal.white, np.float32) * wear - colour[m]) * c_white[m]
            colour[m] += (np.asarray(pal.yellow, np.float32) * wear - colour[m]) * c_yellow[m]
        retro = (0.8 * c_white[:, 0] + 0.7 * c_yellow[:, 0]).astype(np.float32)
        return np.clip(colour, 0, 1), retro

    def sky(self, dirs: np.ndarray) -> np.ndarray:
        """(R, 3) sky radiance along (R, 3) global ray directions (gradient, sun glow, soft clouds)."""
        lt = self.lighting
        d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        el = np.clip(d[:, 2], 0, 1)[:, None].astype(np.float32)
        t = np.sqrt(el)
        col = np.asarray(lt.sky_horizon, np.float32) * (1 - t) + np.asarray(lt.sky_zenith, np.float32) * t
        sun = np.asarray(lt.sun_direction, np.float64)
        glow = np.clip(d @ sun, 0, 1) ** 24
        col = col + (0.5 * glow)[:, None].astype(np.float32) * np.asarray(lt.sun, np.float32)
        if lt.cloud_cover > 0:
            h = 1.0 / np.maximum(d[:, 2], 0.03)
            cx, cy = d[:, 0] * h * 3.0, d[:, 1] * h * 3.0
            n = value_noise(cx, cy, self.seed + 11) * 0.6 + value_noise(cx * 2.7, cy * 2.7, self.seed + 12) * 0.4
            cloud = np.clip((n - (1 - lt.cloud_cover)) * 3.0, 0, 1) * np.clip(d[:, 2] * 6, 0, 1)
            col = col + (np.float32(0.92) - col) * cloud[:, None].astype(np.float32)
        return col.astype(np.float32)



def _road_fields(f: dict, roads, a: int, S, U, near, grow, paint: bool):
    """Fold road ``a`` into the running fields ``f`` of :meth:`World._fields` (at the points near it).

    ``S``, ``U``: (P, R) road coordinates of every point; ``near``: (P, R) whether a point is close enough
    to a road for its fields to matter.
    """
    ra = roads[a]
    ia = np.flatnonzero(near[:, a])
    if len(ia) == 0:
        return
    ua, sa = U[ia, a], S[ia, a]
    strip = _band(ua, ra.edge_right, ra.edge_left)
    wk = np.full(len(ia), _FAR)
    if ra.sidewalk_left > 0:
        wk = np.minimum(wk, _band(ua, ra.edge_left, ra.outer_left))
    if ra.sidewalk_right > 0:
        wk = np.minimum(wk, _band(ua, ra.outer_right, ra.edge_right))
    f["drivable_roads"][ia] = np.minimum(f["drivable_roads"][ia], strip)
    f["walk"][ia] = np.minimum(f["walk"][ia], wk)
    zone = _crossing_fields(f, roads, a, ia, ua, strip, U, near, grow, paint)
    ks = np.arange(-(ra.lanes - 1), ra.lanes) * ra.lane_width
    lines = np.min(np.abs(ua[:, None] - ks[None, :]), axis=1) - _LINE_HALF - grow[a]
    lines = np.maximum(lines, strip)
    f["divider"][ia] = np.minimum(f["divider"][ia], np.maximum(lines, -zone))
    if paint:
        _marking_fields(f, ra, ia, ua, sa, strip, wk, zone)


def _crossing_fields(f: dict, roads, a: int, ia, ua, strip, U, near, grow, paint: bool) -> np.ndarray:
    """Where road ``a`` (points ``ia``, at ``u = ua``) crosses the roads of the other family: pedestrian
    crossings, stop lines (and, with ``paint``, zebra stripes), folded into ``f``.

    Returns the (len(ia),) signed distance to the crossing zones (where lane lines end).
    """
    ra = roads[a]
    zone = np.full(len(ia), _FAR)
    for b, rb in enumerate(roads):
        if rb.family == ra.family:
            continue
        jb = np.flatnonzero(near[ia, b])
        if len(jb) == 0:
            continue
        ib = ia[jb]
        ub = U[ib, b]
        zone[jb] = np.minimum(zone[jb], _band(ub, rb.outer_right - _ZONE_MARGIN, rb.outer_left + _ZONE_MARGIN))
        wb = np.full(len(jb), _FAR)
        if rb.sidewalk_left > 0:
            wb = np.minimum(wb, _band(ub, rb.edge_left, rb.outer_left))
        if rb.sidewalk_right > 0:
            wb = np.minimum(wb, _band(ub, rb.outer_right, rb.edge_right))
        cross = np.maximum(strip[jb], wb)
        f["crossing"][ib] = np.minimum(f["crossing"][ib], cross)
        k = float(ra.direction @ rb.normal)
        if abs(k) < 1e-6:
            continue
        uj = ua[jb]
        lanes_pos = _band(uj, 0.0, ra.lanes_half)
        lanes_neg = _band(uj, -ra.lanes_half, 0.0)
        # Travelling +s changes u_b by k per metre. Beyond the left (+u_b) sidewalk of b a vehicle
        # approaches b if u_b decreases: the +s lanes (u_a < 0) when k < 0, the -s lanes when k > 0.
        g = grow[b]
        pos = _band(ub, rb.outer_left + _STOP_GAP - g, rb.outer_left + _STOP_GAP + _STOP_WIDTH + g)
        neg = _band(ub, rb.outer_right - _STOP_GAP - _STOP_WIDTH - g, rb.outer_right - _STOP_GAP + g)
        st = np.minimum(np.maximum(pos, lanes_pos if k > 0 else lanes_neg),
                        np.maximum(neg, lanes_neg if k > 0 else lanes_pos))
        f["stop"][ib] = np.minimum(f["stop"][ib], st)
        if paint:
            q = np.mod(uj, _ZEBRA_PERIOD)
            stripe = np.minimum(q, _ZEBRA_PERIOD - q) - _ZEBRA_HALF
            zeb = np.maximum(cross + 0.25, stripe)
            f["white"][ib] = np.minimum(f["white"][ib], np.minimum(zeb, st))
    return zone


def _marking_fields(f: dict, ra: Road, ia, ua, sa, strip, wk, zone):
    """The painted lines of road ``ra`` (yellow centre line, dashed lane lines, edge lines), ending at the
    crossing zones, and the sidewalk-tile coordinates of the points for which ``ra`` is the nearest road."""
    yl = np.abs(np.abs(ua) - _CENTRE_GAP) - 0.06
    f["yellow"][ia] = np.minimum(f["yellow"][ia], np.maximum(yl, -zone))
    w = np.full(len(ia), _FAR)
    if ra.lanes > 1:
        ks = np.concatenate([np.arange(1, ra.lanes), -np.arange(1, ra.lanes)]) * ra.lane_width
        ln = np.min(np.abs(ua[:, None] - ks[None, :]), axis=1) - _LINE_HALF
        q = np.mod(sa, _DASH_PERIOD)
        dash = np.minimum(q, _DASH_PERIOD - q) - _DASH_ON / 2
        w = np.minimum(w, np.maximum(ln, dash))
    if ra.shoulder_right > 0:
        w = np.minimum(w, np.abs(ua + ra.lanes_half) - _LINE_HALF)
    if ra.shoulder_left > 0:
        w = np.minimum(w, np.abs(ua - ra.lanes_half) - _LINE_HALF)
    f["white"][ia] = np.minimum(f["white"][ia], np.maximum(w, -zone))
    # Sidewalk tiles follow the nearest road.
    val = np.minimum(wk, strip)
    better = val < f["nearest"][ia]
    ib = ia[better]
    f["nearest"][ib], f["road_s"][ib], f["road_u"][ib] = val[better], sa[better], ua[better]


def _carpark_fields(f: dict, lot: CarPark, xy, pad, paint: bool):
    """Fold a car park (its area, bay lines with ``paint``, its driveway) into the running fields ``f``."""
    a_, b_ = lot.coords(xy)
    reach = max(lot.length, lot.depth) / 2 + 1.0
    il = np.flatnonzero((np.abs(a_) < reach + pad) & (np.abs(b_) < reach + pad))
    if len(il):
        a_, b_ = a_[il], b_[il]
        cp_raw, bays = f["cp_raw"], f["bays"]
        cp_raw[il] = np.minimum(cp_raw[il], np.maximum(np.abs(a_) - lot.length / 2, np.abs(b_) - lot.depth / 2))
        if paint:
            q = np.mod(a_ + lot.length / 2, _BAY_WIDTH)
            line = np.minimum(q, _BAY_WIDTH - q) - 0.06
            rows = _band(b_, lot.depth / 2 - _BAY_DEPTH, lot.depth / 2)
            if lot.rows == 2:
                rows = np.minimum(rows, _band(b_, -lot.depth / 2, -lot.depth / 2 + _BAY_DEPTH))
            inner = np.abs(a_) - (lot.length / 2 - 0.15)
            bays[il] = np.minimum(bays[il], np.maximum(np.maximum(line, rows), inner))
    if lot.driveway is not None:
        cx, cy, ln, wd, yw = lot.driveway
        c, s_ = math.cos(yw), math.sin(yw)
        rx, ry = xy[:, 0] - cx, xy[:, 1] - cy
        da, db = rx * c + ry * s_, -rx * s_ + ry * c
        f["driveway"] = np.minimum(f["driveway"], np.maximum(np.abs(da) - ln / 2, np.abs(db) - wd / 2))


@dataclass(frozen=True)
class EgoRoute:
    """The ego drives along ``road`` at lateral offset ``u`` (a lane centre), ``s = s0 + speed * t``."""

    road: int
    u: float
    s0: float
    speed: float
    lane: int = 0

    def pose(self, world: World, t):
        """(T, 3) ``(x, y, yaw)`` of the ego (rear axle on the ground) at times ``t`` (s)."""
        r = world.roads[self.road]
        t = np.atleast_1d(np.asarray(t, np.float64))
        xy = r.point(self.s0 + self.speed * t, np.full(t.shape, self.u))
        return np.concatenate([xy, np.full((len(t), 1), r.angle)], axis=1)


@dataclass(frozen=True)
class WorldConfig:
    """Densities and extents of the procedural world (see :func:`generate_world`)."""

    scenery_radius: float = 170.0  # buildings and trees within this distance of the ego's mid-route
    carpark_rate: float = 1.2  # car parks per 200 m of road side
    building_density: float = 0.75  # probability that a road side's block is built up (vs open / park)
    tree_rate: float = 0.8  # trees per 10 m of non-built road side


_FACADES = np.array([
    [0.62, 0.55, 0.45], [0.55, 0.30, 0.22], [0.70, 0.70, 0.68], [0.45, 0.47, 0.50], [0.78, 0.72, 0.58],
    [0.35, 0.40, 0.46], [0.60, 0.48, 0.38], [0.82, 0.80, 0.76], [0.50, 0.38, 0.30], [0.40, 0.45, 0.40],
], np.float32)


def _sample_road(rng, origin, angle, family, ego: bool) -> Road:
    lanes = int(rng.choice([1, 2, 3], p=[0.3, 0.5, 0.2] if ego else [0.5, 0.4, 0.1]))
    lane_width = float(rng.uniform(3.3, 3.8))
    kinds = rng.choice(["none", "bike", "parking"], size=2, p=[0.35, 0.2, 0.45])
    widths = [0.0 if k == "none" else float(rng.uniform(1.5, 1.8)) if k == "bike" else float(rng.uniform(2.6, 3.0))
              for k in kinds]
    walks = [0.0 if rng.random() < 0.06 else float(rng.uniform(2.2, 4.5)) for _ in range(2)]
    return Road(origin=(float(origin[0]), float(origin[1])), angle=float(angle), lanes=lanes, lane_width=lane_width,
                shoulder_right=widths[0], shoulder_left=widths[1], shoulder_right_kind=str(kinds[0]),
                shoulder_left_kind=str(kinds[1]), sidewalk_right=walks[0], sidewalk_left=walks[1], family=family)


def _clear_of_roads(roads, centres, sizes, yaws, margin: float) -> np.ndarray:
    """(M,) whether each rectangle keeps ``margin`` away from every road's carriageway and sidewalks."""
    ok = np.ones(len(centres), bool)
    for r in roads:
        lo, hi = rect_strip_range(centres, sizes, yaws, r.origin, r.normal)
        ok &= (hi < r.outer_right - margin) | (lo > r.outer_left + margin)
    return ok


def _first_wins(conflict: np.ndarray) -> np.ndarray:
    """Keep item i unless it conflicts with an earlier item (a one-shot, loop-free greedy)."""
    earlier = np.tril(conflict, k=-1)
    return ~earlier.any(axis=1)


def _road_sides(world: World, centre, radius):
    """(road index, side, s_lo, s_hi) of every road side whose line comes within ``radius`` of ``centre``."""
    out = []
    for i, r in enumerate(world.roads):
        s_c, u_c = r.coords(np.asarray(centre, np.float64)[None])
        half = radius**2 - float(u_c[0]) ** 2
        if half <= 0:
            continue
        half = math.sqrt(half)
        for side in (-1, 1):
            out.append((i, side, float(s_c[0]) - half, float(s_c[0]) + half))
    return out


def generate_world(rng: np.random.Generator, t_range, config: WorldConfig = WorldConfig()):
    """Sample a world and the ego's route through it.

    Args:
        rng: the scene's random generator.
        t_range: ``(t0, t1)`` the first and last time the scene is rendered at (seconds); the ego is
            near the world's origin at mid-scene.
        config: densities.

    Returns:
        ``(world, route, centre)``: the :class:`World`, the :class:`EgoRoute` and the ego's position at
        mid-scene (where scenery and objects are concentrated).
    """
    theta0 = float(rng.uniform(-math.pi, math.pi))
    d0 = np.array([math.cos(theta0), math.sin(theta0)])
    n0 = np.array([-d0[1], d0[0]])
    roads = [_sample_road(rng, (0.0, 0.0), theta0, 0, ego=True)]
    for sign in (-1, 1):
        off = 0.0
        while True:
            off += float(rng.uniform(70, 150))
            if off > 260:
                break
            ang = theta0 + float(rng.uniform(-0.03, 0.03))
            roads.append(_sample_road(rng, sign * off * n0, ang, 0, ego=False))
    theta1 = theta0 + math.pi / 2 + float(rng.uniform(-0.35, 0.35))
    x = float(rng.uniform(-80, 0)) - 240
    while x < 300:
        x += float(rng.uniform(60, 160))
        ang = theta1 + float(rng.uniform(-0.03, 0.03))
        roads.append(_sample_road(rng, x * d0, ang, 1, ego=False))
    ego_road = roads[0]
    speed = float(rng.uniform(2.0, 12.0)) if rng.random() > 0.08 else 0.0
    lane = int(rng.integers(0, ego_road.lanes))
    t_mid = (float(t_range[0]) + float(t_range[1])) / 2
    s0 = float(rng.uniform(-60, 60)) - speed * t_mid
    route = EgoRoute(road=0, u=ego_road.lane_centre(lane, -1), s0=s0, speed=speed, lane=lane)
    sun_el = float(rng.uniform(0.35, 1.2))
    sun_az = float(rng.uniform(-math.pi, math.pi))
    warm = float(rng.uniform(-0.06, 0.06))
    sun_int = float(rng.uniform(0.6, 0.85))
    amb = float(rng.uniform(0.32, 0.5))
    lighting = Lighting(
        sun_direction=(math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)),
        sun=(sun_int * (1 + warm), sun_int, sun_int * (1 - warm)),
        ambient=(amb * 0.95, amb, amb * 1.08),
        sky_horizon=tuple(float(v) for v in np.array([0.80, 0.85, 0.90]) * rng.uniform(0.9, 1.05)),
        sky_zenith=tuple(float(v) for v in np.array([0.30, 0.50, 0.82]) * rng.uniform(0.85, 1.1)),
        haze_distance=float(rng.uniform(400, 1000)),
        cloud_cover=float(rng.uniform(0.0, 0.6)),
    )
    def jitter(c, a):
        scale = rng.uniform(1 - a, 1 + a) * rng.uniform(0.97, 1.03, 3)
        return tuple(float(v) for v in np.clip(np.asarray(c) * scale, 0, 1))

    palette = Palette(asphalt=jitter(Palette.asphalt, 0.15), carpark=jitter(Palette.carpark, 0.1),
                      walkway=jitter(Palette.walkway, 0.12), grass=jitter(Palette.grass, 0.2),
                      dirt=jitter(Palette.dirt, 0.15))
    world = World(roads=tuple(roads), lighting=lighting, palette=palette, seed=int(rng.integers(0, 2**31)))
    centre = route.pose(world, t_mid)[0, :2]
    world.carparks = tuple(_sample_carparks(rng, world, centre, config))
    world.scenery = _sample_scenery(rng, world, centre, config)
    return world, route, centre


def _sample_carparks(rng, world: World, centre, config: WorldConfig):
    lots = []
    for i, side, s_lo, s_hi in _road_sides(world, centre, config.scenery_radius * 0.7):
        r = world.roads[i]
        if (side < 0 and r.sidewalk_right == 0) or (side > 0 and r.sidewalk_left == 0):
            continue
        n = rng.poisson(config.carpark_rate * (s_hi - s_lo) / 200)
        for _ in range(n):
            length = float(rng.uniform(18, 45))
            rows = int(rng.choice([1, 2]))
            depth = rows * _BAY_DEPTH + _AISLE
            gap = float(rng.uniform(0.3, 1.5))
            s = float(rng.uniform(s_lo, s_hi))
            outer = r.outer_left if side > 0 else r.outer_right
            u = outer + side * (gap + depth / 2)
            c = r.point(s, u)
            end = float(rng.choice([-1, 1]))
            dw_s = s + end * (length / 2 - 3.5)
            edge = r.edge_left if side > 0 else r.edge_right
            near_edge = outer + side * gap
            # The driveway joins the road to the lot's edge (near-row bays in front of it stay empty).
            du = abs(near_edge - edge)
            dc = r.point(dw_s, (near_edge + edge) / 2)
            lots.append(CarPark(centre=(float(c[0]), float(c[1])), yaw=r.angle, length=length, depth=depth, rows=rows,
                                driveway=(float(dc[0]), float(dc[1]), 6.0, du, r.angle)))
    if not lots:
        return []
    cen = np.array([lot.centre for lot in lots])
    size = np.array([[lot.length, lot.depth] for lot in lots])
    yaw = np.array([lot.yaw for lot in lots])
    ok = _clear_of_roads(world.roads, cen, size - 0.2, yaw, margin=0.0)
    ok &= _first_wins(rects_overlap(cen, size, yaw, cen, size, yaw, margin=2.0))
    return [lot for lot, k in zip(lots, ok) if k]


def _obstacles(world: World):
    """(centres, sizes, yaws) of car parks and their driveways (where scenery may not stand)."""
    cen, size, yaw = [], [], []
    for lot in world.carparks:
        cen.append(lot.centre)
        size.append((lot.length, lot.depth))
        yaw.append(lot.yaw)
        if lot.driveway is not None:
            cx, cy, ln, wd, yw = lot.driveway
            cen.append((cx, cy))
            size.append((ln, wd))
            yaw.append(yw)
    return np.array(cen).reshape(-1, 2), np.array(size).reshape(-1, 2), np.array(yaw)


def _sample_scenery(rng, world: World, centre, config: WorldConfig) -> Solids:
    b_cen, b_size, b_yaw, b_h, b_var = [], [], [], [], []
    t_cen, t_yaw = [], []
    for i, side, s_lo, s_hi in _road_sides(world, centre, config.scenery_radius):
        r = world.roads[i]
        outer = r.outer_left if side > 0 else r.outer_right
        built = rng.random() < config.building_density
        if built:
            style = rng.random()
            n = int((s_hi - s_lo) / 8) + 2
            widths = rng.uniform(9, 32, n)
            gaps = rng.uniform(0.0, 6.0, n) + (rng.random(n) < 0.12) * rng.uniform(10, 40, n)
            ends = s_lo + np.cumsum(widths + gaps)
            s = ends - widths / 2
            keep = ends < s_hi + 20
            s, widths = s[keep], widths[keep]
            m = len(s)
            setback = rng.uniform(0.5, 6.0, m) if style > 0.4 else np.full(m, rng.uniform(0.3, 2.0))
            depth = rng.uniform(10, 24, m)
            if style > 0.7:
                height = rng.uniform(12, 40, m)  # downtown
            elif style > 0.3:
                height = rng.uniform(6, 18, m)
            else:
                height = rng.uniform(3.5, 8, m)  # low-rise
            u = outer + side * (setback + depth / 2)
            b_cen.append(r.point(s, u))
            b_size.append(np.stack([widths, depth], -1))
            b_yaw.append(np.full(m, r.angle))
            b_h.append(height)
            b_var.append(rng.integers(0, 1000, m))
        rate = config.tree_rate * (0.35 if built else 1.0)
        n = rng.poisson(rate * (s_hi - s_lo) / 10)
        s = rng.uniform(s_lo, s_hi, n)
        u = outer + side * rng.uniform(0.9, 3.0 if built else 12.0, n)
        t_cen.append(r.point(s, u))
        t_yaw.append(rng.uniform(-math.pi, math.pi, n))
    obs_c, obs_s, obs_y = _obstacles(world)
    parts = []
    if b_cen:
        cen, size = np.concatenate(b_cen), np.concatenate(b_size)
        yaw, height, var = np.concatenate(b_yaw), np.concatenate(b_h), np.concatenate(b_var)
        ok = _clear_of_roads(world.roads, cen, size, yaw, margin=0.3)
        if len(obs_c):
            ok &= ~rects_overlap(cen, size, yaw, obs_c, obs_s, obs_y, margin=1.0).any(1)
        idx = np.nonzero(ok)[0]
        idx = idx[_first_wins(rects_overlap(cen[idx], size[idx], yaw[idx], cen[idx], size[idx], yaw[idx], 0.5))]
        cen, size, yaw, height, var = cen[idx], size[idx], yaw[idx], height[idx], var[idx]
        m = len(cen)
        facade = _FACADES[rng.integers(0, len(_FACADES), m)] * rng.uniform(0.85, 1.1, (m, 1)).astype(np.float32)
        roof = np.full((m, 3), 0.25, np.float32) * rng.uniform(0.7, 1.4, (m, 1)).astype(np.float32)
        parts.append(Solids(np.concatenate([cen, height[:, None] / 2], 1), np.concatenate([size, height[:, None]], 1),
                            yaw, np.full(m, KIND_INDEX["building"]), var, np.clip(facade, 0, 1), roof,
                            rng.integers(0, 2**31, m)))
        build_c, build_s, build_y = cen, size, yaw
    else:
        build_c, build_s, build_y = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    if t_cen:
        cen, yaw = np.concatenate(t_cen), np.concatenate(t_yaw)
        m = len(cen)
        crown = rng.uniform(2.5, 6.0, m)
        trunk_h = rng.uniform(2.4, 3.8, m)  # crowns start above head height (2.1 m or more)
        crown_h = crown * rng.uniform(0.8, 1.4, m)
        sq = np.stack([crown, crown], -1)
        ok = _clear_of_roads(world.roads, cen, np.full((m, 2), 0.8), yaw, margin=0.2)
        if len(obs_c):
            ok &= ~rects_overlap(cen, sq, yaw, obs_c, obs_s, obs_y, margin=0.3).any(1)
        if len(build_c):
            ok &= ~rects_overlap(cen, sq, yaw, build_c, build_s, build_y, margin=0.3).any(1)
        idx = np.nonzero(ok)[0]
        idx = idx[_first_wins(rects_overlap(cen[idx], sq[idx], yaw[idx], cen[idx], sq[idx], yaw[idx], 0.0))]
        cen, yaw, crown, trunk_h, crown_h = cen[idx], yaw[idx], crown[idx], trunk_h[idx], crown_h[idx]
        m = len(cen)
        tw = rng.uniform(0.25, 0.45, m)
        bark = np.array([0.30, 0.22, 0.15], np.float32) * rng.uniform(0.7, 1.2, (m, 1)).astype(np.float32)
        leaves = np.array([0.16, 0.30, 0.09], np.float32) * rng.uniform(0.7, 1.3, (m, 3)).astype(np.float32)
        seeds = rng.integers(0, 2**31, m)
        parts.append(Solids(np.concatenate([cen, (trunk_h / 2)[:, None]], 1), np.stack([tw, tw, trunk_h], -1), yaw,
                            np.full(m, KIND_INDEX["trunk"]), np.zeros(m, int), bark, bark, seeds))
        # The crown: two crossed boxes (a rounder silhouette than one).
        narrow = rng.uniform(0.6, 0.75, m)
        crown_z = (trunk_h + crown_h / 2 - 0.3)[:, None]
        parts.append(Solids(np.concatenate([cen, crown_z], 1), np.stack([crown, crown * narrow, crown_h], -1), yaw,
                            np.full(m, KIND_INDEX["canopy"]), np.zeros(m, int), leaves, leaves, seeds))
        parts.append(Solids(np.concatenate([cen, crown_z + 0.15 * crown_h[:, None]], 1),
                            np.stack([crown * narrow, crown, crown_h * 0.8], -1), yaw,
                            np.full(m, KIND_INDEX["canopy"]), np.zeros(m, int), leaves * 0.95, leaves, seeds + 1))
    return Solids.concat(parts)
