"""``VoxelImageFusion``: camera features sampled at the voxel centres and fused into a voxel feature encoder.

VFF-SECOND's camera branch, in its point-decoration form: every (non-empty) voxel's centre is
projected into every camera, the image feature map (ResNet-50 C3, or an FPN level) is sampled
bilinearly there, averaged over the cameras that see the voxel, reduced with a linear layer and fused
into the wrapped voxel feature encoder's output before the sparse encoder. The module stands in
for ``EmbeddingNetwork``'s ``pts_voxel_encoder`` and returns ``(V, out_channels)`` like any VFE.

Geometry (the conventions of ``nsmae.structures`` and ``nsmae.pipelines``):

- Voxel ``(b, z, y, x)`` has its centre at ``point_cloud_range[:3] + ((x, y, z) + 0.5) * voxel_size`` in the
  (augmented) lidar frame where the batch's points and voxels live.
- An augmented lidar point ``p`` projects to the augmented image at
  ``img_aug_matrix @ persp(lidar2img @ inv(lidar_aug_matrix) @ p)``, ``persp(x, y, z, 1) =
  (x / z, y / z, z, 1)``; ``lidar2img = cam_intrinsic @ lidar2cam`` is the calibration, never touched
  by augmentation (the same chain as :func:`nsmae.pipelines.targets.project_to_images` and the inverse
  of :meth:`nsmae.models.view_transforms.lss.LSSTransform.get_geometry`).
- Pixel coordinates are OpenCV's (integer at pixel centres) in the ``image_size`` ``(H, W)`` augmented
  image; the feature map covers the whole image, so pixel ``u`` is ``F.grid_sample``'s normalised
  ``(u + 0.5) / W * 2 - 1`` with ``align_corners=False`` whatever the stride: feature pixel ``w`` of a
  ``W'``-wide map sits at ``u = (w + 0.5) W / W' - 0.5`` as in ``LSSTransform``.
- A camera sees a voxel when the centre's camera depth is ``> min_depth`` and its pixel lies in
  ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``; border pixels read the edge features (``padding_mode='border'``).
  The sampled features are averaged over the cameras that see the voxel; a voxel no camera sees gets zeros.

Fusion: ``img = Linear(img_channels, reduced_channels)(sampled)``; ``fusion='concat'``:
``Linear(vfe_channels + reduced_channels, out_channels)(cat(vfe, img))``; ``fusion='sum'``:
``vfe + img`` (``reduced_channels = out_channels = vfe_channels``).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.registry import MODELS
from nsmae.structures import Geometry
from nsmae.typing import Tensor

__all__ = ["VoxelImageFusion"]


def _matrix(batch: Mapping, key: str, shape: tuple[int, ...]) -> Tensor:
    value = batch[key]
    if not isinstance(value, Tensor):
        raise TypeError(f"VoxelImageFusion: batch[{key!r}] must be a tensor of shape {shape}, got "
                        f"{type(value).__name__}")
    if tuple(value.shape) != shape:
        if key == "cam_intrinsic" and tuple(value.shape) == shape[:-2] + (3, 3):
            k4 = torch.eye(4, dtype=torch.float64, device=value.device).expand(*shape).clone()
            k4[..., :3, :3] = value.double()
            return k4
        raise ValueError(f"VoxelImageFusion: batch[{key!r}] must have shape {shape}, got {tuple(value.shape)}")
    return value.double()


@MODELS.register_module()
class VoxelImageFusion(nn.Module):
    """A voxel feature encoder whose output is fused with image features sampled at the voxel centres.

    Args:
        voxel_encoder: config of the wrapped VFE (``HardSimpleVFE``, ``PillarFeatureNet``, ...); it gets the
            same ``geometry``.
        geometry: the :class:`~nsmae.structures.Geometry` of the voxel grid (handed down by the detector).
        image_size: ``(H, W)`` of the (augmented) input images.
        img_channels: channels of the image feature map (512 for ResNet-50 C3, 256 for an FPN level).
        reduced_channels: channels of the image features after the reduction layer (``concat`` only).
        out_channels: output channels (default: the VFE's, so the middle encoder's ``in_channels`` stays).
        fusion: ``'concat'`` (concatenate, then a linear layer) or ``'sum'`` (add the reduced image features).
        vfe_channels: the VFE's output channels when it has neither ``out_channels`` nor ``num_features``.
        img_feat_index: which map of a tuple / list of image feature maps to sample.
        min_depth: a camera sees a voxel centre only at a camera depth above this (metres).

    ``forward(voxels, num_points, voxel_coords, img_feats, batch)``: see :meth:`forward`.
    """

    def __init__(
        self,
        voxel_encoder: dict,
        image_size: Sequence[int],
        img_channels: int,
        reduced_channels: int = 16,
        out_channels: int | None = None,
        fusion: str = "concat",
        vfe_channels: int | None = None,
        img_feat_index: int = 0,
        min_depth: float = 1e-3,
        geometry: Geometry | Mapping | None = None,
    ):
        super().__init__()
        self.geometry = Geometry.build(geometry, "VoxelImageFusion")
        if len(image_size) != 2 or min(int(s) for s in image_size) < 1:
            raise ConfigError(f"VoxelImageFusion: image_size must be (H, W) of positive ints, got {list(image_size)!r}")
        if fusion not in ("concat", "sum"):
            raise ConfigError(f"VoxelImageFusion: fusion must be 'concat' or 'sum', got {fusion!r}")
        self.vfe = MODELS.build(voxel_encoder, context={"geometry": self.geometry})
        self._vfe_takes_coords = "voxel_coords" in inspect.signature(self.vfe.forward).parameters
        if vfe_channels is None:
            vfe_channels = getattr(self.vfe, "out_channels", None) or getattr(self.vfe, "num_features", None)
        if not isinstance(vfe_channels, int) or vfe_channels < 1:
            raise ConfigError(f"VoxelImageFusion: cannot tell the output channels of {type(self.vfe).__name__} "
                              f"(it has no out_channels / num_features); set vfe_channels")
        self.vfe_channels = int(vfe_channels)
        self.fusion = fusion
        self.out_channels = self.vfe_channels if out_channels is None else int(out_channels)
        if fusion == "sum":
            if self.out_channels != self.vfe_channels:
                raise ConfigError(f"VoxelImageFusion: fusion='sum' keeps the VFE's {self.vfe_channels} channels, "
                                  f"got out_channels={out_channels}")
            self.reduced_channels = self.vfe_channels
        else:
            self.reduced_channels = int(reduced_channels)
        self.img_channels = int(img_channels)
        self.point_cloud_range = list(self.geometry.point_cloud_range)
        self.voxel_size = list(self.geometry.voxel_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.img_feat_index = int(img_feat_index)
        self.min_depth = float(min_depth)
        self.img_reduce = nn.Linear(self.img_channels, self.reduced_channels)
        self.fuse = nn.Linear(self.vfe_channels + self.reduced_channels, self.out_channels) if fusion == "concat" \
            else None

    # ------------------------------------------------------------------ geometry
    def voxel_centers(self, voxel_coords: Tensor) -> Tensor:
        """``(V, 3)`` float64 lidar-frame centres ``(x, y, z)`` of ``(V, 4)`` ``(b, z, y, x)`` voxel coordinates."""
        origin = torch.tensor(self.point_cloud_range[:3], dtype=torch.float64, device=voxel_coords.device)
        size = torch.tensor(self.voxel_size, dtype=torch.float64, device=voxel_coords.device)
        return origin + (voxel_coords[:, [3, 2, 1]].double() + 0.5) * size

    @staticmethod
    def camera_matrices(batch: Mapping) -> tuple[Tensor, Tensor, Tensor]:
        """``lidar2img`` ``(B, N, 4, 4)``, ``img_aug_matrix`` ``(B, N, 4, 4)`` and ``lidar_aug_matrix``
        ``(B, 4, 4)`` of a batch as float64 (identities for absent augmentations). ``lidar2img`` is read, or
        made as ``cam_intrinsic @ lidar2cam`` (``lidar2cam`` or ``inv(cam2lidar)``)."""
        if not isinstance(batch, Mapping):
            raise TypeError(f"VoxelImageFusion: batch must be the batch dict, got {type(batch).__name__}")
        ref = next((batch[k] for k in ("lidar2img", "lidar2cam", "cam2lidar") if k in batch), None)
        if not isinstance(ref, Tensor) or ref.dim() != 4:
            raise DataError("VoxelImageFusion: the batch needs lidar2img (B, N, 4, 4), or cam_intrinsic with "
                            "lidar2cam / cam2lidar (B, N, 4, 4)")
        b, n = ref.shape[:2]
        if "lidar2img" in batch:
            lidar2img = _matrix(batch, "lidar2img", (b, n, 4, 4))
        else:
            if "cam_intrinsic" not in batch:
                raise DataError("VoxelImageFusion: the batch has no lidar2img and no cam_intrinsic")
            k4 = _matrix(batch, "cam_intrinsic", (b, n, 4, 4))
            l2c = _matrix(batch, "lidar2cam", (b, n, 4, 4)) if "lidar2cam" in batch else torch.linalg.inv(
                _matrix(batch, "cam2lidar", (b, n, 4, 4)))
            lidar2img = k4 @ l2c
        eye = torch.eye(4, dtype=torch.float64, device=ref.device)
        ida = _matrix(batch, "img_aug_matrix", (b, n, 4, 4)) if batch.get("img_aug_matrix") is not None \
            else eye.expand(b, n, 4, 4)
        bda = _matrix(batch, "lidar_aug_matrix", (b, 4, 4)) if batch.get("lidar_aug_matrix") is not None \
            else eye.expand(b, 4, 4)
        return lidar2img, ida, bda

    def _feature_map(self, img_feats, batch_size: int, cams: int) -> Tensor:
        if isinstance(img_feats, (list, tuple)):
            if not -len(img_feats) <= self.img_feat_index < len(img_feats):
                raise DataError(f"VoxelImageFusion: img_feat_index={self.img_feat_index} but img_feats has "
                                f"{len(img_feats)} maps")
            img_feats = img_feats[self.img_feat_index]
        if not isinstance(img_feats, Tensor) or img_feats.dim() not in (4, 5):
            got = tuple(img_feats.shape) if isinstance(img_feats, Tensor) else type(img_feats).__name__
            error = ValueError if isinstance(img_feats, Tensor) else TypeError
            raise error(f"VoxelImageFusion: img_feats must be (B*N, C, H', W') or (B, N, C, H', W'), got {got}")
        x = img_feats.reshape(-1, *img_feats.shape[-3:])  # (B*N, C, H', W')
        if x.shape[0] != batch_size * cams or x.shape[1] != self.img_channels:
            raise DataError(f"VoxelImageFusion: img_feats of shape {tuple(img_feats.shape)} do not fit B={batch_size} "
                            f"samples x N={cams} cameras with img_channels={self.img_channels}")
        return x.view(batch_size, cams, *x.shape[1:])  # (B, N, C, H', W')

    def sample_image_features(self, voxel_coords: Tensor, img_feats: Tensor | Sequence[Tensor],
                              batch: Mapping) -> tuple[Tensor, Tensor]:
        """Image features at the voxel centres, averaged over the cameras that see them.

        Args:
            voxel_coords: ``(V, 4)`` integer ``(b, z, y, x)``.
            img_feats: ``(B * N, C, H', W')`` (camera-major within each sample), ``(B, N, C, H', W')``, or a
                tuple / list of such maps (``img_feat_index`` picks one).
            batch: the batch dict (``lidar2img`` or ``cam_intrinsic`` + ``lidar2cam`` / ``cam2lidar``;
                optional ``img_aug_matrix``, ``lidar_aug_matrix``).

        Returns:
            ``(V, C)`` sampled features (dtype of ``img_feats``; zeros where no camera sees the voxel) and
            ``(V,)`` long: how many cameras see each voxel.
        """
        lidar2img, ida, bda = self.camera_matrices(batch)
        n_batch, cams = lidar2img.shape[:2]
        feats = self._feature_map(img_feats, n_batch, cams)
        if not isinstance(voxel_coords, Tensor) or voxel_coords.dim() != 2 or voxel_coords.shape[1] != 4:
            got = tuple(voxel_coords.shape) if isinstance(voxel_coords, Tensor) else type(voxel_coords).__name__
            error = ValueError if isinstance(voxel_coords, Tensor) else TypeError
            raise error(f"VoxelImageFusion: voxel_coords must be (V, 4) (b, z, y, x), got {got}")
        if voxel_coords.shape[0] and not 0 <= int(voxel_coords[:, 0].min()) <= int(voxel_coords[:, 0].max()) < n_batch:
            raise ValueError(f"VoxelImageFusion: voxel_coords batch indices span [{int(voxel_coords[:, 0].min())}, "
                             f"{int(voxel_coords[:, 0].max())}] but the camera matrices hold {n_batch} samples")
        h, w = self.image_size
        centers = self.voxel_centers(voxel_coords)
        xyz1 = torch.cat([centers, centers.new_ones(len(centers), 1)], dim=1)  # (V, 4)
        lidar2img, ida, bda = lidar2img.to(centers.device), ida.to(centers.device), bda.to(centers.device)
        idx_all, val_all, cnt_all = [], [], []
        for b in range(n_batch):  # a handful of samples; everything inside is vectorised over cameras and voxels
            idx = (voxel_coords[:, 0] == b).nonzero().squeeze(1)
            if idx.numel() == 0:
                continue
            p = xyz1[idx] @ torch.linalg.inv(bda[b]).T  # (V_b, 4) un-augmented lidar frame
            cam = torch.einsum("nij,vj->nvi", lidar2img[b], p)  # (N, V_b, 4): (u d, v d, d, 1)
            depth = cam[..., 2]
            safe = depth.clamp(min=self.min_depth)
            uvd1 = torch.stack([cam[..., 0] / safe, cam[..., 1] / safe, depth, torch.ones_like(depth)], -1)
            pix = torch.einsum("nij,nvj->nvi", ida[b], uvd1)  # (N, V_b, 4) augmented pixel
            u, v = pix[..., 0], pix[..., 1]
            seen = (depth > self.min_depth) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
            grid = torch.stack([(u + 0.5) / w * 2 - 1, (v + 0.5) / h * 2 - 1], -1)  # (N, V_b, 2)
            grid = torch.where(seen[..., None], grid, torch.zeros_like(grid)).to(feats.dtype)
            sampled = F.grid_sample(feats[b], grid[:, None], mode="bilinear", padding_mode="border",
                                    align_corners=False)  # (N, C, 1, V_b)
            sampled = sampled[:, :, 0].permute(0, 2, 1)  # (N, V_b, C)
            count = seen.sum(0)  # (V_b,)
            total = (sampled * seen[..., None].to(sampled.dtype)).sum(0)  # (V_b, C)
            idx_all.append(idx)
            val_all.append(total / count.clamp(min=1)[:, None].to(total.dtype))
            cnt_all.append(count)
        out = feats.new_zeros(voxel_coords.shape[0], feats.shape[2])
        counts = torch.zeros(voxel_coords.shape[0], dtype=torch.long, device=voxel_coords.device)
        if idx_all:
            idx = torch.cat(idx_all)
            out = out.index_copy(0, idx, torch.cat(val_all))
            counts = counts.index_copy(0, idx, torch.cat(cnt_all))
        return out, counts

    # ------------------------------------------------------------------ forward
    def forward(self, voxels: Tensor, num_points: Tensor, voxel_coords: Tensor,
                img_feats: Tensor | Sequence[Tensor] | None = None, batch: Mapping | None = None) -> Tensor:
        """Encode the voxels and fuse the image features sampled at their centres.

        Args:
            voxels: ``(V, K, F)`` points per voxel; num_points: ``(V,)``; voxel_coords: ``(V, 4)`` ``(b, z, y, x)``.
            img_feats: the camera backbone's (or neck's) maps for the batch's ``B * N`` images (see
                :meth:`sample_image_features`).
            batch: the batch dict holding the camera matrices.

        Returns:
            ``(V, out_channels)`` fused voxel features.
        """
        if img_feats is None or batch is None:
            raise ValueError("VoxelImageFusion needs img_feats (the camera backbone's feature maps) and the batch "
                             "(camera matrices); EmbeddingNetwork passes them when the voxel encoder's forward takes "
                             "img_feats")
        if self._vfe_takes_coords:
            vfe = self.vfe(voxels, num_points, voxel_coords)
        else:
            vfe = self.vfe(voxels, num_points)  # (V, C_vfe)
        if vfe.dim() != 2 or vfe.shape[1] != self.vfe_channels:
            raise ValueError(f"VoxelImageFusion: the voxel encoder returned {tuple(vfe.shape)}, expected "
                             f"(V, {self.vfe_channels})")
        sampled, _ = self.sample_image_features(voxel_coords, img_feats, batch)
        img = self.img_reduce(sampled.to(vfe.dtype))  # (V, reduced_channels)
        if self.fusion == "sum":
            return vfe + img
        return self.fuse(torch.cat([vfe, img], dim=1))
