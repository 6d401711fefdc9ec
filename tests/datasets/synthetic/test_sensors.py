"""Ray-cast cameras and lidar of the synthetic world against hand-built scenes and float64 hand geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsmae.datasets.synthetic import (
    HIT_GROUND,
    HIT_SKY,
    LidarSpec,
    Solids,
    World,
    make_rig,
    render_camera,
    scan_lidar,
)
from nsmae.datasets.synthetic.geometry import pose_matrix
from nsmae.datasets.synthetic.textures import KIND_INDEX
from nsmae.datasets.synthetic.world import Palette
from nsmae.errors import ConfigError

GREY = Palette(asphalt=(0.3, 0.3, 0.3), carpark=(0.3, 0.3, 0.3), walkway=(0.3, 0.3, 0.3), grass=(0.3, 0.3, 0.3),
               dirt=(0.3, 0.3, 0.3))
LIDAR_H = 1.84


def _world():
    return World(palette=GREY)


def _camera(H=48, W=64, f=60.0, height=1.5):
    """A camera at (0, 0, height) looking along +x (OpenCV axes), K with principal point at the centre."""
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    cam2global = np.eye(4)
    cam2global[:3, :3] = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # columns: x right, y down, z fwd
    cam2global[:3, 3] = (0, 0, height)
    return K, cam2global, H, W


def _occlusion_scene():
    """Box 0 (red, near) hides box 1 (green, far) from a sensor at the origin; box 2 stands in the clear."""
    return Solids.make(
        centers=[[10.0, 0.0, 1.5], [20.0, 0.0, 1.5], [12.0, 4.5, 1.0]],
        sizes=[[2.0, 3.0, 3.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]],
        yaws=0.0, kinds=KIND_INDEX["trailer"],
        colours=[[0.8, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.8]],
    )


def _ray_dirs(spec: LidarSpec) -> np.ndarray:
    """(B, A, 3) float64 unit directions of every firing, from the spec's published definition."""
    el = np.radians(np.linspace(spec.fov_deg[0], spec.fov_deg[1], spec.beams))[:, None]
    A = int(round(360.0 / spec.azimuth_res_deg))
    az = (-math.pi + np.arange(A) * 2 * math.pi / A)[None, :]
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1)


def _ray_index(points: np.ndarray, spec: LidarSpec):
    """(ring, column) of each lidar point, recovered from its direction."""
    A = int(round(360.0 / spec.azimuth_res_deg))
    az = np.arctan2(points[:, 1].astype(np.float64), points[:, 0].astype(np.float64))
    col = np.round((az + math.pi) / (2 * math.pi / A)).astype(int) % A
    return points[:, 4].astype(int), col


# ------------------------------------------------------------------------------------------ occlusion
def test_camera_occlusion_far_box_invisible():
    K, c2g, H, W = _camera()
    out = render_camera(_world(), _occlusion_scene(), c2g, K, H, W)
    hit, img = out["hit"], out["image"].astype(int)
    assert (hit == 0).sum() > 200  # the near box fills the middle of the view
    assert (hit == 2).sum() > 20  # the box in the clear is seen
    assert not np.any(hit == 1)  # the far box is hidden
    assert np.any(hit == HIT_GROUND) and np.any(hit == HIT_SKY)
    greenish = (img[..., 1] > img[..., 0] + 60) & (img[..., 1] > img[..., 2] + 60)
    assert not np.any(greenish), "a pixel shows the hidden box's colour"
    # The centre pixel looks straight at the near box's front face (x = 9): z-depth 9.
    v, u = (H - 1) // 2, (W - 1) // 2
    assert hit[v, u] == 0
    np.testing.assert_allclose(out["depth"][v, u], 9.0, atol=1e-4)


def test_lidar_occlusion_and_range():
    spec = LidarSpec(range_noise=0.0, dropout=0.0, intensity_noise=0.0)
    solids = _occlusion_scene()
    scan = scan_lidar(_world(), solids, pose_matrix(0, 0, LIDAR_H, 0.0), spec)
    pts, hit = scan["points"], scan["hit"]
    assert not np.any(hit == 1), "the hidden box got returns"
    near = pts[hit == 0]
    assert len(near) > 100
    # Every return of the near box is on its front face x = 9, at the hand-computed range 9 / d_x.
    np.testing.assert_allclose(near[:, 0], 9.0, atol=1e-5)
    ring, col = _ray_index(near, spec)
    d = _ray_dirs(spec)[ring, col]
    np.testing.assert_allclose(np.linalg.norm(near[:, :3].astype(np.float64), axis=1), 9.0 / d[:, 0], rtol=1e-6)
    # And exactly the rays that cross the face rectangle hit it (box 0: |y| <= 1.5, z in [0, 3] - 1.84).
    dirs = _ray_dirs(spec)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = 9.0 / dirs[..., 0]
    p = dirs * t[..., None]
    expected = (dirs[..., 0] > 0) & (np.abs(p[..., 1]) <= 1.5) & (p[..., 2] >= -LIDAR_H) & (p[..., 2] <= 3 - LIDAR_H)
    got = np.zeros_like(expected)
    got[ring, col] = True
    assert (got == expected).all()
    # The straight-ahead horizontal-most beam: range = 9 / cos(elevation) in float64.
    el = np.radians(np.linspace(spec.fov_deg[0], spec.fov_deg[1], spec.beams))
    b = int(np.argmin(np.abs(el)))
    A = spec.columns
    sel = (ring == b) & (col == A // 2)
    assert sel.sum() == 1
    np.testing.assert_allclose(np.linalg.norm(near[sel, :3].astype(np.float64)), 9.0 / math.cos(el[b]), rtol=1e-6)


# ------------------------------------------------------------------------------------------- geometry
def test_lidar_ground_returns_at_ground_height():
    spec = LidarSpec(range_noise=0.0, dropout=0.0, intensity_noise=0.0, max_range=60.0)
    scan = scan_lidar(_world(), Solids.empty(), pose_matrix(3.0, -2.0, LIDAR_H, 0.7), spec)
    pts = scan["points"]
    assert len(pts) > 1000 and np.all(scan["hit"] == HIT_GROUND)
    np.testing.assert_allclose(pts[:, 2], -LIDAR_H, atol=1e-5)
    # Range of each return: h / sin(-elevation), up to the max range; beams above the horizon see nothing.
    el = np.radians(np.linspace(spec.fov_deg[0], spec.fov_deg[1], spec.beams))
    ring = pts[:, 4].astype(int)
    np.testing.assert_allclose(np.linalg.norm(pts[:, :3].astype(np.float64), axis=1), LIDAR_H / np.sin(-el[ring]),
                               rtol=1e-6)
    reach = LIDAR_H / np.sin(np.clip(-el, 1e-9, None))
    rings_expected = np.flatnonzero((el < 0) & (reach <= spec.max_range) & (reach >= spec.min_range))
    assert set(np.unique(ring)) == set(rings_expected)
    assert np.all(np.bincount(ring, minlength=spec.beams)[rings_expected] == spec.columns)


def _box_frame(points, centre, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, np.float64)[:, :3] - np.asarray(centre, np.float64)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)


def test_lidar_returns_lie_on_a_rotated_box():
    spec = LidarSpec(range_noise=0.0, dropout=0.0, intensity_noise=0.0)
    centre, size, yaw = np.array([12.0, 5.0, 1.0]), np.array([4.0, 2.0, 2.0]), 0.6
    solids = Solids.make([centre], [size], yaw, KIND_INDEX["car_body"], colours=(0.6, 0.6, 0.6))
    l2g = pose_matrix(0, 0, LIDAR_H, 0.0)
    scan = scan_lidar(_world(), solids, l2g, spec)
    on = scan["points"][scan["hit"] == 0]
    assert len(on) > 50
    local = _box_frame(on[:, :3].astype(np.float64) + l2g[:3, 3], centre, yaw)
    rel = np.abs(local) / (size / 2)
    np.testing.assert_allclose(rel.max(axis=1), 1.0, atol=1e-5)  # on a face
    assert np.all(rel <= 1 + 1e-5)  # and within the box
    # Two faces are visible from the sensor (the box is seen at an angle), never the far ones.
    face_axis = np.argmax(rel, axis=1)
    sign = np.sign(local[np.arange(len(local)), face_axis])
    to_sensor = _box_frame(l2g[None, :3, 3], centre, yaw)[0]
    assert np.all(sign * to_sensor[face_axis] > 0)


def test_camera_depth_lies_on_box_and_projection_hits_it():
    K, c2g, H, W = _camera(H=60, W=80, f=70.0)
    centre, size, yaw = np.array([8.0, 1.0, 1.2]), np.array([3.0, 2.0, 2.4]), -0.4
    solids = Solids.make([centre], [size], yaw, KIND_INDEX["car_body"], colours=(0.6, 0.2, 0.2))
    out = render_camera(_world(), solids, c2g, K, H, W, shadows=False)
    hit, depth = out["hit"], out["depth"]
    v, u = np.nonzero(hit == 0)
    assert len(v) > 100
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    p = (c2g[:3, :3] @ (rays * depth[v, u][:, None]).T).T + c2g[:3, 3]
    rel = np.abs(_box_frame(p, centre, yaw)) / (size / 2)
    np.testing.assert_allclose(rel.max(axis=1), 1.0, atol=1e-4)
    # A known surface point projects (K @ global2cam) onto a pixel that shows the box at that depth.
    c, s = math.cos(yaw), math.sin(yaw)
    face_centre = centre + np.array([-c, -s, 0.0]) * size[0] / 2  # centre of the back (-x) face
    q = np.linalg.inv(c2g) @ np.append(face_centre, 1.0)
    uv = K @ q[:3] / q[2]
    pu, pv = int(round(uv[0])), int(round(uv[1]))
    assert hit[pv, pu] == 0
    assert abs(depth[pv, pu] - q[2]) < 0.1  # the neighbouring ray meets the same slanted face


def test_shadows_darken_the_ground_beside_a_box():
    K, c2g, H, W = _camera(H=48, W=64, f=40.0, height=6.0)
    pitch = -0.6  # look down
    c2g[:3, :3] = c2g[:3, :3] @ np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)],
                                          [0, math.sin(pitch), math.cos(pitch)]])
    solids = Solids.make([[10.0, 0.0, 1.5]], [[2.0, 2.0, 3.0]], 0.0, KIND_INDEX["trailer"])
    world = _world()
    # Sun from +y, 53 degrees high: the 3 m box casts a 2.25 m shadow towards -y.
    world.lighting = type(world.lighting)(sun_direction=(0.0, 0.6, 0.8), cloud_cover=0.0)
    lit = render_camera(world, solids, c2g, K, H, W, shadows=False)
    shaded = render_camera(world, solids, c2g, K, H, W, shadows=True)
    v, u = np.nonzero(lit["hit"] == HIT_GROUND)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    p = (c2g[:3, :3] @ (rays * lit["depth"][v, u][:, None]).T).T + c2g[:3, 3]
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-4)
    in_x = (p[:, 0] > 9.3) & (p[:, 0] < 10.7)
    shadow = in_x & (p[:, 1] < -1.3) & (p[:, 1] > -3.0)
    sunny = in_x & (p[:, 1] > 1.3) & (p[:, 1] < 3.0)
    assert shadow.sum() > 5 and sunny.sum() > 5
    lum = shaded["image"].astype(float).mean(-1)[v, u]
    lum0 = lit["image"].astype(float).mean(-1)[v, u]
    assert lum[shadow].mean() < 0.8 * lum0[shadow].mean()
    np.testing.assert_allclose(lum[sunny], lum0[sunny], atol=1.0)
    assert np.array_equal(shaded["hit"], lit["hit"])


def test_rig_matches_nuscenes_layout_and_rejects_bad_counts():
    rig = make_rig(6, (128, 352))
    assert [c.name for c in rig] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                                     "CAM_BACK_RIGHT"]
    yaws = [math.degrees(math.atan2(c.cam2ego[1, 2], c.cam2ego[0, 2])) for c in rig]
    np.testing.assert_allclose(yaws, [0, -55, 55, 180, 110, -110], atol=1e-9)
    hfov = [math.degrees(2 * math.atan(176 / c.K[0, 0])) for c in rig]
    np.testing.assert_allclose(hfov, [70, 70, 70, 110, 70, 70], atol=1e-9)
    for c in rig:
        R = c.cam2ego[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0 and 1.4 < c.cam2ego[2, 3] < 1.7
        np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image y points down
    with pytest.raises(ConfigError, match="cameras: expected a count in"):
        make_rig(7)
    with pytest.raises(ConfigError, match="image_size"):
        make_rig(2, (1, 10))
