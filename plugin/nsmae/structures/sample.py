"""The camera and pose blocks of a raw sample dict, built in one place for every dataset.

:class:`~nsmae.datasets.MultiModalDataset` (from an info file) and :class:`~nsmae.datasets.mcap.McapDataset`
(from a robot log) hand the pipeline the same keys (docs/dataset_format.md; the frames and matrix conventions
are in docs/conventions.md, "Frames" and "Transforms"). The maths is done in float64 and the camera matrices
are cast to float32 once at the end, so both datasets give the same bits for the same calibration.
:func:`project_to_images` is the NumPy projection of lidar points through those blocks (depth targets,
drawings); ``nsmae.models.view_transforms.lss.project_points_to_depth`` is its torch twin, and a test holds
the two to a float64 reference.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nsmae.structures.arrays import to_numpy

__all__ = ["camera_block", "pose_block", "project_to_images"]


def camera_block(cam_intrinsic: Any, cam2lidar: Any, cam2ego: Any, img_sizes: Any) -> dict[str, np.ndarray]:
    """The camera matrices of N cameras, as the pipeline reads them.

    Args:
        cam_intrinsic: N 3x3 pinhole matrices K (nested lists, arrays).
        cam2lidar: N 4x4 camera (OpenCV axes) -> lidar transforms.
        cam2ego: N 4x4 camera -> ego transforms.
        img_sizes: N ``(H, W)`` image sizes, px.

    Returns:
        ``img_sizes`` (N, 2) int64; float32 ``cam_intrinsic`` (N, 4, 4) (K in the top-left of an identity),
        ``cam2lidar``, ``lidar2cam`` (its inverse, taken in float64), ``lidar2img = K4 @ lidar2cam``,
        ``cam2ego``; ``img_aug_matrix`` (N, 4, 4) identities (image augmentations compose into it).
    """
    k = to_numpy(cam_intrinsic).reshape(-1, 3, 3)
    n = len(k)
    k4 = np.tile(np.eye(4), (n, 1, 1))
    k4[:, :3, :3] = k
    c2l = to_numpy(cam2lidar).reshape(n, 4, 4)
    lidar2cam = np.linalg.inv(c2l)
    return {
        "img_sizes": np.array(img_sizes, dtype=np.int64).reshape(n, 2),
        "cam_intrinsic": k4.astype(np.float32),
        "cam2lidar": c2l.astype(np.float32),
        "lidar2cam": lidar2cam.astype(np.float32),
        "lidar2img": (k4 @ lidar2cam).astype(np.float32),
        "cam2ego": to_numpy(cam2ego).reshape(n, 4, 4).astype(np.float32),
        "img_aug_matrix": np.tile(np.eye(4, dtype=np.float32), (n, 1, 1)),
    }


def pose_block(lidar2ego: Any, ego2global: Any) -> dict[str, np.ndarray]:
    """The sample's poses and its (not yet augmented) lidar frame.

    Returns:
        ``lidar_aug_matrix`` (4, 4) float32 identity (lidar augmentations compose into it); float64
        ``lidar2ego`` and ``ego2global`` (4, 4); ``ego_translation`` (3,) float64, the ego position in the
        global frame (a copy of ``ego2global[:3, 3]``).
    """
    e2g = to_numpy(ego2global)
    return {
        "lidar_aug_matrix": np.eye(4, dtype=np.float32),
        "lidar2ego": to_numpy(lidar2ego),
        "ego2global": e2g,
        "ego_translation": e2g[:3, 3].copy(),
    }


def project_to_images(xyz: np.ndarray, lidar2img: np.ndarray, img_aug_matrix: np.ndarray | None = None,
                      lidar_aug_matrix: np.ndarray | None = None) -> np.ndarray:
    """Pixels and depths of (augmented) lidar points in every camera: (P, 3) -> (N, P, 3) ``(u, v, d)``.

    ``(u, v)`` are OpenCV pixel coordinates of the (augmented) image, integer
    at pixel centres; ``d`` is the camera-frame z (metres, the depth along the
    optical axis; <= 0 behind the camera). Computed in float64 as
    ``img_aug @ persp(lidar2img @ inv(lidar_aug) @ p)``.
    """
    p = np.asarray(xyz, dtype=np.float64)
    if lidar_aug_matrix is not None:
        inv = np.linalg.inv(np.asarray(lidar_aug_matrix, dtype=np.float64))
        p = p @ inv[:3, :3].T + inv[:3, 3]
    l2i = np.asarray(lidar2img, dtype=np.float64)  # (N, 4, 4)
    # matmul, not einsum: numpy's einsum runs these contractions without BLAS, 10x slower (the data pipeline's
    # largest cost at 24k points x 6 cameras)
    cam = np.matmul(p, l2i[:, :3, :3].transpose(0, 2, 1)) + l2i[:, None, :3, 3]  # (N, P, 3)
    d = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[..., :2] / d[..., None]
    if img_aug_matrix is not None:
        a = np.asarray(img_aug_matrix, dtype=np.float64)  # (N, 4, 4) acting on (u, v, d, 1)
        uv = np.matmul(uv, a[:, :2, :2].transpose(0, 2, 1)) + a[:, None, :2, 2] * d[..., None] + a[:, None, :2, 3]
    return np.concatenate([uv, d[..., None]], axis=-1)
