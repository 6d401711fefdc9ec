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
    "building", "trunk", "canopy",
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


def _albedo_of_kind(kinds, variants, faces, local, sizes, colour, colour2, seeds, detail):
    """:func:`box_albedo` for the points of one kind (arguments as there)."""
    P = len(kinds)
    colour = np.asarray(colour, np.float32).reshape(P, 3)
    colour2 = np.asarray(colour2, np.float32).reshape(P, 3)
    albedo = colour.copy()
    retro = np.zeros(P, np.float32)
    if P == 0:
        return albedo, retro
    half = sizes / 2
    yr = local[:, 1] / half[:, 1]  # [-1, 1] to the left
    zr = (local[:, 2] + half[:, 2]) / sizes[:, 2]  # [0, 1] from the bottom
    xr = local[:, 0] / half[:, 0]  # [-1, 1] along the heading
    xm = local[:, 0]
    zm = local[:, 2] + half[:, 2]
    side = (faces == 2) | (faces == 3)
    front, back, top = faces == 0, faces == 1, faces == 4
    ends = front | back
    # Along-face coordinate in metres (window grids, stripes, grain).
    along = np.where(side, local[:, 0], local[:, 1])
    if detail:
        albedo *= (1 + 0.1 * (value_noise(along * 3.0, local[:, 2] * 3.0, seeds) - 0.5))[:, None]
    K = KIND_INDEX

    def paint(mask, rgb, r=None):
        if np.any(mask):
            albedo[mask] = rgb if np.ndim(rgb) == 1 else rgb[mask]
            if r is not None:
                retro[mask] = r

    def lights(m, low, high):
        """Headlights, tail lights and number plates on the front / back faces of a vehicle part."""
        band = (zr > low) & (zr < high) & (np.abs(yr) > 0.6) & (np.abs(yr) < 0.93)
        paint(m & front & band, _HEADLIGHT, 0.9)
        paint(m & back & band, _TAILLIGHT, 0.9)
        paint(m & ends & (zr > low - 0.28) & (zr < low - 0.08) & (np.abs(yr) < 0.22), _PLATE, 1.0)

    # Vehicle bodies: darker sills, wheels on the sides, lights, dark underside.
    m = kinds == K["car_body"]
    if np.any(m):
        paint(m & (zr < 0.18), albedo * 0.45)
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (0.64, -0.64), 0.33), _TYRE)
        lights(m, 0.6, 0.8)
        paint(m & front & (zr < 0.45) & (np.abs(yr) < 0.55), albedo * 0.35)  # grille
    m = kinds == K["car_cabin"]
    if np.any(m):
        pillar = (np.abs(xr) > 0.86) | (np.abs(xr + 0.1) < 0.06)
        paint(m & side & (zr < 0.82) & ~pillar, _GLASS)
        paint(m & ends & (zr < 0.85) & (np.abs(yr) < 0.9), _GLASS)
    m = kinds == K["truck_cab"]
    if np.any(m):
        paint(m & side & (zr > 0.6) & (zr < 0.88) & (xr > -0.5), _GLASS)
        paint(m & front & (zr > 0.55) & (zr < 0.88) & (np.abs(yr) < 0.9), _GLASS)
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (0.1,), 0.48), _TYRE)
        lights(m, 0.3, 0.4)
        paint(m & (zr < 0.12), albedo * 0.4)
    m = kinds == K["truck_cargo"]
    if np.any(m):
        paint(m & side & (zr > 0.12) & (zr < 0.16), np.array([0.8, 0.2, 0.1], np.float32), 0.8)
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (-0.5, -0.8), 0.48), _TYRE)
        paint(m & back & (zr > 0.2) & (np.abs(yr) < 0.02), _DARK)  # door seam
        lights(m, 0.12, 0.2)
    m = kinds == K["bus"]
    if np.any(m):
        pillar = np.abs(((along + 0.6) % 1.4) - 0.7) < 0.08
        paint(m & side & (zr > 0.42) & (zr < 0.85) & (np.abs(xr) < 0.93) & ~pillar, _GLASS)
        paint(m & side & (zr > 0.3) & (zr < 0.36), colour2)
        paint(m & side & (faces == 3) & (xr > 0.75) & (zr < 0.85), _GLASS * 1.4)  # door (kerb side)
        paint(m & front & (zr > 0.3) & (zr < 0.9) & (np.abs(yr) < 0.9), _GLASS)
        paint(m & back & (zr > 0.55) & (zr < 0.85) & (np.abs(yr) < 0.8), _GLASS)
        paint(m & (zr < 0.1), albedo * 0.4)
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (0.62, -0.55), 0.5), _TYRE)
        lights(m, 0.14, 0.22)
    m = kinds == K["trailer"]
    if np.any(m):
        paint(m & side & (zr > 0.16) & (zr < 0.2), np.array([0.85, 0.2, 0.1], np.float32), 0.8)
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (-0.62, -0.8), 0.45), _TYRE)
        paint(m & (zr < 0.12), _DARK)
        paint(m & back & (zr > 0.2) & (np.abs(yr) < 0.02), _DARK)
        lights(m, 0.15, 0.22)
    m = kinds == K["cv_body"]
    if np.any(m):
        paint(m & side & _wheels(xm, zm, sizes[:, 0], (0.6, -0.6), 0.62), _TYRE)
        paint(m & (zr < 0.15), _DARK)
        paint(m & side & (zr > 0.8) & (zr < 0.9), np.array([0.1, 0.1, 0.1], np.float32))
        lights(m, 0.6, 0.75)
    m = kinds == K["cv_cab"]
    if np.any(m):
        paint(m & (side | ends) & (zr > 0.3) & (zr < 0.85) & (np.abs(xr) < 0.85) & (np.abs(yr) < 0.85), _GLASS)
    m = kinds == K["cv_boom"]
    if np.any(m):
        stripe = ((along + local[:, 2]) % 0.8) < 0.4
        paint(m & stripe, _DARK)
    m = kinds == K["barrier"]
    if np.any(m):
        striped = variants == 0
        stripe = ((local[:, 1] + local[:, 2] * 1.0) % 1.0) < 0.5
        paint(m & striped & stripe & ~top, np.array([0.92, 0.92, 0.9], np.float32), 0.9)
        paint(m & striped & (zr < 0.1), _DARK)
        paint(m & ~striped & (zr > 0.85), albedo * 0.85)
        paint(m & (variants == 2) & side & (zr > 0.6) & (zr < 0.75), np.array([0.9, 0.9, 0.9], np.float32), 1.0)
    m = kinds == K["cycle_frame"]
    if np.any(m):
        wheel = _wheels(xm, zm, sizes[:, 0], (0.62, -0.62), np.minimum(0.34, sizes[:, 2] * 0.45))
        paint(m & ~wheel & (zr < 0.6), albedo * 0.5)
        paint(m & wheel, _TYRE)
        paint(m & back & (zr > 0.5) & (zr < 0.7) & (np.abs(yr) < 0.5), _TAILLIGHT, 0.9)
        paint(m & front & (zr > 0.6) & (zr < 0.8) & (np.abs(yr) < 0.5), _HEADLIGHT, 0.9)
    m = kinds == K["handlebar"]
    if np.any(m):
        paint(m, _DARK * 2)
    m = kinds == K["rider"]
    if np.any(m):
        paint(m, colour2)
    m = kinds == K["head"]
    if np.any(m):
        paint(m, _SKIN)
        paint(m & (top | back | (side & (xr < 0.2)) | (zr > 0.7)), _HAIR)
        paint(m & (variants % 4 == 1), np.array([0.85, 0.85, 0.82], np.float32))  # helmet
    m = kinds == K["ped_legs"]
    if np.any(m):
        paint(m, colour2)
        paint(m & (zr < 0.08), _DARK)  # shoes
        paint(m & (side | ends) & (np.abs(np.where(side, xr, yr)) < 0.12) & (zr > 0.1), colour2 * 0.6)  # gap
    m = kinds == K["ped_torso"]
    if np.any(m):
        paint(m & (zr < 0.1) & ((variants % 3) == 0), colour2 * 0.5)  # belt
        paint(m & side & (zr < 0.8), albedo * 0.85)  # arms in shadow-ish tone
        paint(m & back & ((variants % 5) == 2) & (zr > 0.2) & (np.abs(yr) < 0.6), np.array([0.1, 0.1, 0.12],
                                                                                         np.float32))  # backpack
    m = kinds == K["cone_base"]
    if np.any(m):
        paint(m, _DARK)
    m = kinds == K["cone_body"]
    if np.any(m):
        paint(m & (((zr > 0.5) & (zr < 0.7)) | ((zr > 0.22) & (zr < 0.35))), np.array([0.95, 0.95, 0.95],
                                                                                      np.float32), 1.0)

    m = kinds == K["building"]
    if np.any(m):
        # Windows on a grid of floors (3.2 m) and bays (2.8 m, phase per instance) on the walls.
        walls = ~top & (faces != 5)
        phase = (seeds % 97).astype(np.float32) * 0.03
        fz = zm % 3.2
        fa = (along + phase) % 2.8
        ground_floor = zm < 3.2
        window = walls & ~ground_floor & (fz > 0.9) & (fz < 2.4) & (fa > 0.6) & (fa < 2.2)
        cell_a, cell_z = np.floor((along + phase) / 2.8), np.floor(zm / 3.2)
        lit = hash01(cell_a, cell_z, seeds) > 0.85
        glass = _GLASS + (hash01(cell_a, cell_z, seeds + 7) * 0.15)[:, None]
        paint(m & window & ~lit, glass)
        paint(m & window & lit, np.array([0.55, 0.5, 0.35], np.float32))
        shop = walls & ground_floor & (zm > 0.4) & (zm < 2.6) & (((along + phase) % 6.0) > 1.0)
        paint(m & shop & (variants % 2 == 0), glass * 1.3)
        paint(m & walls & (zm < 0.4), albedo * 0.6)
        paint(m & walls & (np.abs(zm - 3.2) < 0.15) & (variants % 3 == 0), albedo * 0.7)  # cornice
        paint(m & top, colour2)

    m = kinds == K["canopy"]
    if np.any(m):
        leaf = fbm(local[:, 0] * 2 + local[:, 2], local[:, 1] * 2 - local[:, 2], seeds, (1.5, 0.6, 0.25))
        albedo[m] = colour[m] * (1 + 1.2 * leaf[m])[:, None]
    m = kinds == K["trunk"]
    if np.any(m):
        bark = fbm(along * 8, local[:, 2] * 2, seeds, (1.0, 0.3))
        albedo[m] = colour[m] * (1 + 1.0 * bark[m])[:, None]
    np.clip(albedo, 0.0, 1.0, out=albedo)
    return albedo, retro
