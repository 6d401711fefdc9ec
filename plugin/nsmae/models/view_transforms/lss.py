"""Lift-splat-shoot (LSS) camera-to-BEV view transform (Philion & Fidler 2020; BEVFusion's ``LSSTransform``).

*Lift*: a 1x1 conv (the depth net) maps each camera feature map to ``D`` depth logits and ``C``
context channels; the softmax over the depth bins times the context gives the frustum volume
``e_I^PER`` of shape ``(B, N, C, D, H', W')``: one ``C``-vector per (camera, depth bin, feature
pixel). *Splat*: every frustum point is placed in the lidar frame with the camera geometry and the
features of all points falling in the same BEV cell are summed (:func:`nsmae.ops.bev_pool.bev_pool`),
giving ``e_I^BEV`` ``(B, C * Z, Y, X)`` (rows along y, columns along x, origin at
``(x_min, y_min)``; the ``Z`` height slices are stacked into channels, slice-major as BEVFusion does).

Frustum geometry (the conventions of ``nsmae.structures``):

- Feature pixel ``(h, w)`` of a ``H' x W'`` map of a ``H x W`` image sits at the image pixel
  ``u = (w + 0.5) W / W' - 0.5``, ``v = (h + 0.5) H / H' - 0.5``: the centre of the block of image
  pixels it summarises, with integer pixel coordinates at pixel centres (OpenCV). (BEVFusion spreads
  ``W'`` samples over ``linspace(0, W - 1)`` instead; the two differ by less than one stride.)
- Depth bin ``i`` sits at ``d_i = d_min + i * step`` (the start of its bin ``[d_i, d_i + step)``, as
  BEVFusion; :attr:`LSSTransform.depth_values`), so a renderer that samples the rays at the bins
  measures depth from ``d_min``.
- ``img_aug_matrix`` ``A`` (4x4) acts on ``(u, v, d, 1)``: ``(u', v', d', 1) = A (u, v, d, 1)`` with
  the image-plane resize / crop / flip / rotation in its top-left 2x2 block and the pixel shift in
  its last column (BEVFusion's ``img_aug_matrix``). A frustum point ``(u', v', d)`` of the augmented
  image is un-augmented with ``inv(A)``, un-projected with ``inv(K)`` to ``(u d, v d, d)`` in the
  camera frame, mapped with ``cam2lidar`` and then with ``lidar_aug_matrix`` into the (augmented)
  lidar frame, where the points of the batch live.

The cell index of every frustum point depends only on these matrices; with ``cache_geometry=True``
it is computed once and reused while the matrices' values stay the same (fixed rigs without image
augmentation: validation, test, the benchmark), and recomputed when any value changes.

DepthLSS (``depth_input=True``, BEVFusion's ``DepthLSSTransform``): the lidar points are projected
into every camera as a sparse depth image ``(B, N, 1, H, W)`` (camera-frame depth in metres at the
nearest pixel, the nearest point where several share one, 0 where none), encoded by a strided conv
net (``dtransform``) to the feature resolution and concatenated to the image features before a
3-layer depth net.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn
from torch import Tensor

from nsmae.errors import ConfigError, DataError
from nsmae.ops.bev_pool import bev_cell_index, bev_pool, grid_cells
from nsmae.registry import MODELS
from nsmae.structures import Geometry

__all__ = ["LSSTransform", "project_points_to_depth"]


# ----------------------------------------------------------------------------- matrix checks
def _as_matrix(name: str, value, shape: tuple[int, ...], allow_3x3: bool = False) -> Tensor:
    """``value`` as a float64 tensor of ``shape`` (..., 4, 4); a 3x3 ``K`` becomes ``[[K, 0], [0, 1]]``."""
    if not isinstance(value, Tensor):
        raise TypeError(f"LSSTransform: {name} must be a tensor of shape {shape}, got {type(value).__name__}")
    if allow_3x3 and tuple(value.shape) == shape[:-2] + (3, 3):
        k4 = torch.eye(4, dtype=torch.float64, device=value.device).expand(*shape).clone()
        k4[..., :3, :3] = value.double()
        return k4
    if tuple(value.shape) != shape:
        extra = f" or {shape[:-2] + (3, 3)}" if allow_3x3 else ""
        raise ValueError(f"LSSTransform: {name} must have shape {shape}{extra}, got {tuple(value.shape)}")
    return value.double()


def _camera_matrices(cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix, batch: int, cams: int, device):
    """The four batch matrices as float64 ``(B, N, 4, 4)`` (``lidar_aug`` ``(B, 4, 4)``); missing
    augmentations are identities."""
    eye = torch.eye(4, dtype=torch.float64, device=device)
    k4 = _as_matrix("cam_intrinsic", cam_intrinsic, (batch, cams, 4, 4), allow_3x3=True)
    c2l = _as_matrix("cam2lidar", cam2lidar, (batch, cams, 4, 4))
    ida = eye.expand(batch, cams, 4, 4) if img_aug_matrix is None else _as_matrix(
        "img_aug_matrix", img_aug_matrix, (batch, cams, 4, 4))
    bda = eye.expand(batch, 4, 4) if lidar_aug_matrix is None else _as_matrix(
        "lidar_aug_matrix", lidar_aug_matrix, (batch, 4, 4))
    return k4, c2l, ida, bda


def _infer_batch_cams(cam2lidar) -> tuple[int, int]:
    if not isinstance(cam2lidar, Tensor) or cam2lidar.dim() != 4:
        got = tuple(cam2lidar.shape) if isinstance(cam2lidar, Tensor) else type(cam2lidar).__name__
        error = ValueError if isinstance(cam2lidar, Tensor) else TypeError
        raise error(f"LSSTransform: cam2lidar must have shape (B, N, 4, 4), got {got}")
    return int(cam2lidar.shape[0]), int(cam2lidar.shape[1])


# ----------------------------------------------------------------------------- sparse depth
def project_points_to_depth(
    points: Sequence[Tensor],
    cam_intrinsic: Tensor,
    cam2lidar: Tensor,
    img_aug_matrix: Tensor | None,
    lidar_aug_matrix: Tensor | None,
    image_size: Sequence[int],
    min_depth: float = 1e-3,
) -> Tensor:
    """Project lidar points into every (augmented) camera image as a sparse depth image.

    Args:
        points: ``B`` tensors ``(P_b, F)``, columns ``x, y, z, ...`` in the (augmented) lidar frame.
        cam_intrinsic: ``(B, N, 3, 3)`` or ``(B, N, 4, 4)``; cam2lidar: ``(B, N, 4, 4)``;
        img_aug_matrix: ``(B, N, 4, 4)`` or None; lidar_aug_matrix: ``(B, 4, 4)`` or None (identities).
        image_size: ``(H, W)`` of the (augmented) images.
        min_depth: points closer than this (or behind the camera) are dropped.

    Returns:
        ``(B, N, 1, H, W)`` float32: the camera-frame depth (metres, along the optical axis) of the
        nearest point projecting to each pixel (nearest pixel centre), 0 where no point does. A new
        tensor: masking it in place cannot touch a target made from the same points.
    """
    batch, cams = _infer_batch_cams(cam2lidar)
    if not isinstance(points, Sequence) or isinstance(points, Tensor) or len(points) != batch:
        got = len(points) if isinstance(points, Sequence) else type(points).__name__
        error = ValueError if isinstance(points, Sequence) and not isinstance(points, Tensor) else TypeError
        raise error(f"project_points_to_depth: points must be a list of {batch} (P, F) tensors, got {got}")
    h, w = (int(s) for s in image_size)
    device = cam2lidar.device
    k4, c2l, ida, bda = _camera_matrices(cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix,
                                         batch, cams, device)
    lidar2img = k4 @ torch.linalg.inv(c2l) @ torch.linalg.inv(bda)[:, None]  # (B, N, 4, 4) before the image aug
    out = torch.zeros(batch, cams * h * w, dtype=torch.float32, device=device)
    for b in range(batch):  # a handful of samples; everything inside is vectorised over cameras and points
        pts = points[b]
        if not isinstance(pts, Tensor) or pts.dim() != 2 or pts.shape[1] < 3:
            got = tuple(pts.shape) if isinstance(pts, Tensor) else type(pts).__name__
            error = ValueError if isinstance(pts, Tensor) else TypeError
            raise error(f"project_points_to_depth: points[{b}] must be a (P, F >= 3) tensor, got {got}")
        xyz1 = torch.cat([pts[:, :3].double(), pts.new_ones(len(pts), 1, dtype=torch.float64)], 1)  # (P, 4)
        cam = torch.einsum("nij,pj->npi", lidar2img[b], xyz1)  # (N, P, 4): (u d, v d, d, 1)
        depth = cam[..., 2]
        uvd1 = torch.stack([cam[..., 0] / depth.clamp(min=min_depth), cam[..., 1] / depth.clamp(min=min_depth),
                            depth, torch.ones_like(depth)], -1)  # (N, P, 4)
        pix = torch.einsum("nij,npj->npi", ida[b], uvd1)  # (N, P, 4) augmented pixel
        col = torch.floor(pix[..., 0] + 0.5).long()
        row = torch.floor(pix[..., 1] + 0.5).long()
        valid = (depth > min_depth) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        cam_idx = torch.arange(cams, device=device)[:, None].expand_as(col)
        flat = (cam_idx * h + row) * w + col  # (N, P)
        out[b].scatter_reduce_(0, flat[valid], depth[valid].float(), reduce="amin", include_self=False)
    return out.view(batch, cams, 1, h, w)


def _same_values(a: Tensor | None, b: Tensor | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.device == b.device and a.dtype == b.dtype and torch.equal(a, b)


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)]


# ----------------------------------------------------------------------------- the transform
@MODELS.register_module()
class LSSTransform(nn.Module):
    """Lift camera features to a depth-distributed frustum and splat it to a BEV map.

    Args:
        in_channels: channels of the image feature map (the neck's output).
        out_channels: ``C``, channels of the frustum and of each BEV height slice (80 in BEVFusion).
        image_size: ``(H, W)`` of the (augmented) input images.
        feature_size: ``(H', W')`` of the feature map (``(H / k, W / k)``; 32x88 for 256x704 at k = 8).
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector); the splat
            grid covers its BEV range.
        bev_stride: voxels per cell of ``e_bev``, the same stride as the lidar branch's BEV map (8: SECOND's
            three stride-2 stages); the splat grid has cells of ``bev_stride / downsample`` voxels
            (``xbound`` / ``ybound`` from :meth:`~nsmae.structures.Geometry.lss_bounds`; BEVFusion:
            ``[-54, 54, 0.3]``), cell ``i`` covering ``[min + i step, min + (i + 1) step)``.
        zbound: ``[min, max, step]`` of the splat grid's height cells (BEVFusion: ``[-10, 10, 20]``, one).
        dbound: ``[d_min, d_max, step]`` depth bins (BEVFusion: ``[1, 60, 0.5]``, 118 bins).
        downsample: stride of BEVFusion's 3-conv BEV downsampling block after the splat (1: none;
            2 turns the 360x360 grid of 0.3 m cells into 180x180).
        depth_input: DepthLSS: also take the lidar points (or a sparse depth image) as input.
        cache_geometry: reuse the frustum cell indices while the camera matrices are unchanged.

    Attributes:
        D, C: depth bins and frustum channels; depth_values: ``(D,)`` bin depths in metres;
        bev_size: ``(Y, X)`` of ``e_bev``; bev_channels: ``C * Z``;
        batch_keys: the batch keys :meth:`forward` reads besides the image features;
        geometry_cache_hits / geometry_cache_misses: cache statistics.
    """

    batch_keys = ("cam_intrinsic", "cam2lidar", "img_aug_matrix", "lidar_aug_matrix", "points")

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        image_size: Sequence[int],
        feature_size: Sequence[int],
        zbound: Sequence[float],
        dbound: Sequence[float],
        geometry: Geometry | Mapping | None = None,
        bev_stride: int = 8,
        downsample: int = 1,
        depth_input: bool = False,
        cache_geometry: bool = True,
    ):
        super().__init__()
        if len(image_size) != 2 or len(feature_size) != 2 or min(*image_size, *feature_size) < 1:
            raise ConfigError(f"LSSTransform: image_size and feature_size must be (H, W) of positive ints, got "
                              f"image_size={list(image_size)!r}, feature_size={list(feature_size)!r}")
        if not isinstance(downsample, int) or downsample < 1:
            raise ConfigError(f"LSSTransform: downsample must be a positive int, got {downsample!r}")
        geometry = Geometry.build(geometry, "LSSTransform")
        xbound, ybound = geometry.lss_bounds(bev_stride / downsample)
        self.in_channels = int(in_channels)
        self.C = int(out_channels)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feature_size = (int(feature_size[0]), int(feature_size[1]))
        self.xbound, self.ybound, self.zbound = (list(map(float, b)) for b in (xbound, ybound, zbound))
        self.dbound = list(map(float, dbound))
        self.nx = grid_cells(xbound, "xbound")
        self.ny = grid_cells(ybound, "ybound")
        self.nz = grid_cells(zbound, "zbound")
        self.D = grid_cells(dbound, "dbound")
        self.depth_input = bool(depth_input)
        self.cache_geometry = bool(cache_geometry)
        self.downsample_factor = downsample
        self.bev_channels = self.C * self.nz
        self.bev_size = geometry.bev_shape(bev_stride)
        if self.bev_size != (-(-self.ny // downsample), -(-self.nx // downsample)):  # the stride-d conv's ceil
            raise ConfigError(f"LSSTransform: a splat grid of {self.ny} x {self.nx} cells downsampled by "
                              f"{downsample} is not the {self.bev_size} BEV grid at bev_stride {bev_stride}")

        depths = self.dbound[0] + self.dbound[2] * torch.arange(self.D, dtype=torch.float64)
        self.register_buffer("depth_values", depths.float(), persistent=False)

        if self.depth_input:
            stride = self._feature_stride()
            s1 = min(4, stride) if stride % min(4, stride) == 0 else 1
            self.dtransform = nn.Sequential(
                *_conv_bn_relu(1, 8, 1), *_conv_bn_relu(8, 32, 5, s1), *_conv_bn_relu(32, 64, 5, stride // s1)
            )
            self.depthnet = nn.Sequential(
                *_conv_bn_relu(self.in_channels + 64, self.in_channels, 3),
                *_conv_bn_relu(self.in_channels, self.in_channels, 3),
                nn.Conv2d(self.in_channels, self.D + self.C, 1),
            )
        else:
            self.depthnet = nn.Conv2d(self.in_channels, self.D + self.C, 1)
        if downsample > 1:
            c = self.bev_channels
            self.downsample = nn.Sequential(
                *_conv_bn_relu(c, c, 3), *_conv_bn_relu(c, c, 3, downsample), *_conv_bn_relu(c, c, 3)
            )
        else:
            self.downsample = nn.Identity()
        self._cache: tuple[tuple[Tensor, ...], Tensor] | None = None
        self.geometry_cache_hits = 0
        self.geometry_cache_misses = 0

    def _feature_stride(self) -> int:
        (h, w), (fh, fw) = self.image_size, self.feature_size
        if h % fh or w % fw or h // fh != w // fw:
            raise ConfigError(f"LSSTransform: depth_input needs one whole-number stride image_size / feature_size, "
                              f"got image_size={list(self.image_size)}, feature_size={list(self.feature_size)}")
        return h // fh

    def create_frustum(self, device=None) -> Tensor:
        """``(D, H', W', 3)`` float64 ``(u, v, d)``: augmented-image pixel and depth of every frustum point
        (made on demand, in float64, rather than kept as a buffer that ``.half()`` would round)."""
        (h, w), (fh, fw) = self.image_size, self.feature_size
        depths = self.dbound[0] + self.dbound[2] * torch.arange(self.D, dtype=torch.float64, device=device)
        us = (torch.arange(fw, dtype=torch.float64, device=device) + 0.5) * (w / fw) - 0.5
        vs = (torch.arange(fh, dtype=torch.float64, device=device) + 0.5) * (h / fh) - 0.5
        d, v, u = torch.meshgrid(depths, vs, us, indexing="ij")  # each (D, H', W')
        return torch.stack([u, v, d], -1)

    # ------------------------------------------------------------------ geometry
    def get_geometry(self, cam_intrinsic: Tensor, cam2lidar: Tensor, img_aug_matrix: Tensor | None = None,
                     lidar_aug_matrix: Tensor | None = None) -> Tensor:
        """The lidar-frame position of every frustum point.

        Args: the batch matrices (see :meth:`forward`).

        Returns:
            ``(B, N, D, H', W', 3)`` float64 ``(x, y, z)`` in the (augmented) lidar frame.
        """
        batch, cams = _infer_batch_cams(cam2lidar)
        k4, c2l, ida, bda = _camera_matrices(cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix,
                                             batch, cams, cam2lidar.device)
        frustum = self.create_frustum(cam2lidar.device)
        uvd1 = torch.cat([frustum, torch.ones_like(frustum[..., :1])], -1)  # (D, H', W', 4)
        pix = torch.einsum("bnij,dhwj->bndhwi", torch.linalg.inv(ida), uvd1)  # (B, N, D, H', W', 4) un-augmented
        depth = pix[..., 2:3]
        cam = torch.cat([pix[..., :2] * depth, depth, pix[..., 3:]], -1)  # (u d, v d, d, 1)
        cam2world = bda[:, None] @ c2l @ torch.linalg.inv(k4)  # (B, N, 4, 4): pixel*depth -> augmented lidar
        return torch.einsum("bnij,bndhwj->bndhwi", cam2world, cam)[..., :3]

    def cell_index(self, cam_intrinsic: Tensor, cam2lidar: Tensor, img_aug_matrix: Tensor | None = None,
                   lidar_aug_matrix: Tensor | None = None) -> Tensor:
        """``(B, N, D, H', W')`` int64: the flat ``(B, Z, Y, X)`` cell of every frustum point (-1
        outside the grid), from the cache when the matrices are unchanged."""
        key = tuple(None if t is None else t.detach()
                    for t in (cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix))
        if self.cache_geometry and self._cache is not None:
            cached_key, index = self._cache
            if all(_same_values(a, b) for a, b in zip(cached_key, key)):
                self.geometry_cache_hits += 1
                return index
        geom = self.get_geometry(cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix)
        index = bev_cell_index(geom, self.xbound, self.ybound, self.zbound)
        if self.cache_geometry:
            self.geometry_cache_misses += 1
            self._cache = (tuple(None if t is None else t.clone() for t in key), index)
        return index

    def clear_geometry_cache(self) -> None:
        """Forget the cached frustum cell indices."""
        self._cache = None

    # ------------------------------------------------------------------ lift / splat
    def lift(self, img_feats: Tensor, sparse_depth: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Depth net, softmax over bins, outer product with the context features.

        Args:
            img_feats: ``(B * N, C_in, H', W')``.
            sparse_depth: ``(B * N, 1, H, W)`` (DepthLSS only).

        Returns:
            ``frustum`` ``(B * N, D, H', W', C)`` contiguous (channels last, the layout BEV pooling
            reads), ``depth_logits`` and ``depth_probs`` ``(B * N, D, H', W')``.
        """
        x = img_feats
        if self.depth_input:
            x = torch.cat([self.dtransform(sparse_depth.to(x.dtype)), x], 1)  # (B*N, 64 + C_in, H', W')
        x = self.depthnet(x)  # (B*N, D + C, H', W')
        logits = x[:, : self.D]
        probs = logits.softmax(dim=1)
        context = x[:, self.D: self.D + self.C].permute(0, 2, 3, 1)  # (B*N, H', W', C)
        return probs.unsqueeze(-1) * context.unsqueeze(1), logits, probs  # frustum (B*N, D, H', W', C)

    def splat(self, frustum: Tensor, index: Tensor) -> Tensor:
        """Sum the frustum features per BEV cell.

        Args:
            frustum: ``(B, N, D, H', W', C)``; index: ``(B, N, D, H', W')`` from :meth:`cell_index`.

        Returns:
            ``(B, C * Z, Y, X)`` before the downsampling block (rows along y, columns along x, origin at
            ``(x_min, y_min)``; channel ``z * C + c``).
        """
        batch = frustum.shape[0]
        bev = bev_pool(frustum, index, batch * self.nz * self.ny * self.nx)  # (B*Z*Y*X, C)
        bev = bev.view(batch, self.nz, self.ny, self.nx, self.C).permute(0, 1, 4, 2, 3)  # (B, Z, C, Y, X)
        return bev.reshape(batch, self.nz * self.C, self.ny, self.nx)

    def forward(
        self,
        img_feats: Tensor | Sequence[Tensor],
        cam_intrinsic: Tensor,
        cam2lidar: Tensor,
        img_aug_matrix: Tensor | None = None,
        lidar_aug_matrix: Tensor | None = None,
        points: Sequence[Tensor] | None = None,
        sparse_depth: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Lift the camera features and splat them to BEV.

        Args:
            img_feats: ``(B, N, C_in, H', W')`` or ``(B * N, C_in, H', W')`` (camera-major within each
                sample); a tuple / list of maps (a neck's output) uses its first, finest map.
            cam_intrinsic: ``(B, N, 3, 3)`` or ``(B, N, 4, 4)`` (K top-left) of the original images.
            cam2lidar: ``(B, N, 4, 4)``.
            img_aug_matrix: ``(B, N, 4, 4)`` acting on ``(u, v, d, 1)`` (see the module docstring), or
                None for no image augmentation.
            lidar_aug_matrix: ``(B, 4, 4)`` applied to lidar-frame points, or None.
            points: DepthLSS: ``B`` tensors ``(P_b, F)`` in the (augmented) lidar frame, projected with
                :func:`project_points_to_depth`.
            sparse_depth: DepthLSS: a ready ``(B, N, 1, H, W)`` sparse depth image instead of
                ``points`` (e.g. with most of its points masked out).

        Returns:
            a dict with
            ``e_per`` ``(B, N, C, D, H', W')``: the frustum volume e_I^PER (a permuted view of a
            contiguous ``(B, N, D, H', W', C)`` tensor);
            ``depth_probs`` / ``depth_logits`` ``(B, N, D, H', W')``: the per-pixel depth distribution;
            ``e_bev`` ``(B, C * Z, Y / downsample, X / downsample)``: e_I^BEV (rows along y, columns
            along x, origin at ``(x_min, y_min)``);
            (the lift and splat run in float32 when the features come in half precision, so these are
            float32 then)
            ``sparse_depth`` ``(B, N, 1, H, W)``: the depth input (DepthLSS only).
        """
        if isinstance(img_feats, (list, tuple)):
            if not img_feats:
                raise ValueError("LSSTransform: img_feats is an empty sequence")
            img_feats = img_feats[0]
        batch, cams = _infer_batch_cams(cam2lidar)
        fh, fw = self.feature_size
        expected = (batch * cams, self.in_channels, fh, fw)
        if not isinstance(img_feats, Tensor) or img_feats.dim() not in (4, 5):
            error = ValueError if isinstance(img_feats, Tensor) else TypeError
            raise error(f"LSSTransform: img_feats must be (B, N, C, H', W') or (B*N, C, H', W'), "
                        f"got {type(img_feats).__name__}")
        x = img_feats.reshape(-1, *img_feats.shape[-3:])  # (B*N, C_in, H', W')
        if tuple(x.shape) != expected:
            raise DataError(f"LSSTransform: img_feats of shape {tuple(img_feats.shape)} do not fit B={batch} "
                            f"samples x N={cams} cameras with in_channels={self.in_channels} and "
                            f"feature_size={list(self.feature_size)}: expected (B*N, C, H', W') = {expected}")
        out: dict[str, Tensor] = {}
        depth_in = None
        if self.depth_input:
            if sparse_depth is None:
                if points is None:
                    raise ValueError("LSSTransform(depth_input=True): pass the lidar `points` (list of (P, F)) "
                                     "or a `sparse_depth` image (B, N, 1, H, W)")
                sparse_depth = project_points_to_depth(points, cam_intrinsic, cam2lidar, img_aug_matrix,
                                                       lidar_aug_matrix, self.image_size)
            want = (batch, cams, 1, *self.image_size)
            if tuple(sparse_depth.shape) != want:
                raise ValueError(f"LSSTransform: sparse_depth must have shape {want}, got "
                                 f"{tuple(sparse_depth.shape)}")
            out["sparse_depth"] = sparse_depth
            depth_in = sparse_depth.reshape(batch * cams, 1, *self.image_size)  # (B*N, 1, H, W)

        # Lift and splat in (at least) float32 even under autocast, as BEVFusion's force_fp32: a half-precision
        # sum of dozens of frustum points per cell would lose most of its digits.
        if x.dtype not in (torch.float32, torch.float64):
            x = x.float()
        with torch.autocast(device_type=x.device.type, enabled=False):
            frustum, logits, probs = self.lift(x, depth_in)
            frustum = frustum.view(batch, cams, self.D, fh, fw, self.C)  # (B, N, D, H', W', C)
            index = self.cell_index(cam_intrinsic, cam2lidar, img_aug_matrix, lidar_aug_matrix)
            bev = self.splat(frustum, index)
        bev = self.downsample(bev)
        out.update(
            e_per=frustum.permute(0, 1, 5, 2, 3, 4),  # (B, N, C, D, H', W')
            depth_logits=logits.view(batch, cams, self.D, fh, fw),  # (B, N, D, H', W')
            depth_probs=probs.view(batch, cams, self.D, fh, fw),
            e_bev=bev,
        )
        return out
