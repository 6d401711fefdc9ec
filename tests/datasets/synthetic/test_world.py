"""Map layers, ground materials and object placement of the synthetic world, against hand-worked geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.datasets.synthetic import (
    ATTRIBUTE_NAMES,
    MEAN_SIZES,
    LidarSpec,
    Road,
    Solids,
    SyntheticConfig,
    World,
    build_scene,
    scan_lidar,
)
from nsmae.datasets.synthetic.geometry import pose_matrix, rects_overlap
from nsmae.datasets.synthetic.objects import EGO_SIZE
from nsmae.ops import box_overlap_bev
from nsmae.structures import CLASSES, MAP_LAYERS

L = {name: i for i, name in enumerate(MAP_LAYERS)}


def _grid(x_min, y_min, x_max, y_max, res):
    xs = x_min + (np.arange(int(round((x_max - x_min) / res))) + 0.5) * res
    ys = y_min + (np.arange(int(round((y_max - y_min) / res))) + 0.5) * res
    return np.meshgrid(xs, ys)  # (Y, X): rows along y


def _one_road():
    return World(roads=(Road(origin=(0.0, 0.0), angle=0.0, lanes=2, lane_width=3.5, sidewalk_right=3.0,
                             sidewalk_left=3.0),))


def test_single_road_layers_match_hand_geometry():
    world = _one_road()
    box, res = (-10.0, -20.0, 10.0, 20.0), 0.5
    masks = world.rasterize(pose_matrix(0, 0, 1.84, 0.0), box, res)
    assert masks.shape == (6, 80, 40) and masks.dtype == np.uint8
    gx, gy = _grid(*box, res)
    np.testing.assert_array_equal(masks[L["drivable_area"]], np.abs(gy) <= 7)
    np.testing.assert_array_equal(masks[L["walkway"]], (np.abs(gy) > 7) & (np.abs(gy) <= 10))
    # Dividers: the centre line and the lane lines at y = 0, +-3.5 (0.14 m wide) mark every cell they cross.
    lines = np.min(np.abs(gy[None] - np.array([-3.5, 0.0, 3.5])[:, None, None]), axis=0)
    np.testing.assert_array_equal(masks[L["divider"]], lines <= 0.07 + res / 2)
    for name in ("ped_crossing", "stop_line", "carpark_area"):
        assert masks[L[name]].sum() == 0


def test_raster_lives_in_the_lidar_frame():
    world = _one_road()
    box, res = (-20.0, -10.0, 20.0, 10.0), 0.5
    # The lidar at global (0, 5) heading +y: lidar x = global y - 5, lidar y = -global x.
    masks = world.rasterize(pose_matrix(0.0, 5.0, 1.84, math.pi / 2), box, res)
    gx, gy = _grid(*box, res)
    np.testing.assert_array_equal(masks[L["drivable_area"]], np.abs(gx + 5.0) <= 7)
    np.testing.assert_array_equal(masks[L["walkway"]], (np.abs(gx + 5.0) > 7) & (np.abs(gx + 5.0) <= 10))


def test_intersection_crossings_and_stop_lines():
    a = Road(origin=(0.0, 0.0), angle=0.0, lanes=2, lane_width=3.5, sidewalk_right=3.0, sidewalk_left=3.0, family=0)
    b = Road(origin=(30.0, 0.0), angle=math.pi / 2, lanes=1, lane_width=3.5, sidewalk_right=3.0, sidewalk_left=3.0,
             family=1)
    world = World(roads=(a, b))
    box, res = (0.1, -20.0, 60.1, 20.0), 0.25  # offset so no cell centre sits on a boundary
    masks = world.rasterize(np.eye(4), box, res).astype(bool)
    x, y = _grid(*box, res)
    dx = x - 30.0
    on_a, on_b = np.abs(y) <= 7, np.abs(dx) <= 3.5
    walk_a = (np.abs(y) > 7) & (np.abs(y) <= 10)
    walk_b = (np.abs(dx) > 3.5) & (np.abs(dx) <= 6.5)
    np.testing.assert_array_equal(masks[L["drivable_area"]], on_a | on_b)
    np.testing.assert_array_equal(masks[L["walkway"]], (walk_a & ~on_b) | (walk_b & ~on_a))
    np.testing.assert_array_equal(masks[L["ped_crossing"]], (on_a & walk_b) | (on_b & walk_a))
    # Stop lines 0.8 m beyond the crossing sidewalk, 0.45 m wide (grown by half a cell), across the lanes
    # that approach the crossing (right-hand traffic): on a, y < 0 drives +x, y > 0 drives -x; on b
    # (heading +y, its left is -x), x > 30 drives +y and x < 30 drives -y.
    g = res / 2
    stop_a = ((dx >= -7.75 - g) & (dx <= -7.3 + g) & (y >= -7) & (y <= 0)) | \
             ((dx >= 7.3 - g) & (dx <= 7.75 + g) & (y >= 0) & (y <= 7))
    stop_b = ((y >= -11.25 - g) & (y <= -10.8 + g) & (dx >= 0) & (dx <= 3.5)) | \
             ((y >= 10.8 - g) & (y <= 11.25 + g) & (dx >= -3.5) & (dx <= 0))
    np.testing.assert_array_equal(masks[L["stop_line"]], stop_a | stop_b)
    # Lane lines stop at the stop lines.
    lines_a = np.min(np.abs(y[None] - np.array([-3.5, 0.0, 3.5])[:, None, None]), axis=0) <= 0.07 + g
    lines_b = np.abs(dx) <= 0.07 + g
    np.testing.assert_array_equal(masks[L["divider"]], (lines_a & (np.abs(dx) >= 7.75) & on_a)
                                  | (lines_b & (np.abs(y) >= 11.25) & on_b))


def test_lidar_intensity_by_material():
    world = _one_road()
    spec = LidarSpec(range_noise=0.0, dropout=0.0, intensity_noise=0.0)
    pts = scan_lidar(world, Solids.empty(), pose_matrix(0, -5.25, 1.84, 0.0), spec)["points"]
    y = pts[:, 1] - 5.25  # global y
    rng_ = np.hypot(pts[:, 0], pts[:, 1])
    near = (rng_ > 5) & (rng_ < 20)
    yellow = near & (np.abs(np.abs(y) - 0.18) < 0.04)  # the double centre line
    asphalt = near & (np.abs(y) > 0.5) & (np.abs(y) < 3.0)
    walkway = near & (np.abs(y) > 7.5) & (np.abs(y) < 9.5)
    assert yellow.sum() > 3 and asphalt.sum() > 100 and walkway.sum() > 30
    assert pts[yellow, 3].min() > pts[asphalt, 3].max()
    assert np.median(pts[walkway, 3]) > np.median(pts[asphalt, 3])
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1


@pytest.fixture(scope="module")
def scenes():
    cfg = SyntheticConfig(scenes=2, frames_per_scene=4)
    return cfg, [build_scene(cfg, i) for i in range(2)]


def _attr(actors, name):
    return actors.attrs == ATTRIBUTE_NAMES.index(name)


def test_objects_follow_the_map(scenes):
    cfg, built = scenes
    vehicles = [CLASSES.index(c) for c in ("car", "truck", "construction_vehicle", "bus", "trailer")]
    for sc in built:
        a, w = sc.actors, sc.world
        assert len(a) > 50
        masks = w.layer_masks(a.p0)
        on = {name: masks[L[name]] for name in MAP_LAYERS}
        veh = np.isin(a.labels, vehicles)
        driving = veh & (_attr(a, "vehicle.moving") | _attr(a, "vehicle.stopped"))
        assert driving.sum() > 5 and on["drivable_area"][driving].all()
        # Driving vehicles head along a road (a lane), and move along their heading.
        angles = np.array([r.angle for r in w.roads])
        misalign = np.min(np.abs(np.sin(a.yaws[:, None] - angles[None])), axis=1)
        assert misalign[driving].max() < 1e-6
        heading = np.stack([np.cos(a.yaws), np.sin(a.yaws)], -1)
        np.testing.assert_allclose(heading[:, 0] * a.velocity[:, 1] - heading[:, 1] * a.velocity[:, 0], 0, atol=1e-9)
        assert np.all((heading * a.velocity).sum(1) >= -1e-9)
        parked = veh & _attr(a, "vehicle.parked")
        assert parked.sum() > 5 and (on["drivable_area"] | on["carpark_area"])[parked].all()
        ped = a.labels == CLASSES.index("pedestrian")
        assert ped.sum() > 5 and (on["walkway"] | on["ped_crossing"] | on["carpark_area"])[ped].all()
        static = np.isin(a.labels, [CLASSES.index("barrier"), CLASSES.index("traffic_cone")])
        assert (on["drivable_area"] | on["walkway"])[static].all()
        stopped = ~_attr(a, "vehicle.moving") & ~_attr(a, "pedestrian.moving") & ~_attr(a, "cycle.with_rider")
        assert np.all(np.linalg.norm(a.velocity[stopped & ~veh | parked], axis=1) == 0)


def test_attributes_and_sizes_are_valid(scenes):
    allowed = {
        "car": "vehicle.", "truck": "vehicle.", "construction_vehicle": "vehicle.", "bus": "vehicle.",
        "trailer": "vehicle.", "motorcycle": "cycle.", "bicycle": "cycle.", "pedestrian": "pedestrian.",
    }
    sizes = {c: [] for c in CLASSES}
    for sc in scenes[1]:
        a = sc.actors
        for lab, attr, size, vel in zip(a.labels, a.attrs, a.sizes, a.velocity):
            name, attr_name = CLASSES[lab], ATTRIBUTE_NAMES[attr]
            if name in allowed:
                assert attr_name.startswith(allowed[name]), (name, attr_name)
            else:
                assert attr_name == "", (name, attr_name)
            moving = np.linalg.norm(vel) > 0
            if attr_name in ("vehicle.moving", "pedestrian.moving"):
                assert moving
            if attr_name in ("vehicle.parked", "vehicle.stopped", "pedestrian.standing", "cycle.without_rider"):
                assert not moving
            sizes[name].append(size)
    for name, rows in sizes.items():
        if len(rows) >= 3:
            mean = np.asarray(MEAN_SIZES[name][0])
            np.testing.assert_allclose(np.median(rows, axis=0), mean, rtol=0.3)


def test_no_two_boxes_overlap_at_any_time(scenes):
    cfg, built = scenes
    for sc in built:
        a = sc.actors
        ego = sc.world.roads[sc.route.road]
        for t in np.linspace(cfg.tick_time(-cfg.sweeps), cfg.tick_time((cfg.frames_per_scene - 1) * 10), 7):
            boxes = torch.from_numpy(a.boxes_at(t))
            inter = box_overlap_bev(boxes, boxes, mode="intersection").numpy()
            np.fill_diagonal(inter, 0)
            assert inter.max() == 0, f"overlap at t={t}: {np.argwhere(inter > 0)[:3]}"
            ego_xy = sc.route.pose(sc.world, t)[0, :2]
            clear = ~rects_overlap(ego_xy[None], [EGO_SIZE[:2]], [ego.angle], a.p0 + a.velocity * t, a.sizes[:, :2],
                                   a.yaws)
            assert clear.all()


def test_scene_is_a_function_of_the_seed():
    cfg = SyntheticConfig(scenes=3, frames_per_scene=2, seed=5)
    a, b, c = build_scene(cfg, 1), build_scene(cfg, 1), build_scene(cfg, 2)
    np.testing.assert_array_equal(a.actors.p0, b.actors.p0)
    assert a.world.roads == b.world.roads
    assert a.world.roads != c.world.roads
