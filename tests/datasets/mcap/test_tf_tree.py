"""TfTree against hand-worked transforms: chains, interpolation (lerp + slerp), time travel, and its errors."""

import math

import numpy as np
import pytest

from nsmae.datasets.mcap import TfTree, Transform, slerp
from nsmae.errors import DataError


def tf(parent, child, t_s, xyz, yaw=0.0):
    return Transform(int(round(t_s * 1e9)), parent, child, np.array(xyz, float),
                     np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]))


def rz(yaw, xyz=(0, 0, 0)):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = xyz
    return m


def test_static_chain_and_inverse():
    tree = TfTree()
    tree.add([tf("base_link", "lidar", 0, (1.0, 0.0, 2.0), math.pi), tf("base_link", "cam", 0, (2.0, 0.5, 1.0))],
             static=True, topic="/tf_static")
    l2b = tree.lookup("base_link", "lidar", 123)
    np.testing.assert_allclose(l2b, rz(math.pi, (1, 0, 2)), atol=1e-12)
    # cam -> lidar = inv(lidar2base) @ cam2base: the point (0, 0, 0) of cam is at (2, 0.5, 1) in base,
    # i.e. (1, 0.5, -1) from the lidar origin, turned by -180 degrees: (-1, -0.5, -1)
    np.testing.assert_allclose(tree.lookup("lidar", "cam", 0)[:3, 3], [-1.0, -0.5, -1.0], atol=1e-12)
    np.testing.assert_allclose(tree.lookup("cam", "lidar", 0) @ tree.lookup("lidar", "cam", 0), np.eye(4),
                               atol=1e-12)


def test_interpolation_between_samples():
    tree = TfTree(tolerance=0.0)
    tree.add([tf("map", "base", 1.0, (0, 0, 0), 0.0), tf("map", "base", 2.0, (10, 4, 0), math.pi / 2)], static=False,
             topic="/tf")
    m = tree.lookup("map", "base", int(1.25e9))
    np.testing.assert_allclose(m[:3, 3], [2.5, 1.0, 0.0], atol=1e-12)  # a quarter of the way
    np.testing.assert_allclose(m, rz(math.pi / 8, (2.5, 1.0, 0.0)), atol=1e-12)  # slerp: a quarter of 90 deg
    np.testing.assert_allclose(tree.lookup("map", "base", int(2e9)), rz(math.pi / 2, (10, 4, 0)), atol=1e-12)
    with pytest.raises(DataError, match=r"no transform 'map' -> 'base' at t = 2\.5.*from 1\.000000 to 2\.000000"):
        tree.lookup("map", "base", int(2.5e9))


def test_slerp_takes_the_short_way():
    q0 = np.array([[0.0, 0.0, math.sin(0.1), math.cos(0.1)]])
    q1 = -np.array([[0.0, 0.0, math.sin(0.3), math.cos(0.3)]])  # the same rotation as +q1
    q = slerp(q0, q1, np.array([0.5]))
    assert abs(abs(q[0, 3]) - math.cos(0.2)) < 1e-12


def test_time_travel_through_a_fixed_frame():
    # the car drives along x at 10 m/s; the camera is 1 m ahead of the lidar; an image 20 ms after the sweep
    # sees from 0.2 m further ahead: cam(t_c) -> map -> lidar(t_l) has translation 1.2 m
    tree = TfTree()
    tree.add([tf("map", "base", t, (10 * t, 0, 0)) for t in (0.0, 0.1, 0.2)], static=False, topic="/tf")
    tree.add([tf("base", "lidar", 0, (0, 0, 0)), tf("base", "cam", 0, (1, 0, 0))], static=True, topic="/tf_static")
    m = tree.lookup("lidar", "cam", int(0.12e9), target_time_ns=int(0.10e9), fixed_frame="map")
    np.testing.assert_allclose(m[:3, 3], [1.2, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(tree.lookup("lidar", "cam", int(0.12e9))[:3, 3], [1.0, 0.0, 0.0], atol=1e-12)


def test_errors_name_frames():
    tree = TfTree(name="drive.mcap")
    tree.add([tf("base", "lidar", 0, (0, 0, 0))], static=True, topic="/tf_static")
    tree.add([tf("map", "odom", 0, (0, 0, 0))], static=True, topic="/tf_static")
    with pytest.raises(DataError, match=r"no TF path between 'lidar' and 'map'.*rooted at 'base'.*rooted at 'map'"):
        tree.lookup("map", "lidar", 0)
    with pytest.raises(DataError, match=r"frame 'base_footprint' is not in the TF tree; frames there: "
                                        r"\['base', 'lidar', 'map', 'odom'\]"):
        tree.lookup("base_footprint", "lidar", 0)
    with pytest.raises(DataError, match="two parents"):
        tree.add([tf("odom", "lidar", 0, (0, 0, 0))], static=True, topic="/tf_static")
    bad = Transform(0, "a", "b", np.zeros(3), np.zeros(4))
    with pytest.raises(DataError, match="invalid"):
        tree.add([bad], static=True, topic="/tf")


def test_arrays_round_trip_and_describe():
    tree = TfTree()
    tree.add([tf("map", "base", t, (t, 0, 0), 0.1 * t) for t in (0.0, 0.5, 1.0)], static=False, topic="/tf")
    tree.add([tf("base", "lidar", 0, (1, 0, 2))], static=True, topic="/tf_static")
    again = TfTree.from_arrays(tree.to_arrays())
    for t in (0, int(0.3e9), int(1e9)):
        np.testing.assert_array_equal(again.lookup("map", "lidar", t), tree.lookup("map", "lidar", t))
    text = tree.describe()
    assert text.splitlines()[0] == "map" and "base  [/tf: 3 samples, 2.0 Hz" in text and "lidar  [static" in text
