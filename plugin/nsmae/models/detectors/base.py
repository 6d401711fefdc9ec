"""Detectors: the ``embedding`` network NS-MAE pre-trains, a BEV decoder and task heads.

Every detector is ``embedding`` (:class:`~nsmae.models.embedding.EmbeddingNetwork`: camera and/or
lidar branch and fuser -> fused BEV map) + ``decoder`` (optional ``backbone`` + ``neck``, e.g. SECOND +
SECONDFPN, as BEVFusion's ``decoder`` and CenterPoint's ``pts_backbone`` / ``pts_neck``) + ``heads``
(``object``: a detection head; ``map``: a BEV segmentation head). The state-dict keys of the
embedding are ``embedding.*`` in the detector and in :class:`~nsmae.models.pretrainers.NSMAEPretrainer`,
so pre-trained weights load by key; ``decoder.*`` and ``heads.*`` are what fine-tuning initialises.

``loss(batch)`` returns the heads' ``loss*`` terms. ``predict(batch)`` returns one dict per sample:

- ``boxes_3d`` (K, 9 or 7), ``scores_3d`` (K,), ``labels_3d`` (K,): lidar frame of the ORIGINAL sample
  (the inverse of ``batch['lidar_aug_matrix']`` is applied, so test-time augmentation cannot leak into
  the boxes), CPU tensors; labels index ``classes``;
- ``masks_bev`` (C, Y, X) layer probabilities with a map head.

Boxes leave a detector in the sample's lidar frame only: the benchmark forms (nuScenes submission boxes
in the global frame, KITTI labels in the camera frame) are made by the metrics
(:mod:`nsmae.evaluation.nuscenes`, :mod:`nsmae.evaluation.kitti`) from the batch's poses and calibration.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.embedding import batch_size
from nsmae.registry import MODELS
from nsmae.structures import MAP_LAYERS, Geometry, geometry_context, require_classes, to_numpy, transform_boxes
from nsmae.typing import Batch, Tensor

__all__ = ["BEVDetector3D", "BEVFusion", "BEVDet", "CenterPoint", "VFFSECOND"]


class BEVDecoder(nn.Module):
    """Optional BEV ``backbone`` (multi-scale, e.g. SECOND) and ``neck`` (e.g. SECONDFPN) after the fuser."""

    def __init__(self, backbone: Mapping | None = None, neck: Mapping | None = None):
        super().__init__()
        if neck is not None and backbone is None:
            raise ConfigError("decoder: a neck needs a backbone (e.g. backbone=dict(type='SECOND', ...))")
        self.backbone = MODELS.build(backbone) if backbone else None
        self.neck = MODELS.build(neck) if neck else None

    def forward(self, x: Tensor) -> Tensor:
        if self.backbone is None:
            return x
        feats = self.backbone(x)
        if self.neck is not None:
            return self.neck(feats)
        return feats[-1] if isinstance(feats, (tuple, list)) else feats


class BEVDetector3D(nn.Module):
    """Base of the BEV detectors (see the module docstring).

    Args:
        embedding: the embedding network config (``EmbeddingNetwork``).
        decoder: ``dict(backbone=..., neck=...)`` or None (the heads read the fused map).
        heads: ``dict(object=<detection head>, map=<BEVSegHead>)``, either optional (at least one).
        classes: detection class names (labels index them).
        map_classes: the map layers of the ``map`` head.
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the runner /
            :func:`nsmae.apis.build_model`); the embedding's parts and the heads get it, so no part
            restates a grid.
    """

    #: modalities the embedding must have (checked at build time)
    modalities: tuple[str, ...] = ()
    #: key prefixes of the task heads: a ``load_from`` need not fill them (a fine-tune may change the classes)
    TASK_HEADS: tuple[str, ...] = ("heads.",)

    def __init__(
        self,
        embedding: Mapping,
        decoder: Mapping | None = None,
        heads: Mapping | None = None,
        classes: Sequence[str] | None = None,
        map_classes: Sequence[str] = MAP_LAYERS,
        geometry: Geometry | Mapping | None = None,
    ):
        super().__init__()
        name = type(self).__name__
        heads = dict(heads or {})
        unknown = set(heads) - {"object", "map"}
        if unknown:
            raise ConfigError(f"{name}: heads has unknown entries {sorted(unknown)}; use 'object' and/or 'map'")
        heads = {k: v for k, v in heads.items() if v is not None}
        if not heads:
            raise ConfigError(f"{name}: give at least one task head: heads=dict(object=..., map=...)")
        geo = geometry_context(geometry, name)
        self.geometry = geo.get("geometry")
        self.embedding = MODELS.build(embedding, context=geo)
        for m in self.modalities:
            has = self.embedding.has_camera if m == "camera" else self.embedding.has_lidar
            if not has:
                raise ConfigError(f"{name} needs a {m} branch in its embedding network "
                                  f"({'img_backbone + view_transform' if m == 'camera' else 'pts_* encoders'})")
        self.decoder = BEVDecoder(**(decoder or {}))
        if "object" in heads:
            classes = require_classes(classes, f"{name} (its object head)")
        self.classes = None if classes is None else tuple(classes)
        head_ctx = {"object": {**geo, "classes": self.classes}, "map": {**geo, "map_classes": tuple(map_classes)}}
        self.heads = nn.ModuleDict({k: MODELS.build(v, context=head_ctx[k]) for k, v in heads.items()})
        self.map_classes = tuple(map_classes)

    # ------------------------------------------------------------------ features
    def extract_feat(self, batch: Batch) -> Tensor:
        """The decoded BEV map (B, C, Y, X) the heads read."""
        emb = self.embedding(batch)
        return self.decoder(emb["bev"])

    # ------------------------------------------------------------------ training
    def loss(self, batch: Batch) -> dict[str, Tensor]:
        feats = self.extract_feat(batch)
        losses: dict[str, Tensor] = {}
        if "object" in self.heads:
            for key in ("gt_bboxes_3d", "gt_labels_3d"):
                if key not in batch:
                    raise DataError(f"{type(self).__name__}.loss: the batch has no {key!r} (it has {sorted(batch)});"
                                    f" is the dataset in test mode or without annotations?")
            head = self.heads["object"]
            losses.update(head.loss(head(feats), batch["gt_bboxes_3d"], batch["gt_labels_3d"]))
        if "map" in self.heads:
            if "gt_masks_bev" not in batch:
                raise DataError(f"{type(self).__name__}.loss: the map head needs 'gt_masks_bev' but the batch has "
                                f"none: add LoadMapMasks to the pipeline, and check the dataset has map rasters "
                                f"(nuScenes: the map expansion)")
            head = self.heads["map"]
            losses.update(head.loss(head(feats), batch["gt_masks_bev"], batch.get("gt_masks_bev_valid")))
        return losses

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict(self, batch: Batch) -> list[dict]:
        feats = self.extract_feat(batch)
        n = batch_size(batch)
        results: list[dict] = [{} for _ in range(n)]
        if "object" in self.heads:
            head = self.heads["object"]
            dets = head.predict(head(feats))
            for i, det in enumerate(dets):
                results[i].update(self._format_boxes(batch, i, det))
        if "map" in self.heads:
            head = self.heads["map"]
            masks = head.predict(head(feats)).float().cpu()
            for i in range(n):
                results[i]["masks_bev"] = masks[i]
        return results

    def _format_boxes(self, batch: Batch, i: int, det: Mapping) -> dict:
        """Sample i's detections as CPU tensors in the lidar frame of the original sample.

        The head predicts in the (test-time augmented) frame of its input; the inverse of
        ``batch['lidar_aug_matrix'][i]`` (a similarity) maps the boxes back (:func:`nsmae.structures.transform_boxes`).
        """
        boxes = det["boxes_3d"].detach().float().cpu()
        scores = det["scores_3d"].detach().float().cpu()
        labels = det["labels_3d"].detach().long().cpu()
        aug = batch.get("lidar_aug_matrix")
        if aug is not None and len(boxes):
            inv = np.linalg.inv(to_numpy(aug[i]))
            if not np.allclose(inv, np.eye(4)):
                boxes = torch.from_numpy(transform_boxes(boxes.numpy().astype(np.float64), inv)).float()
        return {"boxes_3d": boxes, "scores_3d": scores, "labels_3d": labels}


@MODELS.register_module()
class BEVFusion(BEVDetector3D):
    """Camera + lidar BEV fusion (Liu et al. 2023): LSS camera branch, voxel lidar branch, conv fuser,
    SECOND + SECONDFPN decoder, a detection head (TransFusionHead as the paper, or CenterHead) and a map head."""

    modalities = ("camera", "lidar")


@MODELS.register_module()
class BEVDet(BEVDetector3D):
    """Camera-only BEV detection (Huang et al. 2021): image encoder, LSS view transform, BEV decoder, CenterHead."""

    modalities = ("camera",)


@MODELS.register_module()
class CenterPoint(BEVDetector3D):
    """Lidar-only CenterPoint (Yin et al. 2021): voxel encoder, sparse encoder, SECOND + SECONDFPN, CenterHead."""

    modalities = ("lidar",)


@MODELS.register_module()
class VFFSECOND(BEVDetector3D):
    """VFF (Li et al. 2022) with the SECOND head on KITTI: camera features fused into the voxel features
    (``VoxelImageFusion`` as the embedding's voxel encoder), sparse encoder, SECOND decoder, AnchorHead3D.
    :class:`~nsmae.evaluation.kitti.KittiMetric` scores its boxes as KITTI labels."""

    modalities = ("lidar",)
