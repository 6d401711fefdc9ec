"""nsmae.structures.sample: the camera and pose blocks both datasets hand the pipeline, checked by hand."""

from __future__ import annotations

import math

import numpy as np

from nsmae.structures import camera_block, pose_block


def _cam2lidar(yaw: float, t=(0.3, 0.0, 0.2)) -> np.ndarray:
    """A level camera looking along lidar direction ``yaw`` (OpenCV axes: x right, y down, z forward)."""
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    m = np.eye(4)
    m[:3, :3] = np.stack([right, [0.0, 0.0, -1.0], fwd], axis=1)
    m[:3, 3] = t
    return m


def test_camera_block_projects_a_point_and_keeps_the_dtypes():
    k = [[60.0, 0.0, 63.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]]
    c2l = [_cam2lidar(0.0), _cam2lidar(math.pi / 2)]
    c2e = [np.eye(4), np.eye(4)]
    out = camera_block([k, k], [m.tolist() for m in c2l], c2e, [[64, 128], [64, 128]])
    assert list(out) == ["img_sizes", "cam_intrinsic", "cam2lidar", "lidar2cam", "lidar2img", "cam2ego",
                         "img_aug_matrix"]
    assert out["img_sizes"].dtype == np.int64 and out["img_sizes"].tolist() == [[64, 128], [64, 128]]
    for key in ("cam_intrinsic", "cam2lidar", "lidar2cam", "lidar2img", "cam2ego", "img_aug_matrix"):
        assert out[key].dtype == np.float32 and out[key].shape == (2, 4, 4), key
    np.testing.assert_array_equal(out["cam_intrinsic"][0, :3, :3], np.float32(k))
    np.testing.assert_array_equal(out["cam_intrinsic"][0, 3], [0, 0, 0, 1])
    np.testing.assert_array_equal(out["img_aug_matrix"], np.tile(np.eye(4), (2, 1, 1)))
    # float64 inverse before the cast
    np.testing.assert_array_equal(out["lidar2cam"], np.linalg.inv(np.stack(c2l)).astype(np.float32))
    # a point 10 m ahead of camera 0 (its optical axis) lands on the principal point at depth 10; 10 m to the
    # lidar's left is 10 m ahead of camera 1
    for cam, p in ((0, [10.3, 0.0, 0.2, 1.0]), (1, [0.3, 10.0, 0.2, 1.0])):
        uvw = out["lidar2img"][cam].astype(np.float64) @ p
        np.testing.assert_allclose(uvw[:3] / uvw[2], [63.5, 31.5, 1.0], atol=1e-5)
        np.testing.assert_allclose(uvw[2], 10.0, atol=1e-5)


def test_camera_block_without_cameras():
    out = camera_block([], [], [], np.zeros((0, 2), np.int64))
    assert out["cam_intrinsic"].shape == (0, 4, 4) and out["img_sizes"].shape == (0, 2)
    assert out["img_aug_matrix"].shape == (0, 4, 4)


def test_pose_block():
    e2g = np.eye(4)
    e2g[:3, 3] = [100.0, -5.0, 1.0]
    out = pose_block(np.eye(4).tolist(), e2g)
    assert out["lidar2ego"].dtype == np.float64 and out["ego2global"].dtype == np.float64
    np.testing.assert_array_equal(out["lidar_aug_matrix"], np.eye(4, dtype=np.float32))
    assert out["lidar_aug_matrix"].dtype == np.float32
    assert out["ego_translation"].tolist() == [100.0, -5.0, 1.0]
    out["ego_translation"][0] = 0.0  # a copy: the pose is not changed through it
    assert out["ego2global"][0, 3] == 100.0
