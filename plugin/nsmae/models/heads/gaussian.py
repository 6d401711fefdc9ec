"""CenterPoint heatmap targets: the Gaussian radius rule and vectorised Gaussian splatting.

``gaussian_radius`` is CenterNet's / CenterPoint's rule (``mmdet3d.models.utils.gaussian_radius``): the
largest radius r such that a box corner displaced by r keeps an IoU of at least ``min_overlap`` with
the true box, the minimum over the three cases of the CornerNet derivation (both corners inside, both
outside, one of each). ``draw_gaussians`` splats one 2D Gaussian per object (sigma = diameter / 6, the
window truncated at the radius, values below ``eps * peak`` dropped, as ``gaussian_2d``) into a
heatmap with an element-wise maximum, all objects at once: a (M, 2r+1, 2r+1) stencil is scattered
with ``scatter_reduce(amax)``, so overlapping objects keep the larger value exactly as the sequential
``draw_heatmap_gaussian`` loop does.
"""

from __future__ import annotations

import torch

from nsmae.typing import Tensor

__all__ = ["gaussian_radius", "draw_gaussians", "gaussian_focal_loss"]


def gaussian_focal_loss(pred: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0,
                        eps: float = 1e-12) -> Tensor:
    """Element-wise CenterNet / CornerNet focal loss on Gaussian targets (mmdet's ``gaussian_focal_loss``, unreduced).

    ``-log(p) (1 - p)^alpha`` where ``target == 1``, plus ``-log(1 - p) p^alpha (1 - target)^gamma`` everywhere.

    Args:
        pred: probabilities in (0, 1) (any shape).
        target: Gaussian targets in [0, 1], same shape.
    Returns:
        the loss of each element, same shape.
    """
    pos = target.eq(1).to(pred.dtype)
    neg_weight = (1 - target).pow(gamma)
    pos_loss = -(pred + eps).log() * (1 - pred).pow(alpha) * pos
    neg_loss = -(1 - pred + eps).log() * pred.pow(alpha) * neg_weight
    return pos_loss + neg_loss


def gaussian_radius(height: Tensor, width: Tensor, min_overlap: float = 0.5) -> Tensor:
    """CenterPoint's Gaussian radius of boxes of ``height`` x ``width`` cells (any shape, element-wise).

    Args:
        height, width: box extents in heatmap cells (tensors of the same shape).
        min_overlap: the IoU a corner-shifted box must keep.
    Returns:
        the radius (float, same shape); callers take ``max(min_radius, int(r))``.
    """
    h, w = height.double(), width.double()
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3).to(height.dtype if height.is_floating_point() else torch.float32)


def draw_gaussians(heatmap: Tensor, centers: Tensor, radii: Tensor, channels: Tensor | None = None,
                   eps: float = torch.finfo(torch.float32).eps) -> Tensor:
    """Splat Gaussians into ``heatmap`` in place (element-wise max) and return it.

    Args:
        heatmap: (C, H, W) or (H, W) float tensor; rows are the second centre coordinate (y), columns the first (x).
        centers: (M, 2) integer cell indices ``(x, y)`` of the peaks (columns, rows); objects whose centre lies
            outside the map are skipped, as CenterPoint does.
        radii: (M,) integer radii (>= 0).
        channels: (M,) channel of each object for a (C, H, W) heatmap.
    Returns:
        ``heatmap``.
    """
    squeeze = heatmap.dim() == 2
    hm = heatmap.unsqueeze(0) if squeeze else heatmap
    c_, h_, w_ = hm.shape
    m = centers.shape[0]
    if m == 0:
        return heatmap
    centers = centers.long().to(hm.device)
    radii = radii.long().to(hm.device).clamp(min=0)
    ch = torch.zeros(m, dtype=torch.long, device=hm.device) if channels is None else channels.long().to(hm.device)
    inside = (centers[:, 0] >= 0) & (centers[:, 0] < w_) & (centers[:, 1] >= 0) & (centers[:, 1] < h_)
    centers, radii, ch = centers[inside], radii[inside], ch[inside]
    if centers.shape[0] == 0:
        return heatmap
    rmax = int(radii.max())
    off = torch.arange(-rmax, rmax + 1, device=hm.device)
    dy, dx = torch.meshgrid(off, off, indexing="ij")  # (S, S)
    sigma = ((2 * radii + 1).to(torch.float64) / 6).view(-1, 1, 1)
    g = torch.exp(-(dx**2 + dy**2).to(torch.float64)[None] / (2 * sigma * sigma))  # (M, S, S), peak 1
    g = torch.where(g < eps * 1.0, torch.zeros_like(g), g)  # gaussian_2d: h[h < eps * h.max()] = 0 (max is 1)
    r = radii.view(-1, 1, 1)
    xs = centers[:, 0].view(-1, 1, 1) + dx[None]
    ys = centers[:, 1].view(-1, 1, 1) + dy[None]
    keep = (dx.abs()[None] <= r) & (dy.abs()[None] <= r) & (xs >= 0) & (xs < w_) & (ys >= 0) & (ys < h_)
    flat = (ch.view(-1, 1, 1) * h_ + ys) * w_ + xs
    hm.view(-1).scatter_reduce_(0, flat[keep], g[keep].to(hm.dtype), reduce="amax", include_self=True)
    return heatmap
