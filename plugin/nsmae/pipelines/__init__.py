"""The data pipeline: TRANSFORMS steps ``results = step(results)`` on one sample dict.

A pipeline is a list of TRANSFORMS configs run in order by :class:`Compose`
(``MultiModalDataset(pipeline=[...])``); ``multimodal_collate`` (FUNCTIONS,
:mod:`nsmae.datasets.collate`) makes the batch. Typical order: ``LoadMultiViewImages``, ``LoadPoints``,
``LoadMapMasks``, ``ImageAug3D``, ``GlobalRotScaleTrans``, ``RandomFlip3D``,
``PointsRangeFilter``, ``ObjectRangeFilter``, ``ObjectNameFilter``,
``MakeDepthTargets``, ``Voxelize``, ``NormalizeImages``. Geometric
augmentations must precede ``MakeDepthTargets`` and ``Voxelize`` (they refuse
to run after them).

Conventions: lidar frame x forward, y left, z up (metres); pixel coordinates
(u, v) with integer values at pixel centres (OpenCV); ``a2b`` maps frame a
into frame b. Augmentations are recorded as matrices and never folded into the
calibration: an augmented lidar point ``p`` projects to the augmented image at
``img_aug_matrix @ persp(lidar2img @ inv(lidar_aug_matrix) @ p)`` where
``persp(x, y, z, 1) = (x / z, y / z, z, 1)`` (see
:func:`nsmae.pipelines.targets.project_to_images`).

Batch keys (after ``multimodal_collate``; B samples, N cameras)
-----------------------------------------------------------------
Images
    ``img`` (B, N, 3, H, W) float32: RGB, normalised by ``NormalizeImages``
    (in [0, 1] without it); ``img_norm_mean`` / ``img_norm_std`` (B, 3)
    float32: the colour target is ``img * std + mean`` (per channel);
    ``img_shape`` (B, N, 2) int64 (H, W).
Matrices (float32)
    ``cam_intrinsic`` (B, N, 4, 4) (K top-left), ``cam2lidar``, ``lidar2cam``,
    ``lidar2img = cam_intrinsic @ lidar2cam`` (B, N, 4, 4), ``cam2ego``
    (B, N, 4, 4): the calibration, never changed by augmentation;
    ``img_aug_matrix`` (B, N, 4, 4) on ``(u, v, d, 1)``: ``pixel' = A @ pixel``;
    ``lidar_aug_matrix`` (B, 4, 4): ``p_aug = M @ p``.
    Float64: ``lidar2ego``, ``ego2global`` (B, 4, 4), ``ego_translation`` (B, 3).
Points and voxels
    ``points``: list of B (P_b, F) float32 (x, y, z, file features...,
    ``time_lag`` last when ``LoadPoints(time_lag=True)``), in the augmented lidar frame;
    ``voxels`` (V, K, F) zero padded, ``num_points`` (V,) int64, ``voxel_coords``
    (V, 4) int64 ``(b, z, y, x)`` (V over the whole batch).
Labels
    ``gt_bboxes_3d``: list of B (M_b, 9) float32 ``(x, y, z, dx, dy, dz, yaw, vx, vy)``
    (geometric centre, augmented lidar frame); ``gt_labels_3d``: list of B
    (M_b,) int64; ``gt_names`` / ``gt_attrs`` / ``gt_instance_ids``: lists of B
    object arrays; ``gt_masks_bev`` (B, 6, Y, X) uint8 0/1 (rows along y,
    columns along x, origin (x_min, y_min); absent when no sample has a map,
    plus ``gt_masks_bev_valid`` (B,) when only some have one).
Reconstruction targets (metres, float32; from the unmasked points)
    ``depth_per_target`` (B, N, H', W') camera-z depth at stride k
    (H' = ceil(H / k)), 0 where ``depth_per_valid`` (B, N, H', W') bool is False;
    ``depth_bev_target`` (B, Y, X): distance from ``z_max`` down to the top face
    of the highest occupied voxel, with ``depth_bev_valid`` (B, Y, X) bool.
Identity and evaluation
    ``sample_idx`` (B,) int64, ``sample_token`` list of B str; with
    ``with_nusc_gt``: ``gt_nusc_boxes`` (list of B lists of nuScenes GT box
    dicts) for :class:`~nsmae.evaluation.nuscenes.NuScenesMetric`.
Bookkeeping
    ``num_nonfinite_points`` (B,) points dropped for NaN / inf; ``point_features``,
    ``time_lag_dim``, ``img_aug_params``, ``flip_bev``, paths: lists.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from nsmae.errors import DataError
from nsmae.pipelines.image_aug import ImageAug3D, NormalizeImages
from nsmae.pipelines.loading import LoadMapMasks, LoadMultiViewImages, LoadPoints
from nsmae.pipelines.targets import MakeDepthTargets, project_to_images
from nsmae.pipelines.transforms_3d import (
    GlobalRotScaleTrans,
    ObjectNameFilter,
    ObjectRangeFilter,
    PointsRangeFilter,
    RandomFlip3D,
    Voxelize,
)
from nsmae.registry import TRANSFORMS

__all__ = [
    "Compose",
    "LoadMultiViewImages",
    "LoadPoints",
    "LoadMapMasks",
    "ImageAug3D",
    "NormalizeImages",
    "GlobalRotScaleTrans",
    "RandomFlip3D",
    "PointsRangeFilter",
    "ObjectRangeFilter",
    "ObjectNameFilter",
    "Voxelize",
    "MakeDepthTargets",
    "project_to_images",
]


@TRANSFORMS.register_module()
class Compose:
    """Run steps in order; each is a TRANSFORMS config dict or a callable ``results -> results``.

    ``context`` (the dataset's ``geometry`` / ``classes``) is handed to each step whose constructor takes it
    (:meth:`nsmae.registry.Registry.build`)."""

    def __init__(self, transforms: Sequence[Mapping | Callable], context: Mapping | None = None):
        self.transforms = []
        for i, t in enumerate(transforms):
            if isinstance(t, Mapping):
                t = TRANSFORMS.build(t, path=f"pipeline[{i}]", context=context)
            elif not callable(t):
                raise DataError(f"pipeline[{i}] must be a TRANSFORMS config dict or a callable, got {t!r}")
            self.transforms.append(t)

    def __call__(self, results: dict) -> dict:
        for t in self.transforms:
            out = t(results)
            if not isinstance(out, dict):
                raise DataError(f"pipeline step {type(t).__name__} returned {type(out).__name__}, not the results dict")
            results = out
        return results

    def __repr__(self) -> str:
        return "Compose([" + ", ".join(type(t).__name__ for t in self.transforms) + "])"
