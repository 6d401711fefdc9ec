"""The conventions every part of nsmae shares, stated once (see docs/dataset_format.md).

Frames: the lidar frame is x forward, y left, z up, in metres; every 3D
quantity of a sample (points, boxes, voxels, BEV grids) is in that sample's
lidar frame unless its name says otherwise. Ego and global frames use the same
axes. Camera frames are OpenCV's: x right, y down, z forward.

Transforms: ``a2b`` is a 4x4 matrix mapping homogeneous column points of frame
a into frame b, ``p_b = a2b @ p_a``; ``lidar2img = K4 @ lidar2cam``.
Augmentations are matrices too: ``img_aug_matrix`` (applied to pixels after
projection) and ``lidar_aug_matrix`` (applied to lidar points).

Boxes: ``(x, y, z, dx, dy, dz, yaw)`` + optional ``(vx, vy)``; centre at the
GEOMETRIC centre, ``dx`` length along the heading, ``dy`` width, ``dz`` height,
``yaw`` counter-clockwise about +z from +x, wrapped to [-pi, pi).

Grids: ``point_cloud_range = [x_min, y_min, z_min, x_max, y_max, z_max]``,
``voxel_size = [vx, vy, vz]``; voxel coordinates are integer ``(b, z, y, x)``;
dense grids ``(B, C, Z, Y, X)``; BEV maps ``(B, C, Y, X)`` with rows along y
and columns along x, origin at ``(x_min, y_min)``. Depth bins
``dbound = [d_min, d_max, step]``: bin i covers [d_min + i step, d_min + (i+1) step).

Masks: 1 (True) = masked out / hidden from the encoder; 0 = visible. Validity
masks of targets are named ``*_valid`` and mean "this target exists".
"""

import math

import numpy as np

#: The ten nuScenes detection classes; a box's label is its index here.
CLASSES = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
#: The six nuScenes BEV map layers, in channel order.
MAP_LAYERS = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
#: nuScenes attribute names; "" where none applies (barrier, traffic_cone).
ATTRIBUTES = (
    "vehicle.moving", "vehicle.parked", "vehicle.stopped",
    "cycle.with_rider", "cycle.without_rider",
    "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down",
)
#: KITTI classes.
KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: The nuScenes camera rig, in the order cameras are stacked (N axis).
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def box_corners(boxes):
    """Corners (M, 8, 3) of (M, >= 7) boxes ``(x, y, z, dx, dy, dz, yaw)`` (NumPy, float64).

    Corners 0-3 are the bottom face counter-clockwise, 4-7 the top face above them; corners 0 and 1 are at
    the front (+dx / 2 along the heading).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, np.asarray(boxes).shape[-1] if np.asarray(boxes).size else 7)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    lx, ly, lz = boxes[:, 3:4] * sx, boxes[:, 4:5] * sy, boxes[:, 5:6] * sz  # (M, 8) each
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    return np.stack([boxes[:, 0:1] + c * lx - s * ly, boxes[:, 1:2] + s * lx + c * ly, boxes[:, 2:3] + lz], axis=-1)


def wrap_angle(yaw):
    """Wrap angles (float, NumPy array or tensor) to [-pi, pi)."""
    return (yaw + math.pi) % (2 * math.pi) - math.pi


__all__ = ["CLASSES", "MAP_LAYERS", "ATTRIBUTES", "KITTI_CLASSES", "NUSCENES_CAMERAS", "box_corners", "wrap_angle"]
