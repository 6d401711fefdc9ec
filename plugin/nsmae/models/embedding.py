"""The embedding network: camera branch + lidar branch + fuser, composed by config.

Every detector (BEVFusion, BEVDet, CenterPoint, VFF) is an ``embedding``
sub-module of this class plus task heads, which is what lets NS-MAE pre-train
the embedding alone and a fine-tune config load it by key.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping

import torch
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.registry import MODELS
from nsmae.structures import Geometry, geometry_context
from nsmae.typing import Batch, Tensor


def batch_size(batch: Mapping) -> int:
    """The number of samples in a batch dict."""
    for key in ("sample_idx", "sample_token"):
        if key in batch:
            return len(batch[key])
    if "img" in batch:
        return int(batch["img"].shape[0])
    if "points" in batch:
        return len(batch["points"])
    raise DataError("cannot tell the batch size: the batch has none of sample_idx, sample_token, img, points")


@MODELS.register_module()
class EmbeddingNetwork(nn.Module):
    """Camera branch, lidar branch and fuser; either branch may be absent.

    Args:
        img_backbone: camera encoder config (ResNet, SwinTransformer, TinyConvEncoder or any
            registered encoder returning a tuple of feature maps).
        img_neck: optional neck config (FPN, GeneralizedLSSFPN).
        view_transform: camera-to-BEV transform config (LSSTransform); required with a camera branch.
        pts_voxel_encoder: voxel feature encoder config (HardSimpleVFE, PillarFeatureNet).
        pts_middle_encoder: voxel features -> BEV map (SparseEncoder, PointPillarsScatter).
        fuser: optional fuser config (ConvFuser, ConcatFuser); without one, a single branch's BEV
            map is the fused map and two maps are concatenated.
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector or the
            pre-trainer); every part whose constructor takes ``geometry`` gets it.

    ``forward(batch, img=None, voxels=None, num_points=None, voxel_coords=None, sparse_depth=None)``
    reads the batch keys ``img`` (B, N, 3, H, W), ``cam_intrinsic``, ``cam2lidar``,
    ``img_aug_matrix`` (B, N, 4, 4), ``lidar_aug_matrix`` (B, 4, 4), ``points`` (DepthLSS) and
    ``voxels`` (V, K, F), ``num_points`` (V,), ``voxel_coords`` (V, 4) (b, z, y, x); the keyword
    arguments override them (the pre-trainer passes the MASKED inputs that way and never edits
    the batch). Returns a dict:

    - ``img_feats``: the camera encoder's (and neck's) feature maps, a list of (B*N, C_l, H_l, W_l);
    - ``e_per`` (B, N, C, D, H', W'): the camera frustum embedding e_I^PER;
    - ``depth_probs`` (B, N, D, H', W'): the LSS depth distribution;
    - ``e_img_bev`` (B, C_I, Y, X): e_I^BEV;
    - ``e_lidar_bev`` (B, C_L, Y, X): e_L^BEV;
    - ``bev`` (B, C_F, Y, X): the fused BEV map (rows along y, columns along x).

    Keys of an absent branch are absent.
    """

    def __init__(
        self,
        img_backbone: dict | None = None,
        img_neck: dict | None = None,
        view_transform: dict | None = None,
        pts_voxel_encoder: dict | None = None,
        pts_middle_encoder: dict | None = None,
        fuser: dict | None = None,
        geometry: Geometry | Mapping | None = None,
    ):
        super().__init__()
        ctx = geometry_context(geometry, "EmbeddingNetwork")
        self.geometry = ctx.get("geometry")
        if img_backbone is None and pts_middle_encoder is None:
            raise ConfigError("EmbeddingNetwork needs a camera branch (img_backbone + view_transform), a lidar "
                              "branch (pts_voxel_encoder + pts_middle_encoder), or both")
        if pts_middle_encoder is not None and pts_voxel_encoder is None:
            raise ConfigError("EmbeddingNetwork: pts_middle_encoder is set but pts_voxel_encoder is not "
                              "(e.g. HardSimpleVFE)")
        self.img_backbone = MODELS.build(img_backbone, context=ctx) if img_backbone else None
        self.img_neck = MODELS.build(img_neck, context=ctx) if img_neck else None
        self.view_transform = MODELS.build(view_transform, context=ctx) if view_transform else None
        self.pts_voxel_encoder = MODELS.build(pts_voxel_encoder, context=ctx) if pts_voxel_encoder else None
        self.pts_middle_encoder = MODELS.build(pts_middle_encoder, context=ctx) if pts_middle_encoder else None
        self.fuser = MODELS.build(fuser, context=ctx) if fuser else None
        vfe_args = inspect.signature(self.pts_voxel_encoder.forward).parameters if self.pts_voxel_encoder else {}
        self._vfe_takes_coords = "voxel_coords" in vfe_args
        self._vfe_takes_img = "img_feats" in vfe_args  # voxel-level camera fusion (VFF's VoxelImageFusion)
        if self.img_backbone is not None and self.view_transform is None and not self._vfe_takes_img:
            raise ConfigError("EmbeddingNetwork: img_backbone is set but view_transform is not (e.g. LSSTransform), "
                              "and no voxel encoder takes the image features (e.g. VoxelImageFusion)")
        # Fail at build time where both branches state their grids (custom parts are checked at forward).
        cam_grid = getattr(self.view_transform, "bev_size", None)
        lidar_grid = getattr(self.pts_middle_encoder, "output_shape", None)
        if cam_grid is not None and lidar_grid is not None:
            self._check_grids(tuple(cam_grid)[-2:], tuple(lidar_grid)[-2:])

    @staticmethod
    def _check_grids(cam_grid: tuple, lidar_grid: tuple) -> None:
        if tuple(cam_grid) != tuple(lidar_grid):
            raise ConfigError(
                f"EmbeddingNetwork: the camera BEV map is {tuple(cam_grid)} (Y, X) but the lidar BEV map "
                f"is {tuple(lidar_grid)}; both follow the geometry: make view_transform's bev_stride equal "
                f"the lidar encoder's stride (8 for the SECOND layout)"
            )

    @property
    def has_camera(self) -> bool:
        return self.img_backbone is not None

    @property
    def has_lidar(self) -> bool:
        return self.pts_middle_encoder is not None

    def forward(
        self,
        batch: Batch,
        img: Tensor | None = None,
        voxels: Tensor | None = None,
        num_points: Tensor | None = None,
        voxel_coords: Tensor | None = None,
        sparse_depth: Tensor | None = None,
    ) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        bevs = []
        img_feats = None
        n_samples = batch_size(batch)
        if self.has_camera:
            img = batch["img"] if img is None else img
            if img.dim() != 5:
                raise ValueError(f"EmbeddingNetwork: img must be (B, N, 3, H, W), got {tuple(img.shape)}")
            feats = self.img_backbone(img.flatten(0, 1))  # (B*N, 3, H, W) -> tuple of (B*N, C, H/s, W/s)
            if self.img_neck is not None:
                feats = self.img_neck(feats)
            img_feats = feats
            out["img_feats"] = list(feats)  # (B*N, C_l, H_l, W_l) per level (the FPN perspective render head)
        if self.has_camera and self.view_transform is not None:
            vt = self.view_transform(
                img_feats,
                batch["cam_intrinsic"],
                batch["cam2lidar"],
                batch.get("img_aug_matrix"),
                batch.get("lidar_aug_matrix"),
                points=batch.get("points") if sparse_depth is None else None,
                sparse_depth=sparse_depth,
            )
            out["e_per"] = vt["e_per"]
            out["depth_probs"] = vt["depth_probs"]
            out["e_img_bev"] = vt["e_bev"]
            bevs.append(vt["e_bev"])
        if self.has_lidar:
            voxels = batch["voxels"] if voxels is None else voxels
            num_points = batch["num_points"] if num_points is None else num_points
            voxel_coords = batch["voxel_coords"] if voxel_coords is None else voxel_coords
            if self._vfe_takes_img:
                feats = self.pts_voxel_encoder(voxels, num_points, voxel_coords, img_feats=img_feats, batch=batch)
            elif self._vfe_takes_coords:
                feats = self.pts_voxel_encoder(voxels, num_points, voxel_coords)
            else:
                feats = self.pts_voxel_encoder(voxels, num_points)  # (V, F)
            e_lidar = self.pts_middle_encoder(feats, voxel_coords, n_samples)  # (B, C_L, Y, X)
            out["e_lidar_bev"] = e_lidar
            bevs.append(e_lidar)
        if len(bevs) == 2:
            self._check_grids(tuple(bevs[0].shape[-2:]), tuple(bevs[1].shape[-2:]))
        if self.fuser is not None:
            out["bev"] = self.fuser(bevs)
        else:
            out["bev"] = bevs[0] if len(bevs) == 1 else torch.cat(bevs, dim=1)
        return out
