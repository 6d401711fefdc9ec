"""Cameras and a spinning lidar that see the synthetic world by vectorised ray casting.

Both sensors cast rays against the ground plane (z = 0, with the map-layer
materials of :class:`~.world.World`) and against upright oriented boxes
(:class:`~.geometry.Solids`: scenery and objects). The nearest hit wins, so
occlusion is the same in both sensors.

The box test is the slab test in each box's frame, vectorised over (ray, box)
pairs. Pairs are not all rays x all boxes: each sensor's rays lie on a 2-D grid
(camera pixels; lidar beams x azimuth steps), every box is projected to a
conservative rectangle of that grid (the near-plane-clipped corner projection
for cameras; azimuth and elevation bounds for the lidar) and only the grid
cells inside the rectangle are tested. Pairs are processed in chunks, so memory
stays bounded whatever the box count.

Rays from the camera go through pixel centres at integer coordinates (OpenCV:
pixel ``(row i, col j)`` is ``u = j, v = i``), so ``round(K @ p / z)`` finds the
pixel a point ``p`` projects to. Camera ``t`` is the z-depth; lidar ``t`` the range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nsmae.datasets.synthetic.geometry import Solids, pose_matrix
from nsmae.datasets.synthetic.textures import box_albedo, luminance
from nsmae.datasets.synthetic.world import World
from nsmae.errors import ConfigError
from nsmae.structures import NUSCENES_CAMERAS

__all__ = [
    "CameraSpec", "Camera", "NUSCENES_RIG", "make_rig", "LidarSpec", "cast_rays", "render_camera", "scan_lidar",
    "HIT_SKY", "HIT_GROUND",
]

#: Hit-buffer codes (box hits are the box index, >= 0).
HIT_SKY, HIT_GROUND = -1, -2
_CHUNK = 1 << 17  # (ray, box) pairs per chunk
_NEAR = 0.05  # camera near plane, metres


@dataclass(frozen=True)
class CameraSpec:
    """A camera of the rig: name, yaw of its optical axis in the ego frame, mounting position, field of view."""

    name: str
    yaw_deg: float
    position: tuple[float, float, float]
    hfov_deg: float = 70.0
    pitch_deg: float = 0.0


#: The nuScenes rig (positions and yaws rounded from the nuScenes calibration; CAM_BACK is the wide one).
NUSCENES_RIG = (
    CameraSpec("CAM_FRONT", 0.0, (1.70, 0.02, 1.51), 70.0),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.50), 70.0),
    CameraSpec("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 70.0),
    CameraSpec("CAM_BACK", 180.0, (0.03, 0.00, 1.58), 110.0),
    CameraSpec("CAM_BACK_LEFT", 110.0, (1.04, 0.48, 1.59), 70.0),
    CameraSpec("CAM_BACK_RIGHT", -110.0, (1.02, -0.48, 1.56), 70.0),
)
assert tuple(c.name for c in NUSCENES_RIG) == NUSCENES_CAMERAS


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: ``K`` (3x3), ``cam2ego`` (4x4, OpenCV camera axes), image ``height`` x ``width``."""

    name: str
    K: np.ndarray
    cam2ego: np.ndarray
    height: int
    width: int


def make_rig(cameras=6, image_size=(128, 352), principal_y: float = 0.4) -> list[Camera]:
    """Calibrated cameras of a rig.

    Args:
        cameras: a count (the first ``n`` of the nuScenes rig, 1 to 6) or a sequence of :class:`CameraSpec`.
        image_size: ``(H, W)`` pixels.
        principal_y: row of the principal point as a fraction of the height (the horizon of a level
            camera): 0.4 keeps more of the image on the ground than on the sky.
    """
    if isinstance(cameras, int):
        if not 1 <= cameras <= len(NUSCENES_RIG):
            raise ConfigError(f"cameras: expected a count in [1, {len(NUSCENES_RIG)}] (the nuScenes rig), "
                              f"got {cameras}; pass CameraSpec objects for other rigs")
        specs = NUSCENES_RIG[:cameras]
    else:
        specs = tuple(cameras)
    H, W = (int(v) for v in image_size)
    if H < 2 or W < 2:
        raise ConfigError(f"image_size: expected (H, W) of at least 2 x 2 pixels, got {tuple(image_size)}")
    rig = []
    for spec in specs:
        fx = (W / 2) / math.tan(math.radians(spec.hfov_deg) / 2)
        K = np.array([[fx, 0.0, (W - 1) / 2], [0.0, fx, principal_y * (H - 1)], [0.0, 0.0, 1.0]])
        yaw, pitch = math.radians(spec.yaw_deg), math.radians(spec.pitch_deg)
        z = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        x = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        y = np.cross(z, x)
        cam2ego = np.eye(4)
        cam2ego[:3, :3] = np.stack([x, y, z], axis=1)
        cam2ego[:3, 3] = spec.position
        rig.append(Camera(spec.name, K, cam2ego, H, W))
    return rig


@dataclass(frozen=True)
class LidarSpec:
    """A spinning lidar (defaults: a nuScenes-like 32-beam HDL-32E at 20 Hz).

    Args:
        beams: number of lasers, evenly spaced over ``fov_deg`` (ring 0 is the lowest).
        fov_deg: (lowest, highest) elevation in degrees.
        azimuth_res_deg: azimuth step; one sweep has ``round(360 / azimuth_res_deg)`` firings per beam.
        max_range, min_range: returns outside [min_range, max_range] metres are dropped.
        position: mounting point in the ego frame (the lidar frame is the ego frame translated there).
        range_noise: Gaussian range noise (metres, 1 sigma); dropout: probability a return is lost;
        intensity_noise: Gaussian intensity noise.
    """

    beams: int = 32
    fov_deg: tuple[float, float] = (-30.67, 10.67)
    azimuth_res_deg: float = 0.4
    max_range: float = 70.0
    min_range: float = 1.0
    position: tuple[float, float, float] = (0.94, 0.0, 1.84)
    range_noise: float = 0.02
    dropout: float = 0.05
    intensity_noise: float = 0.02

    @property
    def elevations(self) -> np.ndarray:
        return np.radians(np.linspace(self.fov_deg[0], self.fov_deg[1], self.beams))

    @property
    def columns(self) -> int:
        return int(round(360.0 / self.azimuth_res_deg))

    @property
    def azimuths(self) -> np.ndarray:
        """(A,) azimuth of each firing column, from -pi (behind) counter-clockwise."""
        return -math.pi + np.arange(self.columns) * (2 * math.pi / self.columns)

    @property
    def lidar2ego(self) -> np.ndarray:
        return pose_matrix(*self.position, 0.0)


# --------------------------------------------------------------------------- ray casting
def _local_origin(origin: np.ndarray, solids: Solids) -> np.ndarray:
    """(M, 3) a shared ray origin expressed in each box's frame."""
    rel = origin[None, :] - solids.centers
    c, s = np.cos(solids.yaws), np.sin(solids.yaws)
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)


def _slab(o_loc, d, cos_b, sin_b, half):
    """Entry and exit distances (P,), (P,) of rays against boxes; entry inf where the ray misses.

    Args:
        o_loc: 3 arrays (P,): ray origins in each pair's box frame.
        d: 3 arrays (P,): ray directions in the world frame (rotated into the box frame here).
        cos_b, sin_b: (P,) the box yaws; half: 3 arrays (P,) half sizes.

    Components are separate 1-D arrays: elementwise NumPy is several times faster than reducing
    over a trailing axis of length 3.
    """
    dl = (cos_b * d[0] + sin_b * d[1], -sin_b * d[0] + cos_b * d[1], d[2])
    tiny = 1e-12
    t_near = t_far = None
    for o, dd, h in zip(o_loc, dl, half):
        dd = np.where(np.abs(dd) < tiny, tiny, dd)
        inv = 1.0 / dd
        a = (-h - o) * inv
        b = (h - o) * inv
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        t_near = lo if t_near is None else np.maximum(t_near, lo)
        t_far = hi if t_far is None else np.minimum(t_far, hi)
    return np.where(t_near <= t_far, t_near, np.inf), t_far


def _rect_pairs(r0, r1, c0, c1, n_cols: int, wrap: bool):
    """Chunks of (box, ray) pairs covering, for each box b, grid rows r0[b]..r1[b] x cols c0[b]..c1[b].

    Yields ``(box_ids, ray_ids)`` arrays of at most about ``_CHUNK`` pairs (a single box may exceed it).
    ``ray = row * n_cols + col``; with ``wrap`` the columns wrap around (lidar azimuth).
    """
    h = np.maximum(r1 - r0 + 1, 0)
    w = np.maximum(c1 - c0 + 1, 0)
    counts = h * w
    boxes = np.nonzero(counts)[0]
    if len(boxes) == 0:
        return
    group = (np.cumsum(counts[boxes]) - 1) // _CHUNK
    splits = np.concatenate([[0], np.flatnonzero(np.diff(group)) + 1, [len(boxes)]])
    for start, stop in zip(splits[:-1], splits[1:]):
        sel = boxes[start:stop]
        cnt = counts[sel]
        box = np.repeat(sel, cnt)
        first = np.cumsum(cnt) - cnt
        local = np.arange(int(cnt.sum())) - np.repeat(first, cnt)
        wb = w[box]
        row = r0[box] + local // wb
        col = c0[box] + local % wb
        if wrap:
            col %= n_cols
        yield box, row * n_cols + col


def cast_rays(origin, dirs, solids: Solids, pairs, t_best, t_min: float = 0.0, dtype=np.float64):
    """Nearest box hit per ray among candidate pairs.

    Args:
        origin: (3,) shared ray origin (global frame).
        dirs: (R, 3) ray directions (not necessarily unit: ``t`` is in units of ``|dir|``).
        solids: the M boxes.
        pairs: iterable of ``(box_ids, ray_ids)`` chunks.
        t_best: (R,) the distance to beat (ground hit or the far limit; inf for none); not modified.
        t_min: hits nearer than this are ignored (rays starting inside a box ignore that box).
        dtype: precision of the slab tests (float32 halves the memory traffic of camera rays).

    Returns:
        ``(t, box)``: (R,) nearest distance and (R,) box index, -1 where no box beats ``t_best``.
    """
    origin = np.asarray(origin, np.float64)
    t = np.array(t_best, np.float64, copy=True)
    box_best = np.full(len(t), -1, np.int64)
    if len(solids) == 0:
        return t, box_best
    o_loc = _local_origin(origin, solids).T.astype(dtype)  # (3, M)
    cos_b, sin_b = np.cos(solids.yaws).astype(dtype), np.sin(solids.yaws).astype(dtype)
    half = (solids.sizes / 2).T.astype(dtype)  # (3, M)
    dirs = np.ascontiguousarray(np.asarray(dirs).T, dtype)  # (3, R)
    hit_r, hit_b, hit_t = [], [], []
    for b, r in pairs:
        tn, _ = _slab(o_loc[:, b], dirs[:, r], cos_b[b], sin_b[b], half[:, b])
        ok = (tn > t_min) & (tn < t[r])
        if np.any(ok):
            rr, bb, tt = r[ok], b[ok], tn[ok]
            np.minimum.at(t, rr, tt)
            hit_r.append(rr)
            hit_b.append(bb)
            hit_t.append(tt)
    if hit_r:
        rr, bb, tt = np.concatenate(hit_r), np.concatenate(hit_b), np.concatenate(hit_t)
        win = tt == t[rr]
        box_best[rr[win]] = bb[win]
    return t, box_best


def _any_hit(origins, dirs, solids: Solids, pairs, skip_box=None, dtype=np.float32) -> np.ndarray:
    """(R,) whether each ray (own origin, own direction) hits any box of its candidate pairs at t > 0."""
    blocked = np.zeros(len(origins), bool)
    if len(solids) == 0:
        return blocked
    cos_b, sin_b = np.cos(solids.yaws).astype(dtype), np.sin(solids.yaws).astype(dtype)
    half = (solids.sizes / 2).T.astype(dtype)  # (3, M)
    centres = solids.centers.T.astype(dtype)  # (3, M)
    origins = np.ascontiguousarray(np.asarray(origins).T, dtype)  # (3, R)
    dirs = np.ascontiguousarray(np.asarray(dirs).T, dtype)  # (3, R)
    for b, r in pairs:
        if skip_box is not None:
            keep = skip_box[r] != b
            b, r = b[keep], r[keep]
        rx, ry, rz = (origins[k, r] - centres[k, b] for k in range(3))
        c, s = cos_b[b], sin_b[b]
        tn, tf = _slab((c * rx + s * ry, -s * rx + c * ry, rz), dirs[:, r], c, s, half[:, b])
        hit = np.isfinite(tn) & (tf > 0)
        blocked[r[hit]] = True
    return blocked


def _hit_frame(origin, dirs, t, box, solids: Solids):
    """Box-frame hit points (P, 3), face index (P,) and world normals (P, 3) of rays that hit box ``box``."""
    p = origin[None] + dirs * t[:, None] - solids.centers[box]
    c, s = np.cos(solids.yaws[box]), np.sin(solids.yaws[box])
    local = np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]], -1)
    half = solids.sizes[box] / 2
    axis = np.argmax(np.abs(local) / half, axis=1)
    sign = np.sign(np.take_along_axis(local, axis[:, None], 1)[:, 0])
    sign[sign == 0] = 1
    face = 2 * axis + (sign < 0)
    n_loc = np.zeros_like(local)
    n_loc[np.arange(len(axis)), axis] = sign
    normal = np.stack([c * n_loc[:, 0] - s * n_loc[:, 1], s * n_loc[:, 0] + c * n_loc[:, 1], n_loc[:, 2]], -1)
    return local, face, normal


# ------------------------------------------------------------------------------ cameras
_EDGES = np.array([(i, i ^ (1 << k)) for i in range(8) for k in range(3) if i < i ^ (1 << k)])


def _projected_rects(verts_cam, K, H, W, edges):
    """Conservative pixel rectangles (rows r0..r1, cols c0..c1) of convex hulls of (M, V, 3) camera-frame vertices.

    The hull is clipped at the near plane: its visible part is inside the hull of the vertices in front of
    the plane and the crossings of the plane by the listed edges (pairs of vertex indices).
    """
    z = verts_cam[..., 2]
    a, b = verts_cam[:, edges[:, 0]], verts_cam[:, edges[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(cross, (_NEAR - za) / (zb - za), 0.0)
    xc = a + lam[..., None] * (b - a)
    pts = np.concatenate([verts_cam, xc], axis=1)
    valid = np.concatenate([z >= _NEAR, cross], axis=1)
    zz = np.where(valid, np.maximum(pts[..., 2], _NEAR), 1.0)
    u = K[0, 0] * pts[..., 0] / zz + K[0, 2]
    v = K[1, 1] * pts[..., 1] / zz + K[1, 2]
    inf = np.inf
    u_lo, u_hi = np.where(valid, u, inf).min(1), np.where(valid, u, -inf).max(1)
    v_lo, v_hi = np.where(valid, v, inf).min(1), np.where(valid, v, -inf).max(1)
    any_valid = valid.any(1)
    c0 = np.clip(np.floor(np.where(any_valid, u_lo, 1e9)), -1, W).astype(np.int64)
    c1 = np.clip(np.ceil(np.where(any_valid, u_hi, -1e9)), -1, W).astype(np.int64)
    r0 = np.clip(np.floor(np.where(any_valid, v_lo, 1e9)), -1, H).astype(np.int64)
    r1 = np.clip(np.ceil(np.where(any_valid, v_hi, -1e9)), -1, H).astype(np.int64)
    return np.maximum(r0, 0), np.minimum(r1, H - 1), np.maximum(c0, 0), np.minimum(c1, W - 1)


_RAY_CACHE: dict = {}


def _pixel_rays(K: np.ndarray, H: int, W: int):
    """(H*W, 3) camera-frame rays through the pixel centres (z component 1) and their (H*W,) lengths."""
    key = (np.asarray(K, np.float64).tobytes(), H, W)
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pix = np.stack([jj.ravel(), ii.ravel(), np.ones(H * W)], 1)  # (H*W, 3) pixel centres
        rays = pix @ np.linalg.inv(K).T
        _RAY_CACHE[key] = (rays, np.linalg.norm(rays, axis=1))
    return _RAY_CACHE[key]


# Edges of a box's shadow volume (the box swept away from the sun to the ground; vertices: the 8 corners,
# then their 8 ground shadows): the box's edges, their shadows, and each corner to its shadow.
_SHADOW_EDGES = np.concatenate([_EDGES, _EDGES + 8, np.stack([np.arange(8), np.arange(8) + 8], 1)])


def render_camera(world: World, solids: Solids, cam2global: np.ndarray, K: np.ndarray, height: int, width: int,
                  far: float = 2000.0, shadows: bool = True, rng: np.random.Generator | None = None,
                  pixel_noise: float = 0.012, exposure_jitter: float = 0.06) -> dict:
    """Render one camera image by ray casting.

    Args:
        world: ground materials, sky and light.
        solids: every box in view (scenery and object parts), global frame.
        cam2global: 4x4 camera pose (OpenCV axes: x right, y down, z forward).
        K: 3x3 intrinsics; height, width: image size.
        far: z-depth beyond which the ground counts as sky (haze hides the seam).
        shadows: cast sun shadows (a second ray per lit pixel towards the sun).
        rng: photometric noise (exposure, white balance, pixel noise) when given; None renders noise-free.

    Returns:
        dict with ``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float64 z-depth in metres (inf: sky),
        ``hit`` (H, W) int64: the index of the box seen, :data:`HIT_GROUND` or :data:`HIT_SKY`.
    """
    H, W = int(height), int(width)
    cam2global = np.asarray(cam2global, np.float64)
    R_c2g, origin = cam2global[:3, :3], cam2global[:3, 3]
    rays, ray_len = _pixel_rays(K, H, W)
    dirs = rays @ R_c2g.T  # (H*W, 3) global, camera z component 1 (t = z-depth)
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < -1e-12, -origin[2] / dirs[:, 2], np.inf)
    t_ground[t_ground > far] = np.inf
    box = np.full(H * W, -1)
    t = t_ground
    if len(solids):
        corners = solids.corners()
        r0, r1, c0, c1 = _projected_rects((corners - origin) @ R_c2g, K, H, W, _EDGES)
        t, box = cast_rays(origin, dirs, solids, _rect_pairs(r0, r1, c0, c1, W, wrap=False), t_ground,
                           dtype=np.float32)
    hit = np.where(box >= 0, box, np.where(np.isfinite(t), HIT_GROUND, HIT_SKY))
    colour = np.empty((H * W, 3), np.float32)
    sky = np.flatnonzero(hit == HIT_SKY)
    lit = np.flatnonzero(hit != HIT_SKY)
    colour[sky] = world.sky(dirs[sky])
    dist = (t[lit] * ray_len[lit]).astype(np.float32)
    albedo = np.empty((len(lit), 3), np.float32)
    normal = np.zeros((len(lit), 3), np.float32)
    b = box[lit]
    gnd = np.flatnonzero(b < 0)
    if len(gnd):
        gi = lit[gnd]
        xy = origin[None, :2] + dirs[gi, :2] * t[gi, None]
        cos_inc = np.abs(dirs[gi, 2]) / ray_len[gi]
        footprint = dist[gnd] / K[0, 0] / np.sqrt(np.maximum(cos_inc, 0.02))
        albedo[gnd], _ = world.ground_albedo(xy, footprint)
        normal[gnd, 2] = 1.0
    obj = np.flatnonzero(b >= 0)
    if len(obj):
        oi, bo = lit[obj], b[obj]
        local, face, nrm = _hit_frame(origin, dirs[oi], t[oi], bo, solids)
        albedo[obj], _ = box_albedo(solids.kinds[bo], solids.variants[bo], face, local, solids.sizes[bo],
                                    solids.colours[bo], solids.colours2[bo], solids.seeds[bo])
        normal[obj] = nrm
    lt = world.lighting
    sun = np.asarray(lt.sun_direction, np.float64)
    ndl = np.clip(normal @ sun.astype(np.float32), 0, None)
    if shadows and len(solids) and sun[2] > 0.05:
        sel = np.flatnonzero(ndl > 0)
        idx = lit[sel]
        p = origin[None] + dirs[idx] * t[idx, None] + normal[sel] * 1e-3
        # Shadow volumes, projected like the boxes themselves.
        drop = corners - (corners[..., 2:3] / sun[2]) * sun[None, None, :]
        vol = np.concatenate([corners, drop], axis=1)  # (M, 16, 3)
        r0, r1, c0, c1 = _projected_rects((vol - origin) @ R_c2g, K, H, W, _SHADOW_EDGES)
        slot = np.full(H * W, -1)
        slot[idx] = np.arange(len(idx))

        def shadow_pairs():
            for bb, rr in _rect_pairs(r0, r1, c0, c1, W, wrap=False):
                k = slot[rr]
                keep = k >= 0
                yield bb[keep], k[keep]

        blocked = _any_hit(p, np.broadcast_to(sun, (len(idx), 3)), solids, shadow_pairs(), skip_box=box[idx])
        ndl[sel[blocked]] = 0.0
    light = np.asarray(lt.ambient, np.float32)[None] + ndl[:, None] * np.asarray(lt.sun, np.float32)[None]
    # Faces that look down see less of the sky.
    light *= 0.85 + 0.15 * normal[:, 2:3]
    col = albedo * light
    haze = 1 - np.exp(-dist / np.float32(lt.haze_distance))
    col += (np.asarray(lt.sky_horizon, np.float32) - col) * haze[:, None]
    colour[lit] = col
    if rng is not None:
        gain = (1 + rng.normal(0, exposure_jitter)) * (1 + rng.normal(0, exposure_jitter / 3, 3))
        colour *= gain.astype(np.float32)
        colour += rng.normal(0, pixel_noise, colour.shape).astype(np.float32)
    srgb = np.clip(colour, 0, 1) ** np.float32(1 / 2.2)
    image = (srgb * 255 + 0.5).astype(np.uint8).reshape(H, W, 3)
    return {"image": image, "depth": np.asarray(t, np.float64).reshape(H, W), "hit": hit.reshape(H, W)}


# -------------------------------------------------------------------------------- lidar
def _lidar_rects(solids: Solids, origin, R_l2g, spec: LidarSpec):
    """Conservative (beam rows, azimuth cols) rectangles of boxes seen from a lidar at ``origin``."""
    M = len(solids)
    elev = spec.elevations
    A = spec.columns
    rel_c = (solids.centers - origin) @ R_l2g  # (M, 3) lidar frame
    yaw_l = solids.yaws - math.atan2(R_l2g[1, 0], R_l2g[0, 0])
    c, s = np.cos(yaw_l), np.sin(yaw_l)
    hx, hy, hz = (solids.sizes / 2).T
    # Distances from the sensor axis to the footprint: nearest point (clamp in the box frame) and corners.
    lx = c * (-rel_c[:, 0]) + s * (-rel_c[:, 1])
    ly = -s * (-rel_c[:, 0]) + c * (-rel_c[:, 1])
    inside = (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
    r_min = np.hypot(np.maximum(np.abs(lx) - hx, 0), np.maximum(np.abs(ly) - hy, 0))
    sx = np.array([1, -1, -1, 1.0])
    sy = np.array([1, 1, -1, -1.0])
    cx = rel_c[:, :1] + sx * hx[:, None] * c[:, None] - sy * hy[:, None] * s[:, None]
    cy = rel_c[:, 1:2] + sx * hx[:, None] * s[:, None] + sy * hy[:, None] * c[:, None]
    r_max = np.hypot(cx, cy).max(1)
    az_c = np.arctan2(rel_c[:, 1], rel_c[:, 0])
    daz = np.mod(np.arctan2(cy, cx) - az_c[:, None] + math.pi, 2 * math.pi) - math.pi
    a_lo, a_hi = az_c + daz.min(1), az_c + daz.max(1)
    step = 2 * math.pi / A
    c0 = np.floor((a_lo + math.pi) / step).astype(np.int64) - 1
    c1 = np.ceil((a_hi + math.pi) / step).astype(np.int64) + 1
    full = inside | (c1 - c0 + 1 >= A)
    c0 = np.where(full, 0, c0)
    c1 = np.where(full, A - 1, c1)
    z_top, z_bot = rel_c[:, 2] + hz, rel_c[:, 2] - hz
    e_hi = np.where(inside, math.pi / 2, np.arctan2(z_top, np.where(z_top > 0, r_min, r_max)))
    e_lo = np.where(inside, -math.pi / 2, np.arctan2(z_bot, np.where(z_bot < 0, r_min, r_max)))
    r0 = np.searchsorted(elev, e_lo) - 1
    r1 = np.searchsorted(elev, e_hi)
    r0, r1 = np.maximum(r0, 0), np.minimum(r1, len(elev) - 1)
    out_of_range = r_min > spec.max_range
    r1 = np.where(out_of_range, r0 - 1, r1)
    return r0, r1, c0, c1, np.full(M, A)


_LIDAR_CACHE: dict = {}


def _lidar_rays(spec: LidarSpec) -> np.ndarray:
    """(B*A, 3) unit ray directions in the lidar frame, beam-major."""
    key = (spec.beams, spec.fov_deg, spec.azimuth_res_deg)
    if key not in _LIDAR_CACHE:
        elev, az = spec.elevations, spec.azimuths
        ce = np.cos(elev)[:, None]
        d = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                      np.broadcast_to(np.sin(elev)[:, None], (len(elev), len(az)))], -1)
        _LIDAR_CACHE.clear()
        _LIDAR_CACHE[key] = d.reshape(-1, 3)
    return _LIDAR_CACHE[key]


def scan_lidar(world: World, solids: Solids, lidar2global: np.ndarray, spec: LidarSpec = LidarSpec(),
               rng: np.random.Generator | None = None) -> dict:
    """One sweep of the spinning lidar.

    Args:
        world: ground materials.
        solids: every box (global frame).
        lidar2global: 4x4 pose of the lidar.
        spec: beams, azimuth resolution, range limits, noise.
        rng: range / intensity noise and dropout when given; None gives the exact noise-free sweep.

    Returns:
        dict with ``points`` (N, 5) float32 ``(x, y, z, intensity, ring)`` in the lidar frame (ordered by
        azimuth, then ring), ``hit`` (N,) box index or :data:`HIT_GROUND`, ``range`` (N,) noise-free range.
    """
    lidar2global = np.asarray(lidar2global, np.float64)
    R = lidar2global[:3, :3]
    origin = lidar2global[:3, 3]
    B, A = spec.beams, spec.columns
    d_l = _lidar_rays(spec)  # (B*A, 3), ray = beam * A + column
    dirs = d_l @ R.T
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < -1e-12, -origin[2] / dirs[:, 2], np.inf)
    t_ground[t_ground > spec.max_range] = np.inf
    if len(solids):
        r0, r1, c0, c1, _ = _lidar_rects(solids, origin, R, spec)
        t, box = cast_rays(origin, dirs, solids, _rect_pairs(r0, r1, c0, c1, A, wrap=True), t_ground)
    else:
        t, box = t_ground, np.full(B * A, -1)
    valid = np.isfinite(t) & (t >= spec.min_range) & (t <= spec.max_range)
    if rng is not None and spec.dropout > 0:
        valid &= rng.random(len(t)) >= spec.dropout
    # Azimuth-major order, like a spinning sensor's firing sequence.
    idx = np.flatnonzero(valid.reshape(B, A).T.ravel())
    idx = (idx % B) * A + idx // B  # back to ray = beam * A + column
    tt, bb = t[idx], box[idx]
    albedo = np.zeros((len(idx), 3), np.float32)
    retro = np.zeros(len(idx), np.float32)
    cos_inc = np.zeros(len(idx))
    gnd = bb < 0
    if np.any(gnd):
        xy = origin[None, :2] + dirs[idx[gnd], :2] * tt[gnd, None]
        albedo[gnd], retro[gnd] = world.ground_albedo(xy, detail=False)
        cos_inc[gnd] = np.abs(dirs[idx[gnd], 2])
    ob = ~gnd
    if np.any(ob):
        b = bb[ob]
        local, face, nrm = _hit_frame(origin, dirs[idx[ob]], tt[ob], b, solids)
        albedo[ob], retro[ob] = box_albedo(solids.kinds[b], solids.variants[b], face, local, solids.sizes[b],
                                           solids.colours[b], solids.colours2[b], solids.seeds[b], detail=False)
        cos_inc[ob] = np.abs((nrm * dirs[idx[ob]]).sum(1))
    intensity = np.clip((0.85 * luminance(albedo) + 0.5 * retro) * (0.35 + 0.65 * cos_inc), 0, 1)
    rng_t = tt
    if rng is not None:
        rng_t = tt + rng.normal(0, spec.range_noise, len(tt))
        intensity = np.clip(intensity + rng.normal(0, spec.intensity_noise, len(tt)), 0, 1)
    xyz = d_l[idx] * rng_t[:, None]
    ring = (idx // A).astype(np.float32)
    points = np.concatenate([xyz, intensity[:, None], ring[:, None]], 1).astype(np.float32)
    return {"points": points, "hit": np.where(bb >= 0, bb, HIT_GROUND), "range": tt}
