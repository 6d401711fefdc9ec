"""nsmae.structures.nuscenes: lidar-frame boxes <-> nuScenes global boxes, hand-worked quaternions and the
round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.errors import DataError
from nsmae.structures import (
    default_attributes,
    global_boxes_to_lidar,
    lidar_boxes_to_global,
    lidar_boxes_to_nusc,
    quaternion_to_rotmat,
    rotmat_to_quaternion,
)

R2 = math.sqrt(0.5)


def _t(rot3, trans):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot3, trans
    return m


RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def test_hand_worked_yaw_only():
    # lidar2ego: 90 deg about z, lidar 1 m ahead and 2 m up; ego2global: a pure translation
    l2e, e2g = _t(RZ90, [1.0, 0.0, 2.0]), _t(np.eye(3), [100.0, 200.0, 0.0])
    boxes = np.array([
        [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0],  # heading +x_lidar = +y_global: yaw 90 deg
        [0.0, 5.0, 1.0, 4.0, 2.0, 1.5, -math.pi / 2, 0.0, 3.0],  # global yaw 0
        [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.75 * math.pi, 0.0, 0.0],  # global yaw 1.25 pi = -0.75 pi
    ])
    g = lidar_boxes_to_global(boxes, l2e, e2g)
    # Rz90 (10, 0, 0) = (0, 10, 0); + (1, 0, 2) + (100, 200, 0)
    np.testing.assert_allclose(g["translation"][0], [101.0, 210.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(g["translation"][1], [96.0, 200.0, 3.0], atol=1e-12)  # Rz90 (0, 5, 1) = (-5, 0, 1)
    np.testing.assert_allclose(g["size"][0], [2.0, 4.0, 1.5])  # (w, l, h)
    np.testing.assert_allclose(g["rotation"][0], [R2, 0.0, 0.0, R2], atol=1e-12)
    np.testing.assert_allclose(g["rotation"][1], [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(g["rotation"][2], [math.cos(-3 * math.pi / 8), 0, 0, math.sin(-3 * math.pi / 8)],
                               atol=1e-12)
    np.testing.assert_allclose(g["velocity"][0], [0.0, 1.0], atol=1e-12)  # a direction: rotated only
    np.testing.assert_allclose(g["velocity"][1], [-3.0, 0.0], atol=1e-12)


def test_hand_worked_with_pitch():
    # ego2global rotated 90 deg about x: q = q_x(90) * q_z(90) = (0.5, 0.5, -0.5, 0.5) (worked out by hand)
    box = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]])
    g = lidar_boxes_to_global(box, np.eye(4), _t(RX90, [0, 0, 0]))
    np.testing.assert_allclose(g["rotation"][0], [0.5, 0.5, -0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(g["velocity"][0], [0.0, 0.0])  # 7-column boxes have zero velocity
    back = global_boxes_to_lidar(g["translation"], g["size"], g["rotation"], g["velocity"], np.eye(4),
                                 _t(RX90, [0, 0, 0]))
    np.testing.assert_allclose(back[0, :7], box[0], atol=1e-12)


def test_round_trip_random_poses():
    rng = np.random.default_rng(0)
    for _ in range(5):
        # a general ego pose with small pitch / roll, as real ones have
        a, b, c = rng.uniform(-np.pi, np.pi), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)
        rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        rx = np.array([[1, 0, 0], [0, math.cos(c), -math.sin(c)], [0, math.sin(c), math.cos(c)]])
        e2g = _t(rz @ ry @ rx, rng.uniform(-1000, 1000, 3))
        l2e = _t(RZ90, [0.9, 0.0, 1.8])
        boxes = np.concatenate([rng.uniform(-50, 50, (20, 3)), rng.uniform(0.5, 5, (20, 3)),
                                rng.uniform(-np.pi, np.pi, (20, 1)), rng.uniform(-10, 10, (20, 2))], axis=1)
        g = lidar_boxes_to_global(boxes, l2e, e2g)
        assert np.allclose(np.linalg.norm(g["rotation"], axis=1), 1.0) and (g["rotation"][:, 0] >= 0).all()
        back = global_boxes_to_lidar(g["translation"], g["size"], g["rotation"], g["velocity"], l2e, e2g)
        np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-8)
        dyaw = (back[:, 6] - boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(dyaw, 0.0, atol=1e-8)
        # pitch / roll tilt the velocity out of the plane, so only the BEV part survives: compare loosely
        np.testing.assert_allclose(back[:, 7:9], boxes[:, 7:9], atol=0.1)


def test_quaternions_of_half_turns():
    """Shepperd's pivots: 180 deg turns about x, y, z (trace -1) still give exact quaternions."""
    for axis in range(3):
        r = -np.eye(3)
        r[axis, axis] = 1.0
        q = rotmat_to_quaternion(r)[0]
        expected = np.zeros(4)
        expected[axis + 1] = 1.0
        np.testing.assert_allclose(np.abs(q), expected, atol=1e-12)
        np.testing.assert_allclose(quaternion_to_rotmat(q)[0], r, atol=1e-12)


def test_submission_boxes_and_attributes():
    boxes = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0, 5.0, 0.0], [3.0, 2.0, 0.0, 0.5, 0.5, 1.7, 0.0, 0.0, 0.0],
                          [3.0, 9.0, 0.0, 10.0, 2.5, 3.0, 0.0, 0.05, 0.0]])
    out = lidar_boxes_to_nusc(boxes, torch.tensor([0.9, 0.5, 0.3]), torch.tensor([0, 8, 3]), "tok", np.eye(4),
                              np.eye(4))
    assert [d["detection_name"] for d in out] == ["car", "pedestrian", "bus"]
    assert [d["attribute_name"] for d in out] == ["vehicle.moving", "pedestrian.standing", "vehicle.stopped"]
    assert out[0]["detection_score"] == pytest.approx(0.9) and out[0]["sample_token"] == "tok"
    assert set(out[0]) == {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                           "detection_score", "attribute_name"}
    assert default_attributes(["bicycle", "bicycle", "barrier"], [[1.0, 0.0], [0.0, 0.0], [3.0, 0.0]]) == \
        ["cycle.with_rider", "cycle.without_rider", ""]
    with pytest.raises(DataError, match=r"labels must be in \[0, 10\)"):
        lidar_boxes_to_nusc(boxes, [1, 1, 1], [0, 1, 10], "tok", np.eye(4), np.eye(4))
    with pytest.raises(DataError, match=r"boxes must be \(M, 7\) or \(M, 9\)"):
        lidar_boxes_to_nusc(np.zeros((2, 5)), [1, 1], [0, 1], "tok", np.eye(4), np.eye(4))
    assert lidar_boxes_to_nusc(np.zeros((0, 9)), [], [], "tok", np.eye(4), np.eye(4)) == []
