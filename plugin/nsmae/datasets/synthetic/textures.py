"""Procedural textures of the synthetic world: hash noise, and the albedo of every kind of box surface.

Everything here is a pure function of coordinates (and per-instance seeds), so a
surface point has the same colour in every camera, frame and process. Colours
are linear RGB albedos in [0, 1]; the camera applies light and writes sRGB-ish
8-bit values. ``retro`` is an extra lidar reflectivity in [0, 1] for
retro-reflective paint (markings, cone bands, lights, number plates).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "KINDS", "KIND_INDEX", "SCENERY_KINDS", "hash01", "value_noise", "fbm", "box_albedo", "luminance",
]

#: Every kind of box surface the sensors see: the parts objects are built of (see
#: :data:`.objects.PARTS`), then unlabelled scenery.
KINDS = (
    "car_body", "car_cabin", "truck_cab", "truck_cargo", "bus", "trailer", "cv_body", "cv_cab", "cv_boom",
    "barrier", "cycle_frame", "handlebar", "rider", "head", "ped_legs", "ped_torso", "cone_base", "cone_body",
    "roof_unit", "tow_bar", "building", "trunk", "canopy",
)
KIND_INDEX = {name: i for i, name in enumerate(KINDS)}
#: Kinds that are scenery (never labelled).
SCENERY_KINDS = ("building", "trunk", "canopy")

_M1, _M2, _M3, _M4 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F), np.uint32(0x5BD1E995)


def hash01(ix: np.ndarray, iy: np.ndarray, seed) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) of integer lattice points (any broadcastable shapes)."""
    with np.errstate(over="ignore"):
        h = (np.asarray(ix).astype(np.int64).astype(np.uint32) * _M1) ^ (
            np.asarray(iy).astype(np.int64).astype(np.uint32) * _M2
        ) ^ (np.asarray(seed).astype(np.int64).astype(np.uint32) * _M3)
        h ^= h >> np.uint32(13)
        h *= _M4
        h ^= h >> np.uint32(15)
        h *= _M1
        h ^= h >> np.uint32(16)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def value_noise(x: np.ndarray, y: np.ndarray, seed) -> np.ndarray:
    """Smooth value noise in [0, 1) with unit lattice spacing (bilinear with a smoothstep fade)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    tx = tx * tx * (3 - 2 * tx)
    ty = ty * ty * (3 - 2 * ty)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    a = hash01(ix, iy, seed)
    b = hash01(ix + 1, iy, seed)
    c = hash01(ix, iy + 1, seed)
    d = hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * tx) * (1 - ty) + (c + (d - c) * tx) * ty


def fbm(x: np.ndarray, y: np.ndarray, seed, scales, footprint=None) -> np.ndarray:
    """Sum of value-noise octaves, zero-mean, roughly in [-0.5, 0.5].

    Args:
        x, y: coordinates in metres.
        scales: the lattice spacing of each octave in metres, coarsest first.
        footprint: optional (P,) size of a pixel on the surface in metres; an octave
            finer than the pixel fades out instead of aliasing into noise.
    """
    total = np.zeros(np.shape(x), np.float32)
    norm = 0.0
    for k, scale in enumerate(scales):
        amp = 0.5 ** k
        n = value_noise(x / scale, y / scale, np.asarray(seed) + 101 * k) - 0.5
        if footprint is not None:
            n = n * np.clip(2.0 - 2.0 * footprint / scale, 0.0, 1.0).astype(np.float32)
        total += amp * n
        norm += amp
    return total / np.float32(norm)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) -> (...) Rec. 709 luminance."""
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def _rect(a, lo_a, hi_a, b, lo_b, hi_b):
    return (a >= lo_a) & (a <= hi_a) & (b >= lo_b) & (b <= hi_b)


def _wheels(x, z, length, axles, radius):
    """Mask of wheel discs on a side face: ``x`` metres along the box from its centre, ``z`` metres above its bottom."""
    inside = np.zeros(x.shape, bool)
    for ax in axles:
        inside |= (x - ax * length / 2) ** 2 + (z - radius) ** 2 < radius**2
    return inside


_GLASS = np.array([0.10, 0.13, 0.17], np.float32)
_TYRE = np.array([0.04, 0.04, 0.045], np.float32)
_HEADLIGHT = np.array([0.95, 0.95, 0.88], np.float32)
_TAILLIGHT = np.array([0.75, 0.06, 0.05], np.float32)
_PLATE = np.array([0.92, 0.92, 0.88], np.float32)
_DARK = np.array([0.07, 0.07, 0.08], np.float32)
_SKIN = np.array([0.76, 0.57, 0.45], np.float32)
_HAIR = np.array([0.12, 0.08, 0.06], np.float32)


def box_albedo(kinds, variants, faces, local, sizes, colour, colour2, seeds, detail: bool = True):
    """Albedo and retro-reflectivity of points on box surfaces.

    Args:
        kinds: (P,) int index into :data:`KINDS` (the part or scenery kind of the box hit).
        variants: (P,) int per-instance style (barrier style, building style, ...).
        faces: (P,) int face hit: 0 +x (front), 1 -x (back), 2 +y (left), 3 -y (right), 4 top, 5 bottom.
        local: (P, 3) hit point in the box frame (metres, origin at the box centre).
        sizes: (P, 3) box size (dx, dy, dz).
        colour, colour2: (P, 3) primary and secondary albedo of the instance.
        seeds: (P,) int per-instance texture seed.
        detail: add the fine surface grain (cameras); the lidar skips it.

    Returns:
        albedo (P, 3) float32 in [0, 1], retro (P,) float32 in [0, 1].
    """
    P = len(kinds)
    albedo = np.asarray(colour, np.float32).reshape(P, 3).copy()
    retro = np.zeros(P, np.float32)
    kinds = np.asarray(kinds)
    # One pass per kind over its own points (a handful of kinds; no per-point work is wasted on the others).
    for k in np.unique(kinds):
        i = np.flatnonzero(kinds == k)
        albedo[i], retro[i] = _albedo_of_kind(kinds[i], variants[i], faces[i], local[i], sizes[i], colour[i],
                                              colour2[i], seeds[i], detail)
    return albedo, retro


class _Surface:
    """The points of one :func:`box_albedo` call being painted: face coordinates, and albedo / retro (in place).

    ``xr`` / ``yr`` are in [-1, 1] along the heading / to the left, ``zr`` in [0, 1] from the bottom; ``xm``,
    ``zm`` the same in metres (``zm`` from the bottom); ``along`` metres along the face hit (window grids,
    stripes, grain).
    """

    def __init__(self, kinds, variants, faces, local, sizes, colour, colour2, seeds, albedo, retro):
        self.kinds, self.variants, self.local, self.sizes, self.seeds = kinds, variants, local, sizes, seeds
        self.colour, self.colour2, self.albedo, self.retro = colour, colour2, albedo, retro
        half = sizes / 2
        self.yr = local[:, 1] / half[:, 1]  # [-1, 1] to the left
        self.zr = (local[:, 2] + half[:, 2]) / sizes[:, 2]  # [0, 1] from the bottom
        self.xr = local[:, 0] / half[:, 0]  # [-1, 1] along the heading
        self.xm = local[:, 0]
        self.zm = local[:, 2] + half[:, 2]
        self.faces = faces
        self.side = (faces == 2) | (faces == 3)
        self.front, self.back, self.top = faces == 0, faces == 1, faces == 4
        self.ends = self.front | self.back
        self.along = np.where(self.side, local[:, 0], local[:, 1])

    def paint(self, mask, rgb, r=None):
        if np.any(mask):
            self.albedo[mask] = rgb if np.ndim(rgb) == 1 else rgb[mask]
            if r is not None:
                self.retro[mask] = r

    def lights(self, m, low, high):
        """Headlights, tail lights and number plates on the front / back faces of a vehicle part."""
        zr, yr = self.zr, self.yr
        band = (zr > low) & (zr < high) & (np.abs(yr) > 0.6) & (np.abs(yr) < 0.93)
        self.paint(m & self.front & band, _HEADLIGHT, 0.9)
        self.paint(m & self.back & band, _TAILLIGHT, 0.9)
        self.paint(m & self.ends & (zr > low - 0.28) & (zr < low - 0.08) & (np.abs(yr) < 0.22), _PLATE, 1.0)

    def wheels(self, axles, radius):
        return self.side & _wheels(self.xm, self.zm, self.sizes[:, 0], axles, radius)


def _albedo_of_kind(kinds, variants, faces, local, sizes, colour, colour2, seeds, detail):
    """:func:`box_albedo` for the points of one kind (arguments as there)."""
    P = len(kinds)
    colour = np.asarray(colour, np.float32).reshape(P, 3)
    colour2 = np.asarray(colour2, np.float32).reshape(P, 3)
    albedo = colour.copy()
    retro = np.zeros(P, np.float32)
    if P == 0:
        return albedo, retro
    s = _Surface(kinds, variants, faces, local, sizes, colour, colour2, seeds, albedo, retro)
    if detail:
        albedo *= (1 + 0.1 * (value_noise(s.along * 3.0, local[:, 2] * 3.0, seeds) - 0.5))[:, None]
    for k in np.unique(kinds):
        _PAINTERS[KINDS[k]](s, kinds == k)
    np.clip(albedo, 0.0, 1.0, out=albedo)
    return albedo, retro


# ------------------------------------------------------------------ vehicles
def _car_body(s: _Surface, m):
    """Darker sills, wheels on the sides, lights, a grille."""
    zr, yr = s.zr, s.yr
    s.paint(m & (zr < 0.18), s.albedo * 0.45)
    s.paint(m & s.wheels((0.64, -0.64), 0.33), _TYRE)
    s.lights(m, 0.6, 0.8)
    s.paint(m & s.front & (zr < 0.45) & (np.abs(yr) < 0.55), s.albedo * 0.35)  # grille


def _car_cabin(s: _Surface, m):
    pillar = (np.abs(s.xr) > 0.86) | (np.abs(s.xr + 0.1) < 0.06)
    s.paint(m & s.side & (s.zr < 0.82) & ~pillar, _GLASS)
    s.paint(m & s.ends & (s.zr < 0.85) & (np.abs(s.yr) < 0.9), _GLASS)


def _truck_cab(s: _Surface, m):
    zr = s.zr
    s.paint(m & s.side & (zr > 0.6) & (zr < 0.88) & (s.xr > -0.5), _GLASS)
    s.paint(m & s.front & (zr > 0.55) & (zr < 0.88) & (np.abs(s.yr) < 0.9), _GLASS)
    s.paint(m & s.wheels((0.1,), 0.48), _TYRE)
    s.lights(m, 0.3, 0.4)
    s.paint(m & (zr < 0.12), s.albedo * 0.4)


def _truck_cargo(s: _Surface, m):
    zr = s.zr
    s.paint(m & s.side & (zr > 0.12) & (zr < 0.16), np.array([0.8, 0.2, 0.1], np.float32), 0.8)
    s.paint(m & s.wheels((-0.5, -0.8), 0.48), _TYRE)
    s.paint(m & s.back & (zr > 0.2) & (np.abs(s.yr) < 0.02), _DARK)  # door seam
    s.lights(m, 0.12, 0.2)


def _bus(s: _Surface, m):
    zr, xr, yr, side = s.zr, s.xr, s.yr, s.side
    pillar = np.abs(((s.along + 0.6) % 1.4) - 0.7) < 0.08
    s.paint(m & side & (zr > 0.42) & (zr < 0.85) & (np.abs(xr) < 0.93) & ~pillar, _GLASS)
    s.paint(m & side & (zr > 0.3) & (zr < 0.36), s.colour2)
    s.paint(m & side & (s.faces == 3) & (xr > 0.75) & (zr < 0.85), _GLASS * 1.4)  # door (kerb side)
    s.paint(m & s.front & (zr > 0.3) & (zr < 0.9) & (np.abs(yr) < 0.9), _GLASS)
    s.paint(m & s.back & (zr > 0.55) & (zr < 0.85) & (np.abs(yr) < 0.8), _GLASS)
    s.paint(m & (zr < 0.1), s.albedo * 0.4)
    s.paint(m & s.wheels((0.62, -0.55), 0.5), _TYRE)
    s.lights(m, 0.14, 0.22)


def _trailer(s: _Surface, m):
    zr = s.zr
    s.paint(m & s.side & (zr > 0.16) & (zr < 0.2), np.array([0.85, 0.2, 0.1], np.float32), 0.8)
    s.paint(m & s.wheels((-0.62, -0.8), 0.45), _TYRE)
    s.paint(m & (zr < 0.12), _DARK)
    s.paint(m & s.back & (zr > 0.2) & (np.abs(s.yr) < 0.02), _DARK)
    s.lights(m, 0.15, 0.22)


def _cv_body(s: _Surface, m):
    zr = s.zr
    s.paint(m & s.wheels((0.6, -0.6), 0.62), _TYRE)
    s.paint(m & (zr < 0.15), _DARK)
    s.paint(m & s.side & (zr > 0.8) & (zr < 0.9), np.array([0.1, 0.1, 0.1], np.float32))
    s.lights(m, 0.6, 0.75)


def _cv_cab(s: _Surface, m):
    zr = s.zr
    s.paint(m & (s.side | s.ends) & (zr > 0.3) & (zr < 0.85) & (np.abs(s.xr) < 0.85) & (np.abs(s.yr) < 0.85),
            _GLASS)


def _cv_boom(s: _Surface, m):
    stripe = ((s.along + s.local[:, 2]) % 0.8) < 0.4
    s.paint(m & stripe, _DARK)


def _roof_unit(s: _Surface, m):
    """A bus's air-conditioning unit: light grey, darker vents on the sides."""
    s.paint(m, np.array([0.72, 0.72, 0.7], np.float32))
    s.paint(m & s.side & (np.abs(((s.along + 0.3) % 0.6) - 0.3) < 0.1), _DARK * 3)


# ------------------------------------------------------------ road furniture, cycles, people
def _barrier(s: _Surface, m):
    zr, variants = s.zr, s.variants
    striped = variants == 0
    stripe = ((s.local[:, 1] + s.local[:, 2] * 1.0) % 1.0) < 0.5
    s.paint(m & striped & stripe & ~s.top, np.array([0.92, 0.92, 0.9], np.float32), 0.9)
    s.paint(m & striped & (zr < 0.1), _DARK)
    s.paint(m & ~striped & (zr > 0.85), s.albedo * 0.85)
    s.paint(m & (variants == 2) & s.side & (zr > 0.6) & (zr < 0.75), np.array([0.9, 0.9, 0.9], np.float32), 1.0)


def _cycle_frame(s: _Surface, m):
    zr, yr = s.zr, s.yr
    wheel = _wheels(s.xm, s.zm, s.sizes[:, 0], (0.62, -0.62), np.minimum(0.34, s.sizes[:, 2] * 0.45))
    s.paint(m & ~wheel & (zr < 0.6), s.albedo * 0.5)
    s.paint(m & wheel, _TYRE)
    s.paint(m & s.back & (zr > 0.5) & (zr < 0.7) & (np.abs(yr) < 0.5), _TAILLIGHT, 0.9)
    s.paint(m & s.front & (zr > 0.6) & (zr < 0.8) & (np.abs(yr) < 0.5), _HEADLIGHT, 0.9)


def _handlebar(s: _Surface, m):
    s.paint(m, _DARK * 2)


def _rider(s: _Surface, m):
    s.paint(m, s.colour2)


def _head(s: _Surface, m):
    s.paint(m, _SKIN)
    s.paint(m & (s.top | s.back | (s.side & (s.xr < 0.2)) | (s.zr > 0.7)), _HAIR)
    s.paint(m & (s.variants % 4 == 1), np.array([0.85, 0.85, 0.82], np.float32))  # helmet


def _ped_legs(s: _Surface, m):
    zr, side = s.zr, s.side
    s.paint(m, s.colour2)
    s.paint(m & (zr < 0.08), _DARK)  # shoes
    s.paint(m & (side | s.ends) & (np.abs(np.where(side, s.xr, s.yr)) < 0.12) & (zr > 0.1), s.colour2 * 0.6)  # gap


def _ped_torso(s: _Surface, m):
    zr, variants = s.zr, s.variants
    s.paint(m & (zr < 0.1) & ((variants % 3) == 0), s.colour2 * 0.5)  # belt
    s.paint(m & s.side & (zr < 0.8), s.albedo * 0.85)  # arms in shadow-ish tone
    s.paint(m & s.back & ((variants % 5) == 2) & (zr > 0.2) & (np.abs(s.yr) < 0.6),
            np.array([0.1, 0.1, 0.12], np.float32))  # backpack


def _dark(s: _Surface, m):
    """Plain near-black parts: a cone's base, a trailer's tow bar."""
    s.paint(m, _DARK)


def _cone_body(s: _Surface, m):
    zr = s.zr
    s.paint(m & (((zr > 0.5) & (zr < 0.7)) | ((zr > 0.22) & (zr < 0.35))), np.array([0.95, 0.95, 0.95], np.float32),
            1.0)


# ------------------------------------------------------------------ scenery
def _building(s: _Surface, m):
    """Windows on a grid of floors (3.2 m) and bays (2.8 m, phase per instance) on the walls; shops, a cornice."""
    zm, along, seeds, variants = s.zm, s.along, s.seeds, s.variants
    walls = ~s.top & (s.faces != 5)
    phase = (seeds % 97).astype(np.float32) * 0.03
    fz = zm % 3.2
    fa = (along + phase) % 2.8
    ground_floor = zm < 3.2
    window = walls & ~ground_floor & (fz > 0.9) & (fz < 2.4) & (fa > 0.6) & (fa < 2.2)
    cell_a, cell_z = np.floor((along + phase) / 2.8), np.floor(zm / 3.2)
    lit = hash01(cell_a, cell_z, seeds) > 0.85
    glass = _GLASS + (hash01(cell_a, cell_z, seeds + 7) * 0.15)[:, None]
    s.paint(m & window & ~lit, glass)
    s.paint(m & window & lit, np.array([0.55, 0.5, 0.35], np.float32))
    shop = walls & ground_floor & (zm > 0.4) & (zm < 2.6) & (((along + phase) % 6.0) > 1.0)
    s.paint(m & shop & (variants % 2 == 0), glass * 1.3)
    s.paint(m & walls & (zm < 0.4), s.albedo * 0.6)
    s.paint(m & walls & (np.abs(zm - 3.2) < 0.15) & (variants % 3 == 0), s.albedo * 0.7)  # cornice
    s.paint(m & s.top, s.colour2)


def _canopy(s: _Surface, m):
    local = s.local
    leaf = fbm(local[:, 0] * 2 + local[:, 2], local[:, 1] * 2 - local[:, 2], s.seeds, (1.5, 0.6, 0.25))
    s.albedo[m] = s.colour[m] * (1 + 1.2 * leaf[m])[:, None]


def _trunk(s: _Surface, m):
    bark = fbm(s.along * 8, s.local[:, 2] * 2, s.seeds, (1.0, 0.3))
    s.albedo[m] = s.colour[m] * (1 + 1.0 * bark[m])[:, None]


#: The painter of each kind in :data:`KINDS`: ``painter(surface, mask)`` paints the masked points in place.
_PAINTERS = {
    "car_body": _car_body, "car_cabin": _car_cabin, "truck_cab": _truck_cab, "truck_cargo": _truck_cargo,
    "bus": _bus, "trailer": _trailer, "cv_body": _cv_body, "cv_cab": _cv_cab, "cv_boom": _cv_boom,
    "barrier": _barrier, "cycle_frame": _cycle_frame, "handlebar": _handlebar, "rider": _rider, "head": _head,
    "ped_legs": _ped_legs, "ped_torso": _ped_torso, "cone_base": _dark, "cone_body": _cone_body,
    "roof_unit": _roof_unit, "tow_bar": _dark, "building": _building, "trunk": _trunk, "canopy": _canopy,
}
