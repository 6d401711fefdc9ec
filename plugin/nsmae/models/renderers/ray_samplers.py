"""Where the samples of each render ray lie, and which rays to render (nerfstudio-style samplers).

The render heads do not choose sample positions freely: they are fixed by the
embedding volume they decode. A PER ray's samples are the LSS depth bins of
``dbound = [d_min, d_max, step]`` (docs/conventions.md, "Grids": bin i covers [d_min + i step,
d_min + (i + 1) step)); a BEV ray's samples are the height bins of
``point_cloud_range``, counted from the top. ``position`` says where in its
interval a sample sits for the rendered depth: ``'start'`` (default; the
paper's eq. 4, ``t_i = sum_{j<i} delta_j``, and where LSS places bin i's
features) or ``'centre'`` (half a bin further).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from nsmae.errors import ConfigError
from nsmae.models.maskers.base import draw_uniform

__all__ = ["RaySamples", "depth_bin_samples", "height_bin_samples", "sample_ray_index", "gather_rays"]

_POSITIONS = ("start", "centre")


class RaySamples(NamedTuple):
    """Sample geometry shared by every ray of a head (float64 for exact bin arithmetic).

    Attributes:
        near: distance (m) of the first interval's start from the ray origin.
        t: (S,) sample distances from ``near`` used for the depth (m).
        deltas: (S,) interval lengths (m).
    """

    near: float
    t: Tensor
    deltas: Tensor

    @property
    def distances(self) -> Tensor:
        """(S,) sample distances from the ray origin (m): ``near + t``."""
        return self.near + self.t


def _positions(num: int, step: float, position: str) -> Tensor:
    if position not in _POSITIONS:
        raise ConfigError(f"sample_position must be one of {_POSITIONS}, got {position!r}")
    t = torch.arange(num, dtype=torch.float64) * step
    return t + step / 2 if position == "centre" else t


def depth_bin_samples(dbound: Sequence[float], position: str = "start") -> RaySamples:
    """The PER samples of the view transform's depth bins ``dbound = [d_min, d_max, step]`` (m).

    There are ``len(torch.arange(d_min, d_max, step))`` bins, the count LSS uses
    (BEVFusion's [1, 60, 0.5] gives 118); ``near = d_min``, ``deltas = step``.
    """
    if not isinstance(dbound, Sequence) or len(dbound) != 3:
        raise ConfigError(f"dbound must be [d_min, d_max, step] in metres, got {dbound!r}")
    d_min, d_max, step = (float(v) for v in dbound)
    if not (step > 0 and d_max > d_min >= 0):
        raise ConfigError(f"dbound must satisfy 0 <= d_min < d_max and step > 0, got {list(dbound)!r}")
    num = torch.arange(d_min, d_max, step).numel()
    deltas = torch.full((num,), step, dtype=torch.float64)
    return RaySamples(near=d_min, t=_positions(num, step, position), deltas=deltas)


def height_bin_samples(point_cloud_range: Sequence[float], num_bins: int, position: str = "start") -> RaySamples:
    """The BEV samples: ``num_bins`` equal height bins from z_max down to z_min; depth = metres below z_max.

    Sample k covers z in ``(z_max - (k + 1) dz, z_max - k dz]`` with ``dz = (z_max - z_min) / num_bins``.
    """
    if not isinstance(point_cloud_range, Sequence) or len(point_cloud_range) != 6:
        raise ConfigError(
            f"point_cloud_range must be [x_min, y_min, z_min, x_max, y_max, z_max], got {point_cloud_range!r}"
        )
    z_min, z_max = float(point_cloud_range[2]), float(point_cloud_range[5])
    if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 1 or not z_max > z_min:
        raise ConfigError(
            f"num_height_bins must be a positive int and z_max > z_min, got {num_bins!r} and "
            f"z range [{z_min}, {z_max}]"
        )
    dz = (z_max - z_min) / num_bins
    deltas = torch.full((num_bins,), dz, dtype=torch.float64)
    return RaySamples(near=0.0, t=_positions(num_bins, dz, position), deltas=deltas)


def sample_ray_index(
    batch_shape: tuple[int, ...], num_pixels: int, num_rays: int, device, generator: torch.Generator | None = None
) -> Tensor:
    """(*batch_shape, R) int64: for each image, R distinct random pixel indices in [0, num_pixels), ascending.

    ``R = min(num_rays, num_pixels)``; uniform without replacement, vectorised.
    """
    num_rays = min(int(num_rays), num_pixels)
    noise = draw_uniform((*batch_shape, num_pixels), device, generator)
    index = noise.topk(num_rays, dim=-1, sorted=False).indices
    return index.sort(dim=-1).values  # ascending: gathers touch memory in order


def gather_rays(x: Tensor, ray_index: Tensor) -> Tensor:
    """Pick rays from per-pixel maps: (B, N, *C, H, W) x (B, N, R) -> (B, N, *C, R).

    Used for targets and validity masks when a head renders a subset of rays.
    """
    if ray_index.dim() != 3 or x.dim() < 4 or x.shape[:2] != ray_index.shape[:2]:
        raise ValueError(
            f"gather_rays: needs x (B, N, ..., H, W) and ray_index (B, N, R) with the same B, N; got "
            f"{tuple(x.shape)} and {tuple(ray_index.shape)}"
        )
    lead = x.shape[:-2]
    flat = x.reshape(*lead, -1)  # (B, N, *C, H*W)
    index = ray_index.view(*ray_index.shape[:2], *([1] * (x.dim() - 4)), -1).expand(*lead, ray_index.shape[-1])
    return flat.gather(-1, index)
