"""The ground floor: the conventions every part of nsmae shares, stated once (docs/conventions.md states them in full).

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

Every layer may import from here; this package imports nothing of nsmae but :mod:`nsmae.errors` and
:mod:`nsmae.fileio`.
"""

from nsmae.structures.arrays import to_numpy
from nsmae.structures.boxes import (
    box_corners,
    points_in_boxes,
    transform_boxes,
    transform_points,
    valid_box_mask,
    wrap_angle,
)
from nsmae.structures.classes import (
    ATTRIBUTES,
    CLASS_COLOURS,
    CLASSES,
    DEFAULT_ATTRIBUTE,
    KITTI_CLASSES,
    MAP_LAYERS,
    NUSCENES_CAMERAS,
    check_same_classes,
    require_classes,
)
from nsmae.structures.geometry import FROM_CONTEXT, Geometry, geometry_context, grid_cells
from nsmae.structures.kitti import (
    check_kitti_anno,
    empty_kitti_anno,
    kitti_anno_from_info,
    kitti_camera_geometry,
    kitti_camera_to_lidar_boxes,
    kitti_to_nsmae_boxes,
    lidar_boxes_to_kitti_anno,
    lidar_to_kitti_camera_boxes,
    nsmae_to_kitti_boxes,
    read_kitti_label,
    write_kitti_label,
)
from nsmae.structures.nuscenes import (
    default_attributes,
    global_boxes_to_lidar,
    lidar_boxes_to_global,
    lidar_boxes_to_nusc,
    nusc_gt_boxes,
    quaternion_to_rotmat,
    rotmat_to_quaternion,
)
from nsmae.structures.sample import camera_block, pose_block, project_to_images

__all__ = [
    "CLASSES",
    "CLASS_COLOURS", "MAP_LAYERS", "ATTRIBUTES", "DEFAULT_ATTRIBUTE", "KITTI_CLASSES", "NUSCENES_CAMERAS",
    "check_same_classes", "require_classes", "box_corners", "wrap_angle", "transform_points", "transform_boxes",
    "points_in_boxes",
    "valid_box_mask",
    "to_numpy", "Geometry", "grid_cells", "geometry_context", "FROM_CONTEXT",
    # nuScenes boxes (structures/nuscenes.py)
    "rotmat_to_quaternion", "quaternion_to_rotmat", "lidar_boxes_to_global", "global_boxes_to_lidar",
    "default_attributes", "lidar_boxes_to_nusc", "nusc_gt_boxes",
    # KITTI labels and boxes (structures/kitti.py)
    "read_kitti_label", "write_kitti_label", "check_kitti_anno", "empty_kitti_anno", "kitti_to_nsmae_boxes",
    "nsmae_to_kitti_boxes", "lidar_to_kitti_camera_boxes", "kitti_camera_to_lidar_boxes", "lidar_boxes_to_kitti_anno",
    "kitti_camera_geometry", "kitti_anno_from_info",
    # the raw sample's camera and pose blocks (structures/sample.py)
    "camera_block", "project_to_images", "pose_block",
]
