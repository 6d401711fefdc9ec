"""The two lidar-to-image projections agree: the targets' NumPy one and the view transform's torch one.

``nsmae.pipelines.targets.project_to_images`` (depth targets, box drawing) and
``nsmae.models.view_transforms.lss.project_points_to_depth`` (the sparse depth input of the camera branch) are
both checked against a float64 hand computation of docs/conventions.md's chain,
``pixel = img_aug @ persp(K4 @ lidar2cam @ p)`` for the ORIGINAL point ``p`` (the augmented point is
``lidar_aug @ p``), on a nuScenes-like rig: six cameras looking around, a resize / crop / flip / rotation per
camera and a rotation, scaling, flip and shift of the lidar frame.
"""

from __future__ import annotations

import numpy as np
import torch

from nsmae.models.view_transforms.lss import project_points_to_depth
from nsmae.structures import project_to_images

H, W = 256, 704  # the augmented image size
MIN_DEPTH = 1e-3


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rig():
    """K4 (N, 4, 4), cam2lidar (N, 4, 4) and img_aug (N, 4, 4) of six cameras (float64)."""
    cam_axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera (right, down, fwd) -> lidar
    k4, c2l, aug = [], [], []
    for i, yaw in enumerate(np.deg2rad([0.0, -55.0, 55.0, 180.0, -110.0, 110.0])):
        k = np.eye(4)
        k[:3, :3] = [[1266.4 + 3 * i, 0.0, 816.3 - i], [0.0, 1266.4 + 3 * i, 491.5 + i], [0.0, 0.0, 1.0]]
        m = np.eye(4)
        m[:3, :3] = _rz(yaw) @ _rz(0.01 * i) @ cam_axes  # a small mounting error per camera
        m[:3, 3] = [1.5 * np.cos(yaw), 0.5 * np.sin(yaw), 1.8 - 0.02 * i]
        # resize by r, crop at (x0, y0), flip left-right (odd cameras), rotate by rot about the image centre
        r, x0, y0, rot = 0.48 + 0.01 * i, 32.0 + i, 176.0 - 2 * i, np.deg2rad(4.0 * (i - 2.5))
        a = np.diag([r, r, 1.0])
        a[:2, 2] = [-x0, -y0]
        if i % 2:
            a = np.array([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ a
        centre = np.array([(W - 1) / 2, (H - 1) / 2])
        rotate = np.eye(3)
        rotate[:2, :2] = [[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]]
        rotate[:2, 2] = centre - rotate[:2, :2] @ centre
        a = rotate @ a
        a4 = np.eye(4)  # on (u, v, d, 1): d untouched
        a4[:2, :2], a4[:2, 3] = a[:2, :2], a[:2, 2]
        k4.append(k)
        c2l.append(m)
        aug.append(a4)
    return np.stack(k4), np.stack(c2l), np.stack(aug)


def _lidar_aug() -> np.ndarray:
    """Rotation by 0.3 rad, scaling by 1.05, a flip of y and a shift: ``p_aug = M @ p``."""
    m = np.eye(4)
    m[:3, :3] = np.diag([1.0, -1.0, 1.0]) @ (1.05 * _rz(0.3))
    m[:3, 3] = [0.4, -0.2, 0.1]
    return m


def _scene(n: int = 4000) -> np.ndarray:
    """(n, 3) float64 original lidar points: ground returns and some on objects, out to 60 m."""
    rng = np.random.default_rng(0)
    rho, phi = rng.uniform(1.0, 60.0, n), rng.uniform(-np.pi, np.pi, n)
    z = np.where(rng.uniform(size=n) < 0.6, -1.8 + rng.normal(0.0, 0.03, n), rng.uniform(-1.8, 2.5, n))
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)


def _reference(p: np.ndarray, k4: np.ndarray, c2l: np.ndarray, aug: np.ndarray) -> np.ndarray:
    """(N, P, 3) ``(u, v, d)`` of the original points ``p``, one camera and one point at a time."""
    out = np.zeros((len(k4), len(p), 3))
    for n in range(len(k4)):
        lidar2cam = np.linalg.inv(c2l[n])
        for j, x in enumerate(p):
            cam = k4[n] @ lidar2cam @ np.append(x, 1.0)  # (u d, v d, d, 1)
            d = cam[2]
            out[n, j] = (aug[n] @ np.array([cam[0] / d, cam[1] / d, d, 1.0]))[:2].tolist() + [d]
    return out


def test_numpy_and_torch_projections_agree_with_a_float64_reference():
    k4, c2l, aug = _rig()
    m = _lidar_aug()
    p = _scene()
    ref = _reference(p, k4, c2l, aug)  # (N, P, 3)
    # points a hair from a pixel border could round to either side: keep the test about the projection
    frac = ref[..., :2] + 0.5 - np.floor(ref[..., :2] + 0.5)
    keep = ~((np.minimum(frac, 1 - frac) < 1e-6) & (ref[..., 2:] > MIN_DEPTH)).any(axis=(0, 2))
    p, ref = p[keep], ref[:, keep]
    p_aug = p @ m[:3, :3].T + m[:3, 3]

    # the NumPy projection: the augmented points with both augmentation matrices
    lidar2img = k4 @ np.linalg.inv(c2l)
    uvd = project_to_images(p_aug, lidar2img, aug, m)
    front = ref[..., 2] > MIN_DEPTH
    np.testing.assert_allclose(uvd[..., 2], ref[..., 2], rtol=0, atol=1e-9)
    # (points just in front of a camera land far outside the image: relative error there)
    np.testing.assert_allclose(uvd[front][:, :2], ref[front][:, :2], rtol=1e-10, atol=1e-7)

    # the torch projection: nearest-pixel-centre depth image, the nearest point winning
    t = lambda a: torch.from_numpy(a)[None]  # noqa: E731  (B = 1)
    depth = project_points_to_depth([torch.from_numpy(p_aug)], t(k4), t(c2l), t(aug), t(m), (H, W),
                                    min_depth=MIN_DEPTH)[0, :, 0].numpy()  # (N, H, W)
    expected = np.full((len(k4), H, W), np.inf)
    col, row = np.floor(ref[..., 0] + 0.5).astype(int), np.floor(ref[..., 1] + 0.5).astype(int)
    inside = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    for n, j in zip(*np.nonzero(inside)):
        expected[n, row[n, j], col[n, j]] = min(expected[n, row[n, j], col[n, j]], ref[n, j, 2])
    hit = np.isfinite(expected)
    assert hit.sum() > 1000 and (hit.sum(axis=(1, 2)) > 50).all()  # every camera sees part of the scene
    np.testing.assert_array_equal(depth > 0, hit)
    np.testing.assert_allclose(depth[hit], expected[hit], rtol=1e-6, atol=0)

    # and the two agree with each other where a pixel holds one point only
    np.testing.assert_array_equal(np.floor(uvd[inside][:, :2] + 0.5).astype(int),
                                  np.stack([col[inside], row[inside]], 1))
