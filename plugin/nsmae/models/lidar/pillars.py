"""PointPillars' pillar encoder for cheap CPU configs: ``PillarFeatureNet`` + ``PointPillarsScatter``.

A pillar is a voxel spanning the whole z range (voxel coordinates
``(b, 0, y, x)``). ``PillarFeatureNet`` decorates each point with its offset to
the mean of its pillar's points (``with_cluster_center``) and to the pillar's
centre (``with_voxel_center``; x, y and z), optionally its distance to the
sensor, then applies Linear (no bias) + BatchNorm1d + ReLU and a max (or mean)
over the pillar's points. ``PointPillarsScatter`` writes the pillar features into
a BEV map ``(B, C, Y, X)``: rows along y, columns along x, origin at
(x_min, y_min) (docs/conventions.md, "Grids").

Unlike mmdetection3d, the Linear, BatchNorm and the max see only the valid
points of each pillar: padding slots neither enter the batch statistics nor
can win the max.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.registry import MODELS
from nsmae.structures import Geometry

__all__ = ["PillarFeatureNet", "PointPillarsScatter"]


@MODELS.register_module()
class PillarFeatureNet(FreezeMixin, nn.Module):
    """Pillar features from the points of each pillar (PointPillars' PFN).

    Args:
        in_channels: point channels F used (x, y, z, intensity[, time lag]).
        feat_channels: output channels of each PFN layer; a layer that is not the
            last outputs half its channels per point and concatenates the
            pillar's max to each point.
        with_distance: add each point's distance to the origin in x, y, z.
        with_cluster_center: add x, y, z minus the mean of the pillar's points.
        with_voxel_center: add x, y, z minus the pillar centre.
        geometry: the :class:`~nsmae.structures.Geometry` of the pillar grid (its voxels are the pillars:
            ``vz`` spans the z range), handed down by the detector.
        norm_eps, norm_momentum: BatchNorm1d settings (mmdet3d's 1e-3, 0.01).
        mode: ``'max'`` or ``'avg'`` pooling over the points of a pillar.
        frozen: freeze all parameters and norm statistics.
    """

    def __init__(
        self,
        in_channels: int = 4,
        feat_channels: Sequence[int] = (64,),
        with_distance: bool = False,
        with_cluster_center: bool = True,
        with_voxel_center: bool = True,
        geometry: Geometry | Mapping | None = None,
        norm_eps: float = 1e-3,
        norm_momentum: float = 0.01,
        mode: str = "max",
        frozen: bool = False,
    ):
        super().__init__()
        if mode not in ("max", "avg"):
            raise ConfigError(f"PillarFeatureNet: mode must be 'max' or 'avg', got {mode!r}")
        geometry = Geometry.build(geometry, "PillarFeatureNet")
        voxel_size, point_cloud_range = geometry.voxel_size, geometry.point_cloud_range
        feat_channels = tuple(int(c) for c in feat_channels)
        if not feat_channels or min(feat_channels) < 1 or any(c % 2 for c in feat_channels[:-1]):
            raise ConfigError(
                f"PillarFeatureNet: feat_channels must be positive, and even except the last (a layer "
                f"concatenates its max), got {feat_channels}"
            )
        if int(in_channels) < 3:
            raise ConfigError(f"PillarFeatureNet: in_channels must include x, y, z (>= 3), got {in_channels}")
        self.in_channels = int(in_channels)
        self.with_distance = with_distance
        self.with_cluster_center = with_cluster_center
        self.with_voxel_center = with_voxel_center
        self.mode = mode
        self.register_buffer("voxel_size", torch.tensor([float(v) for v in voxel_size]), persistent=False)
        # Centre of cell (0, 0, 0) in x, y, z.
        origin = [float(point_cloud_range[a]) + float(voxel_size[a]) / 2 for a in range(3)]
        self.register_buffer("origin", torch.tensor(origin), persistent=False)
        c = self.in_channels + 3 * with_cluster_center + 3 * with_voxel_center + int(with_distance)
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        for i, out in enumerate(feat_channels):
            units = out if i == len(feat_channels) - 1 else out // 2
            self.linears.append(nn.Linear(c, units, bias=False))
            self.norms.append(nn.BatchNorm1d(units, eps=norm_eps, momentum=norm_momentum))
            c = out
        self.out_channels = feat_channels[-1]
        if frozen:
            self.freeze()

    def forward(self, voxels: Tensor, num_points: Tensor, voxel_coords: Tensor) -> Tensor:
        """Encode each pillar's points into one feature vector.

        Args:
            voxels: (V, K, F) points per pillar in the lidar frame, first ``num_points`` rows valid.
            num_points: (V,) valid points per pillar, 1..K.
            voxel_coords: (V, 4) int ``(b, z, y, x)`` of each pillar.

        Returns:
            (V, out_channels) pillar features.
        """
        v, k, f = voxels.shape
        if f < self.in_channels or num_points.shape != (v,) or voxel_coords.shape != (v, 4):
            raise ValueError(
                f"PillarFeatureNet: expected voxels (V, K, F >= {self.in_channels}), num_points (V,) and "
                f"voxel_coords (V, 4), got {tuple(voxels.shape)}, {tuple(num_points.shape)}, "
                f"{tuple(voxel_coords.shape)}"
            )
        if v and (int(num_points.min()) < 1 or int(num_points.max()) > k):
            raise ValueError(
                f"PillarFeatureNet: every pillar needs 1..K={k} points, got num_points in "
                f"[{int(num_points.min())}, {int(num_points.max())}]"
            )
        valid = torch.arange(k, device=voxels.device) < num_points.unsqueeze(1)  # (V, K)
        pillar = valid.nonzero()[:, 0]  # (P,) pillar of each valid point
        pts = voxels[valid][:, : self.in_channels]  # (P, F)
        xyz = pts[:, :3]
        parts = [pts]
        if self.with_cluster_center:
            mean = xyz.new_zeros(v, 3).index_add_(0, pillar, xyz) / num_points.unsqueeze(1).to(xyz.dtype)
            parts.append(xyz - mean[pillar])
        if self.with_voxel_center:
            cell = voxel_coords[:, [3, 2, 1]].to(xyz.dtype)  # (V, 3) x, y, z cell indices
            centre = cell * self.voxel_size.to(xyz.dtype) + self.origin.to(xyz.dtype)
            parts.append(xyz - centre[pillar])
        if self.with_distance:
            parts.append(xyz.norm(dim=1, keepdim=True))
        h = torch.cat(parts, dim=1)  # (P, C)
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms)):
            h = torch.relu(norm(linear(h)))  # (P, units)
            pooled = self._pool(h, pillar, num_points, v)  # (V, units)
            if i < len(self.linears) - 1:
                h = torch.cat((h, pooled[pillar]), dim=1)
        return pooled

    def _pool(self, h: Tensor, pillar: Tensor, num_points: Tensor, v: int) -> Tensor:
        index = pillar.unsqueeze(1).expand_as(h)
        if self.mode == "max":  # h >= 0 after the ReLU, so a zero start never wins over a real point
            return h.new_zeros(v, h.shape[1]).scatter_reduce(0, index, h, reduce="amax", include_self=True)
        return h.new_zeros(v, h.shape[1]).index_add(0, pillar, h) / num_points.unsqueeze(1).to(h.dtype)


@MODELS.register_module()
class PointPillarsScatter(nn.Module):
    """Scatter pillar features to a BEV map.

    Args:
        in_channels: C of the pillar features.
        geometry: the :class:`~nsmae.structures.Geometry` of the pillar grid; the BEV map is its
            ``bev_shape()`` ``(Y, X)`` (rows along y, columns along x).
    """

    def __init__(self, in_channels: int, geometry: Geometry | Mapping | None = None):
        super().__init__()
        self.in_channels = int(in_channels)
        self.output_shape = Geometry.build(geometry, "PointPillarsScatter").bev_shape()

    def forward(self, pillar_features: Tensor, voxel_coords: Tensor, batch_size: int) -> Tensor:
        """Place each pillar's feature at its cell.

        Args:
            pillar_features: (V, C).
            voxel_coords: (V, 4) int ``(b, z, y, x)``; z is ignored; (b, y, x) unique.
            batch_size: B.

        Returns:
            (B, C, Y, X), zeros where no pillar is.
        """
        ny, nx = self.output_shape
        if pillar_features.dim() != 2 or pillar_features.shape[1] != self.in_channels:
            raise ValueError(
                f"PointPillarsScatter: pillar_features must be (V, {self.in_channels}), got "
                f"{tuple(pillar_features.shape)}"
            )
        coords = voxel_coords.long()
        if coords.numel():
            b, y, x = coords[:, 0], coords[:, 2], coords[:, 3]
            if int(b.min()) < 0 or int(b.max()) >= batch_size or int(y.min()) < 0 or int(y.max()) >= ny \
                    or int(x.min()) < 0 or int(x.max()) >= nx:
                raise ValueError(
                    f"PointPillarsScatter: pillar coordinates (b, y, x) must lie in batch_size {batch_size} x "
                    f"output_shape {self.output_shape}; got b in [{int(b.min())}, {int(b.max())}], y in "
                    f"[{int(y.min())}, {int(y.max())}], x in [{int(x.min())}, {int(x.max())}]"
                )
        cell = (coords[:, 0] * ny + coords[:, 2]) * nx + coords[:, 3]
        canvas = pillar_features.new_zeros(batch_size * ny * nx, self.in_channels)
        canvas = canvas.index_put((cell,), pillar_features)
        return canvas.view(batch_size, ny, nx, self.in_channels).permute(0, 3, 1, 2).contiguous()  # (B, C, Y, X)
