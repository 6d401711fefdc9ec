"""``AnchorHead3D``: SECOND's anchor-based 3D detection head (mmdetection3d's ``Anchor3DHead``), vectorised.

The head is three 1x1 convolutions on the BEV map: per anchor, ``C`` class logits, 7 box deltas and 2
direction logits. The pieces follow mmdetection3d, rewritten in plain PyTorch:

- Anchors (``AlignedAnchor3DRangeGenerator``): one anchor size per class (KITTI: Car 3.9 x 1.6 x 1.56,
  Pedestrian 0.8 x 0.6 x 1.73, Cyclist 1.76 x 0.6 x 1.73 as ``(dx, dy, dz)`` = (length, width, height)),
  each at every rotation (0 and pi/2) and at the centre of every BEV cell: for a class range
  ``[x0, y0, z0, x1, y1, z1]`` and a ``(Y, X)`` map, the anchor of cell (row j, column i) sits at
  ``x = x0 + (i + 0.5) (x1 - x0) / X``, ``y = y0 + (j + 0.5) (y1 - y0) / Y``, i.e. at the centre of the
  cell of the detection head contract when the range's x / y bounds are ``point_cloud_range[:2]`` and
  ``[3:5]`` (checked when the head is given ``point_cloud_range``). **z**: mmdetection3d's KITTI ranges
  give the anchor's BOTTOM (-1.78 for cars, -0.6 for pedestrians and cyclists; its boxes are
  bottom-centred); nsmae boxes are centred at the GEOMETRIC centre, so with ``range_z_is_bottom=True``
  (the default) the anchors are placed at ``z + dz / 2`` (a car anchor at -1.78 + 0.78 = -1.0 m).
  Anchor order: ``(y, x, class, rotation)``, the order of mmdetection3d's flattened anchors and of the
  conv outputs (channel ``a * C + c`` of the class map is anchor ``a = class_size * R + rotation``).
- Assignment (``Max3DIoUAssigner`` with ``assign_per_class=True``): the anchors of class ``c`` are
  matched to the ground-truth boxes of class ``c`` only (which keeps the IoU matrix at
  ``Y * X * R`` x ``M_c``); the IoU is the exact rotated BEV IoU
  (:func:`nsmae.ops.box_iou.box_iou_rotated_bev`; mmdetection3d uses the axis-aligned "nearest BEV"
  IoU for speed). An anchor whose best IoU is ``< neg_iou_thr`` is a negative, ``>= pos_iou_thr`` a
  positive of its best box, anything between is ignored; then every box also takes the anchors of
  its highest IoU when that IoU is ``>= min_pos_iou`` (mmdet's low-quality matches, all anchors tied
  at the maximum, a later box winning a shared anchor as in mmdet's loop).
- Box coder (``DeltaXYZWLHRBBoxCoder``): ``(dx / d, dy / d, dz / h_a, log(l / l_a), log(w / w_a),
  log(h / h_a), yaw - yaw_a)`` with ``d = sqrt(l_a^2 + w_a^2)``. mmdetection3d shifts both boxes from
  their bottoms to their centres before encoding; ours are centred already, so the numbers match.
- Losses: sigmoid focal loss (alpha 0.25, gamma 2) over all non-ignored anchors, smooth-L1
  (beta 1/9, weight 2) on the positives' deltas with SECOND's sine difference on the yaw
  (``sin(a - b) = sin a cos b - cos a sin b``, so the box loss is blind to a flip by pi), and a
  2-bin direction cross-entropy (weight 0.2) on the positives; each is divided by the number of
  positives (at least 1 per sample, as mmdetection3d).
- Direction: bin ``floor(((yaw - dir_offset) mod 2 pi) / pi)``; decoding puts the regressed yaw into
  ``[dir_offset + dir_limit_offset * pi, ... + pi)`` and adds pi for bin 1 (mmdet3d's ``limit_period``
  fix-up), then wraps it to [-pi, pi).
- Prediction: sigmoid scores, the ``nms_pre`` anchors of highest class score, decode, per class a
  score threshold and rotated BEV NMS (:func:`nsmae.ops.nms.nms_rotated_bev`), at most ``max_num``
  boxes (mmdetection3d's KITTI SECOND test settings are the defaults).

BEV maps are ``(B, C, Y, X)``: rows along lidar y, columns along x, origin at ``(x_min, y_min)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.heads.bev_seg_head import sigmoid_focal_loss
from nsmae.ops.box_iou import box_iou_rotated_bev
from nsmae.ops.nms import nms_rotated_bev
from nsmae.registry import MODELS
from nsmae.structures import Geometry, require_classes, valid_box_mask, wrap_angle
from nsmae.typing import Tensor

__all__ = [
    "AnchorHead3D",
    "limit_period",
    "grid_anchors",
    "encode_boxes",
    "decode_boxes",
    "max_iou_assign",
    "direction_target",
    "add_sin_difference",
    "smooth_l1",
]

#: mmdetection3d's KITTI SECOND anchors, in the order of ``KITTI_CLASSES`` (Car, Pedestrian, Cyclist);
#: the z values are the anchors' BOTTOM (see ``range_z_is_bottom``).
KITTI_ANCHOR_RANGES = ((0.0, -40.0, -1.78, 70.4, 40.0, -1.78),
                       (0.0, -40.0, -0.6, 70.4, 40.0, -0.6),
                       (0.0, -40.0, -0.6, 70.4, 40.0, -0.6))
KITTI_ANCHOR_SIZES = ((3.9, 1.6, 1.56), (0.8, 0.6, 1.73), (1.76, 0.6, 1.73))


# ----------------------------------------------------------------------------- geometry helpers
def limit_period(val: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    """mmdet3d's ``limit_period``: ``val - floor(val / period + offset) * period``, in
    ``[-offset * period, (1 - offset) * period)``."""
    return val - torch.floor(val / period + offset) * period


def grid_anchors(featmap_size: Sequence[int], ranges: Tensor, sizes: Tensor, rotations: Tensor,
                 z_is_bottom: bool = True) -> Tensor:
    """Anchors at the cell centres of a ``(Y, X)`` map, one set per (range, size) row.

    Args:
        featmap_size: ``(Y, X)``.
        ranges: ``(S, 6)`` ``[x0, y0, z0, x1, y1, z1]`` per anchor size.
        sizes: ``(S, 3)`` ``(dx, dy, dz)`` (length along the heading, width, height).
        rotations: ``(R,)`` yaw angles.
        z_is_bottom: the ranges' z is the anchor's bottom (mmdetection3d's KITTI values); the anchor's
            geometric centre is then placed ``dz / 2`` higher.

    Returns:
        ``(Y, X, S, R, 7)`` anchors ``(x, y, z, dx, dy, dz, yaw)``, dtype and device of ``ranges``.
    """
    ny, nx = int(featmap_size[0]), int(featmap_size[1])
    n_sizes, n_rot = ranges.shape[0], rotations.shape[0]
    ix = torch.arange(nx, dtype=ranges.dtype, device=ranges.device) + 0.5
    iy = torch.arange(ny, dtype=ranges.dtype, device=ranges.device) + 0.5
    xs = ranges[:, 0:1] + ix * (ranges[:, 3:4] - ranges[:, 0:1]) / nx  # (S, X)
    ys = ranges[:, 1:2] + iy * (ranges[:, 4:5] - ranges[:, 1:2]) / ny  # (S, Y)
    zs = 0.5 * (ranges[:, 2] + ranges[:, 5]) + (0.5 * sizes[:, 2] if z_is_bottom else 0.0)  # (S,)
    shape = (ny, nx, n_sizes, n_rot)
    x = xs.t()[None, :, :, None].expand(shape)
    y = ys.t()[:, None, :, None].expand(shape)
    z = zs[None, None, :, None].expand(shape)
    size = sizes[None, None, :, None, :].expand(*shape, 3)
    yaw = rotations[None, None, None, :].expand(shape)
    return torch.cat([x[..., None], y[..., None], z[..., None], size, yaw[..., None]], dim=-1)


def encode_boxes(anchors: Tensor, boxes: Tensor) -> Tensor:
    """SECOND's box deltas of ``boxes`` w.r.t. ``anchors`` (both ``(..., 7)``, geometric centres).

    Returns ``(..., 7)`` ``((x - x_a) / d, (y - y_a) / d, (z - z_a) / dz_a, log(dx / dx_a), log(dy / dy_a),
    log(dz / dz_a), yaw - yaw_a)`` with ``d = sqrt(dx_a^2 + dy_a^2)``.
    """
    xa, ya, za, la, wa, ha, ra = anchors[..., :7].unbind(-1)
    xg, yg, zg, lg, wg, hg, rg = boxes[..., :7].unbind(-1)
    diag = torch.sqrt(la**2 + wa**2)
    return torch.stack([(xg - xa) / diag, (yg - ya) / diag, (zg - za) / ha,
                        torch.log(lg / la), torch.log(wg / wa), torch.log(hg / ha), rg - ra], dim=-1)


def decode_boxes(anchors: Tensor, deltas: Tensor) -> Tensor:
    """Inverse of :func:`encode_boxes`: ``(..., 7)`` anchors and deltas -> ``(..., 7)`` boxes (yaw not wrapped)."""
    xa, ya, za, la, wa, ha, ra = anchors[..., :7].unbind(-1)
    xt, yt, zt, lt, wt, ht, rt = deltas[..., :7].unbind(-1)
    diag = torch.sqrt(la**2 + wa**2)
    return torch.stack([xt * diag + xa, yt * diag + ya, zt * ha + za,
                        torch.exp(lt) * la, torch.exp(wt) * wa, torch.exp(ht) * ha, rt + ra], dim=-1)


def max_iou_assign(overlaps: Tensor, pos_iou_thr: float, neg_iou_thr: float, min_pos_iou: float,
                   gt_max_assign_all: bool = True) -> Tensor:
    """mmdet's ``MaxIoUAssigner.assign_wrt_overlaps`` (with low-quality matches), vectorised.

    Args:
        overlaps: ``(M, A)`` IoU of M ground-truth boxes with A anchors.
        pos_iou_thr, neg_iou_thr: best IoU ``>= pos_iou_thr`` -> positive, ``< neg_iou_thr`` -> negative.
        min_pos_iou: a box also takes its best anchor(s) when that IoU is ``>= min_pos_iou`` (and > 0).
        gt_max_assign_all: give a box every anchor tied at its best IoU (else only the first).

    Returns:
        ``(A,)`` long: -1 ignored, 0 negative, ``k > 0`` positive of box ``k - 1``.
    """
    num_gt, num_anchors = overlaps.shape
    if num_gt == 0:
        return torch.zeros(num_anchors, dtype=torch.long, device=overlaps.device)
    assigned = torch.full((num_anchors,), -1, dtype=torch.long, device=overlaps.device)
    max_ov, argmax = overlaps.max(dim=0)
    assigned[(max_ov >= 0) & (max_ov < neg_iou_thr)] = 0
    pos = max_ov >= pos_iou_thr
    assigned[pos] = argmax[pos] + 1
    gt_max, gt_arg = overlaps.max(dim=1)
    ok = (gt_max >= min_pos_iou) & (gt_max > 0)  # (M,)
    gt_index = torch.arange(1, num_gt + 1, device=overlaps.device)
    if gt_max_assign_all:
        hit = (overlaps == gt_max[:, None]) & ok[:, None]  # (M, A)
    else:
        hit = torch.zeros_like(overlaps, dtype=torch.bool)
        hit[gt_index[ok] - 1, gt_arg[ok]] = True
    # mmdet loops over the boxes in order, so a later box overwrites an earlier one on a shared anchor
    best = (hit.long() * gt_index[:, None]).max(dim=0).values  # (A,) 0 where no box claims the anchor
    return torch.where(best > 0, best, assigned)


def direction_target(yaw: Tensor, dir_offset: float, num_bins: int = 2) -> Tensor:
    """mmdet3d's ``get_direction_target``: the bin of ``(yaw - dir_offset) mod 2 pi`` among ``num_bins``."""
    offset_rot = limit_period(yaw - dir_offset, 0.0, 2 * math.pi)
    return torch.floor(offset_rot / (2 * math.pi / num_bins)).long().clamp(0, num_bins - 1)


def add_sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """SECOND's sine difference: column 6 becomes ``sin(p) cos(t)`` in ``pred`` and ``cos(p) sin(t)`` in
    ``target`` (their difference is ``sin(p - t)``); the other columns are unchanged."""
    p, t = pred[..., 6:7], target[..., 6:7]
    pred = torch.cat([pred[..., :6], torch.sin(p) * torch.cos(t), pred[..., 7:]], dim=-1)
    target = torch.cat([target[..., :6], torch.cos(p) * torch.sin(t), target[..., 7:]], dim=-1)
    return pred, target


def smooth_l1(pred: Tensor, target: Tensor, beta: float) -> Tensor:
    """Element-wise smooth-L1 (mmdet's): ``0.5 d^2 / beta`` for ``|d| < beta``, else ``|d| - beta / 2``."""
    d = (pred - target).abs()
    if beta <= 0:
        return d
    return torch.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)


def _per_class(name: str, value, n: int) -> tuple[float, ...]:
    if isinstance(value, (int, float)):
        return (float(value),) * n
    vals = tuple(float(v) for v in value)
    if len(vals) != n:
        raise ConfigError(f"AnchorHead3D: {name} needs one value or one per class ({n}), got {list(vals)}")
    return vals


# ----------------------------------------------------------------------------- the head
@MODELS.register_module()
class AnchorHead3D(nn.Module):
    """SECOND / PointPillars anchor head on a BEV map (mmdetection3d's ``Anchor3DHead``).

    Args:
        in_channels: channels of the input BEV map (512 after SECOND + SECONDFPN).
        classes: the detector's class names; anchor size ``c`` belongs to class ``c``.
        anchor_ranges: one ``[x0, y0, z0, x1, y1, z1]`` per class (or a single one for all); the x / y
            bounds are the BEV map's extent (``point_cloud_range`` x / y).
        anchor_sizes: one ``(dx, dy, dz)`` per class (length, width, height in metres).
        anchor_rotations: anchor yaws (radians).
        range_z_is_bottom: the ranges' z is the anchor BOTTOM (mmdetection3d's KITTI convention); the
            anchors are then placed at ``z + dz / 2``, their geometric centre. False: z is the centre.
        pos_iou_thr, neg_iou_thr, min_pos_iou: per-class (or shared) assignment thresholds on the rotated
            BEV IoU (Car 0.6 / 0.45, Pedestrian and Cyclist 0.5 / 0.35); ``min_pos_iou`` defaults to
            ``neg_iou_thr`` as in mmdetection3d's configs.
        dir_offset, dir_limit_offset: direction-bin offset (radians) and the decoding period offset.
        focal_alpha, focal_gamma, loss_cls_weight: sigmoid focal classification loss.
        smooth_l1_beta, loss_bbox_weight: box regression loss; code_weight: optional 7 per-delta weights.
        loss_dir_weight: direction cross-entropy weight.
        nms_pre, score_thr, nms_thr, max_num: test settings (candidates before NMS, class score threshold,
            rotated BEV NMS IoU, boxes kept per sample).
        geometry, out_size_factor: optional: the detector's :class:`~nsmae.structures.Geometry` (handed down)
            and the map's stride in voxels; when given, the anchor x / y ranges must equal the geometry's BEV
            range and (with ``out_size_factor``) the input map must be ``geometry.bev_shape(out_size_factor)``.

    ``forward(feats)`` takes the BEV map ``(B, C, Y, X)`` (or a sequence whose first item is it) and returns
    ``{"cls_score": (B, A * num_classes, Y, X), "bbox_pred": (B, A * 7, Y, X), "dir_cls_pred": (B, A * 2, Y, X)}``
    with ``A = num_classes * len(anchor_rotations)`` anchors per cell.
    """

    box_code_size = 7

    def __init__(
        self,
        in_channels: int,
        classes: Sequence[str] | None = None,
        anchor_ranges: Sequence[Sequence[float]] = KITTI_ANCHOR_RANGES,
        anchor_sizes: Sequence[Sequence[float]] = KITTI_ANCHOR_SIZES,
        anchor_rotations: Sequence[float] = (0.0, math.pi / 2),
        range_z_is_bottom: bool = True,
        pos_iou_thr: float | Sequence[float] = (0.6, 0.5, 0.5),
        neg_iou_thr: float | Sequence[float] = (0.45, 0.35, 0.35),
        min_pos_iou: float | Sequence[float] | None = None,
        dir_offset: float = 0.7854,
        dir_limit_offset: float = 0.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        loss_cls_weight: float = 1.0,
        smooth_l1_beta: float = 1.0 / 9.0,
        loss_bbox_weight: float = 2.0,
        code_weight: Sequence[float] | None = None,
        loss_dir_weight: float = 0.2,
        nms_pre: int = 100,
        score_thr: float = 0.1,
        nms_thr: float = 0.01,
        max_num: int = 50,
        geometry: Geometry | Mapping | None = None,
        out_size_factor: int | None = None,
    ):
        super().__init__()
        self.classes = require_classes(classes, "AnchorHead3D")
        self.num_classes = len(self.classes)
        if self.num_classes == 0:
            raise ConfigError("AnchorHead3D: classes is empty")
        sizes = [list(map(float, s)) for s in anchor_sizes]
        ranges = [list(map(float, r)) for r in anchor_ranges]
        if len(ranges) == 1:
            ranges = ranges * len(sizes)
        if len(sizes) != self.num_classes or len(ranges) != self.num_classes:
            raise ConfigError(f"AnchorHead3D: one anchor size and range per class is needed ({self.num_classes} "
                              f"classes {list(self.classes)}), got {len(sizes)} sizes and {len(ranges)} ranges")
        if any(len(s) != 3 or min(s) <= 0 for s in sizes):
            raise ConfigError(f"AnchorHead3D: anchor_sizes must be positive (dx, dy, dz) triples, got {sizes}")
        if any(len(r) != 6 or r[3] <= r[0] or r[4] <= r[1] for r in ranges):
            raise ConfigError(f"AnchorHead3D: anchor_ranges must be [x0, y0, z0, x1, y1, z1] with x1 > x0, y1 > y0, "
                              f"got {ranges}")
        rotations = [float(r) for r in anchor_rotations]
        if not rotations:
            raise ConfigError("AnchorHead3D: anchor_rotations is empty")
        self.register_buffer("anchor_ranges", torch.tensor(ranges, dtype=torch.float64), persistent=False)
        self.register_buffer("anchor_sizes", torch.tensor(sizes, dtype=torch.float64), persistent=False)
        self.register_buffer("anchor_rotations", torch.tensor(rotations, dtype=torch.float64), persistent=False)
        self.range_z_is_bottom = bool(range_z_is_bottom)
        self.num_rotations = len(rotations)
        self.num_anchors = self.num_classes * self.num_rotations  # per BEV cell

        self.pos_iou_thr = _per_class("pos_iou_thr", pos_iou_thr, self.num_classes)
        self.neg_iou_thr = _per_class("neg_iou_thr", neg_iou_thr, self.num_classes)
        self.min_pos_iou = _per_class("min_pos_iou", self.neg_iou_thr if min_pos_iou is None else min_pos_iou,
                                      self.num_classes)
        for c, (p, n) in enumerate(zip(self.pos_iou_thr, self.neg_iou_thr)):
            if not 0 <= n <= p <= 1:
                raise ConfigError(f"AnchorHead3D: class {self.classes[c]!r} needs 0 <= neg_iou_thr <= pos_iou_thr "
                                  f"<= 1, "
                                  f"got neg {n}, pos {p}")
        self.dir_offset = float(dir_offset)
        self.dir_limit_offset = float(dir_limit_offset)
        self.focal_alpha, self.focal_gamma = float(focal_alpha), float(focal_gamma)
        self.loss_cls_weight = float(loss_cls_weight)
        self.smooth_l1_beta = float(smooth_l1_beta)
        self.loss_bbox_weight = float(loss_bbox_weight)
        self.loss_dir_weight = float(loss_dir_weight)
        if code_weight is not None and len(code_weight) != self.box_code_size:
            raise ConfigError(f"AnchorHead3D: code_weight needs {self.box_code_size} values, got {list(code_weight)}")
        self.code_weight = None if code_weight is None else [float(w) for w in code_weight]
        self.nms_pre, self.score_thr, self.nms_thr, self.max_num = int(nms_pre), float(score_thr), float(nms_thr), \
            int(max_num)

        self.expected_size = None
        if geometry is not None:
            geometry = Geometry.build(geometry, "AnchorHead3D")
            pcr = list(geometry.point_cloud_range)
            for c, r in enumerate(ranges):
                if any(abs(r[k] - pcr[k]) > 1e-6 for k in (0, 1, 3, 4)):
                    raise ConfigError(
                        f"AnchorHead3D: the anchor range of {self.classes[c]!r} {r} must span the BEV grid: its x / y "
                        f"bounds must equal point_cloud_range {pcr} (x0, y0, x1, y1) so anchors sit at cell centres")
            if out_size_factor is not None:
                self.expected_size = geometry.bev_shape(out_size_factor)

        self.conv_cls = nn.Conv2d(in_channels, self.num_anchors * self.num_classes, 1)
        self.conv_reg = nn.Conv2d(in_channels, self.num_anchors * self.box_code_size, 1)
        self.conv_dir_cls = nn.Conv2d(in_channels, self.num_anchors * 2, 1)
        for conv in (self.conv_cls, self.conv_reg, self.conv_dir_cls):  # mmdet3d's init: Normal(std=0.01)
            nn.init.normal_(conv.weight, std=0.01)
            nn.init.zeros_(conv.bias)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))  # prior probability 0.01

    # ------------------------------------------------------------------ anchors
    def anchors(self, featmap_size: Sequence[int], device=None, dtype: torch.dtype = torch.float32) -> Tensor:
        """``(Y, X, num_classes, R, 7)`` anchors of a ``(Y, X)`` map (geometric centres; see the module docstring)."""
        a = grid_anchors(featmap_size, self.anchor_ranges, self.anchor_sizes, self.anchor_rotations,
                         self.range_z_is_bottom)
        return a.to(device=device if device is not None else self.anchor_ranges.device, dtype=dtype)

    # ------------------------------------------------------------------ forward
    def forward(self, feats: Tensor | Sequence[Tensor]) -> dict[str, Tensor]:
        """Raw predictions on a ``(B, C, Y, X)`` BEV map (rows along y, columns along x)."""
        if isinstance(feats, (list, tuple)):
            if not feats:
                raise ValueError("AnchorHead3D: feats is an empty sequence")
            feats = feats[0]
        if not isinstance(feats, Tensor) or feats.dim() != 4 or feats.shape[1] != self.conv_cls.in_channels:
            got = tuple(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
            error = ValueError if isinstance(feats, Tensor) else TypeError
            raise error(f"AnchorHead3D: feats must be a (B, {self.conv_cls.in_channels}, Y, X) BEV map, got {got}")
        if self.expected_size is not None and tuple(feats.shape[-2:]) != self.expected_size:
            raise DataError(f"AnchorHead3D: the BEV map is {tuple(feats.shape[-2:])} (Y, X) but point_cloud_range, "
                            f"voxel_size and out_size_factor give {self.expected_size}")
        return {"cls_score": self.conv_cls(feats), "bbox_pred": self.conv_reg(feats),
                "dir_cls_pred": self.conv_dir_cls(feats)}

    # ------------------------------------------------------------------ targets
    def _check_gt(self, gt_bboxes_3d, gt_labels_3d, batch: int) -> None:
        if len(gt_bboxes_3d) != batch or len(gt_labels_3d) != batch:
            raise ValueError(f"AnchorHead3D: expected {batch} gt_bboxes_3d / gt_labels_3d (one per sample), got "
                             f"{len(gt_bboxes_3d)} and {len(gt_labels_3d)}")
        for b, (boxes, labels) in enumerate(zip(gt_bboxes_3d, gt_labels_3d)):
            if not isinstance(boxes, Tensor) or boxes.dim() != 2 or boxes.shape[1] < 7:
                got = tuple(boxes.shape) if isinstance(boxes, Tensor) else type(boxes).__name__
                raise DataError(f"AnchorHead3D: gt_bboxes_3d[{b}] must be (M, >=7) (x, y, z, dx, dy, dz, yaw), "
                                f"got {got}")
            if not isinstance(labels, Tensor) or labels.shape != boxes.shape[:1] or labels.is_floating_point():
                got = (labels.dtype, tuple(labels.shape)) if isinstance(labels, Tensor) else type(labels).__name__
                raise DataError(f"AnchorHead3D: gt_labels_3d[{b}] must be an integer ({boxes.shape[0]},) tensor, "
                                f"got {got}")
            if labels.numel() and int(labels.max()) >= self.num_classes:
                raise DataError(f"AnchorHead3D: gt_labels_3d[{b}] has label {int(labels.max())} but the head has "
                                f"{self.num_classes} classes {list(self.classes)}")
            keep = labels >= 0
            box7 = boxes[keep, :7]
            if not bool(torch.isfinite(box7).all()) or (box7.numel() and float(box7[:, 3:6].min()) <= 0):
                raise DataError(f"AnchorHead3D: gt_bboxes_3d[{b}] has a non-finite value or a non-positive size "
                                f"(dx, dy, dz) in a box that is not ignored (label >= 0)")

    @torch.no_grad()
    def get_targets(self, anchors: Tensor, gt_bboxes_3d: Sequence[Tensor], gt_labels_3d: Sequence[Tensor]) -> dict:
        """Assign anchors to boxes and encode the regression targets.

        Args:
            anchors: ``(Y, X, num_classes, R, 7)`` from :meth:`anchors`.
            gt_bboxes_3d, gt_labels_3d: per sample ``(M, >=7)`` boxes and ``(M,)`` labels (< 0: ignored, the
                box is left out of the assignment).

        Returns:
            dict of per-sample stacks over the flattened anchors ``A_all = Y * X * num_classes * R``
            (order ``(y, x, class, rotation)``): ``labels`` (B, A_all) long (``num_classes`` = background),
            ``label_weights`` (B, A_all) float (0 = ignored), ``pos`` (B, A_all) bool, ``bbox_targets``
            (B, A_all, 7), ``dir_targets`` (B, A_all) long.
        """
        ny, nx, n_cls, n_rot, _ = anchors.shape
        flat = anchors.reshape(-1, 7)
        index = torch.arange(flat.shape[0], device=flat.device).view(ny, nx, n_cls, n_rot)
        out = {k: [] for k in ("labels", "label_weights", "pos", "bbox_targets", "dir_targets")}
        for boxes, labels in zip(gt_bboxes_3d, gt_labels_3d):
            boxes = boxes[:, :7].to(device=flat.device, dtype=flat.dtype)
            labels = labels.to(flat.device)
            cls = torch.full((flat.shape[0],), n_cls, dtype=torch.long, device=flat.device)
            weight = torch.zeros(flat.shape[0], dtype=flat.dtype, device=flat.device)
            targets = torch.zeros_like(flat)
            dirs = torch.zeros(flat.shape[0], dtype=torch.long, device=flat.device)
            for c in range(n_cls):  # each class's anchors against that class's boxes only
                idx = index[:, :, c].reshape(-1)
                anchors_c = flat[idx]
                gt_c = boxes[labels == c]
                overlaps = box_iou_rotated_bev(gt_c, anchors_c)  # (M_c, Y*X*R)
                assigned = max_iou_assign(overlaps, self.pos_iou_thr[c], self.neg_iou_thr[c], self.min_pos_iou[c])
                weight[idx[assigned >= 0]] = 1.0
                pos = assigned > 0
                pos_idx = idx[pos]
                matched = gt_c[assigned[pos] - 1]
                cls[pos_idx] = c
                targets[pos_idx] = encode_boxes(anchors_c[pos], matched)
                dirs[pos_idx] = direction_target(matched[:, 6], self.dir_offset)
            out["labels"].append(cls)
            out["label_weights"].append(weight)
            out["pos"].append(cls < n_cls)
            out["bbox_targets"].append(targets)
            out["dir_targets"].append(dirs)
        return {k: torch.stack(v) for k, v in out.items()}

    # ------------------------------------------------------------------ loss
    def _flatten(self, preds: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """``(B, A_all, C)`` logits, ``(B, A_all, 7)`` deltas, ``(B, A_all, 2)`` direction logits."""
        for key in ("cls_score", "bbox_pred", "dir_cls_pred"):
            if key not in preds:
                raise ValueError(f"AnchorHead3D: preds lacks {key!r} (pass the dict forward() returned)")
        batch = preds["cls_score"].shape[0]
        cls = preds["cls_score"].permute(0, 2, 3, 1).reshape(batch, -1, self.num_classes)
        reg = preds["bbox_pred"].permute(0, 2, 3, 1).reshape(batch, -1, self.box_code_size)
        dirs = preds["dir_cls_pred"].permute(0, 2, 3, 1).reshape(batch, -1, 2)
        return cls, reg, dirs

    def loss(self, preds: dict[str, Tensor], gt_bboxes_3d: Sequence[Tensor],
             gt_labels_3d: Sequence[Tensor]) -> dict[str, Tensor]:
        """Focal classification, smooth-L1 box and direction losses.

        Args:
            preds: the dict :meth:`forward` returned.
            gt_bboxes_3d: per sample ``(M, >=7)`` lidar-frame boxes (geometric centre; columns after 7 ignored).
            gt_labels_3d: per sample ``(M,)`` long labels into ``classes`` (< 0: ignored).

        Returns:
            ``{"loss_cls", "loss_bbox", "loss_dir"}`` scalars, each divided by the number of positive
            anchors (at least 1 per sample).
        """
        cls, reg, dirs = self._flatten(preds)
        batch = cls.shape[0]
        self._check_gt(gt_bboxes_3d, gt_labels_3d, batch)
        anchors = self.anchors(preds["cls_score"].shape[-2:], device=cls.device)
        t = self.get_targets(anchors, gt_bboxes_3d, gt_labels_3d)
        num_pos = t["pos"].sum(dim=1).clamp(min=1).sum().to(torch.float32)
        cls, reg, dirs = cls.float(), reg.float(), dirs.float()

        onehot = F.one_hot(t["labels"], self.num_classes + 1)[..., : self.num_classes].to(cls.dtype)
        focal = sigmoid_focal_loss(cls, onehot, self.focal_alpha, self.focal_gamma)  # (B, A_all, C)
        loss_cls = (focal * t["label_weights"][..., None]).sum() / num_pos

        pos = t["pos"]
        pos_pred, pos_target = add_sin_difference(reg[pos], t["bbox_targets"][pos])
        box = smooth_l1(pos_pred, pos_target, self.smooth_l1_beta)  # (P, 7)
        if self.code_weight is not None:
            box = box * box.new_tensor(self.code_weight)
        loss_dir = F.cross_entropy(dirs[pos], t["dir_targets"][pos], reduction="sum")
        # zero-positive batches still touch every output so that DDP sees a gradient for each parameter
        keep_graph = 0.0 * (reg.sum() + dirs.sum())
        return {
            "loss_cls": self.loss_cls_weight * loss_cls,
            "loss_bbox": self.loss_bbox_weight * box.sum() / num_pos + keep_graph,
            "loss_dir": self.loss_dir_weight * loss_dir / num_pos + keep_graph,
        }

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def decode(self, preds: dict[str, Tensor], nms_pre: int | None = None) -> list[dict[str, Tensor]]:
        """Candidate boxes before NMS: the ``nms_pre`` anchors of highest class score, decoded, yaw fixed.

        Args:
            preds: the dict :meth:`forward` returned.
            nms_pre: candidates kept per sample (default ``self.nms_pre``; <= 0 keeps every anchor).

        Returns:
            per sample ``{"boxes_3d": (K, 7), "scores": (K, num_classes) sigmoid scores, "anchor_index": (K,)}``
            with the yaw put in the half-turn chosen by the direction classifier and wrapped to [-pi, pi).
        """
        cls, reg, dirs = self._flatten(preds)
        anchors = self.anchors(preds["cls_score"].shape[-2:], device=cls.device).reshape(-1, 7)
        nms_pre = self.nms_pre if nms_pre is None else int(nms_pre)
        out = []
        for b in range(cls.shape[0]):
            scores = cls[b].float().sigmoid()
            keep = torch.arange(scores.shape[0], device=scores.device)
            if 0 < nms_pre < scores.shape[0]:
                keep = scores.max(dim=1).values.topk(nms_pre).indices
            boxes = decode_boxes(anchors[keep], reg[b, keep].float())
            dir_label = dirs[b, keep].argmax(dim=-1)
            dir_rot = limit_period(boxes[:, 6] - self.dir_offset, self.dir_limit_offset, math.pi)
            yaw = wrap_angle(dir_rot + self.dir_offset + math.pi * dir_label.to(boxes.dtype))
            boxes = torch.cat([boxes[:, :6], yaw[:, None]], dim=1)
            out.append({"boxes_3d": boxes, "scores": scores[keep], "anchor_index": keep})
        return out

    @torch.no_grad()
    def predict(self, preds: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        """Detections per sample: :meth:`decode`, then per class ``score > score_thr`` and rotated BEV NMS.

        Returns:
            per sample ``{"boxes_3d": (K, 7), "scores_3d": (K,), "labels_3d": (K,) long}``, at most
            ``max_num`` boxes in descending score order.
        """

        results = []
        for cand in self.decode(preds):
            boxes, scores = cand["boxes_3d"], cand["scores"]
            valid = valid_box_mask(boxes)
            kept_boxes, kept_scores, kept_labels = [], [], []
            for c in range(self.num_classes):
                mask = (scores[:, c] > self.score_thr) & valid
                b_c, s_c = boxes[mask], scores[mask, c]
                keep = nms_rotated_bev(b_c, s_c, self.nms_thr)
                kept_boxes.append(b_c[keep])
                kept_scores.append(s_c[keep])
                kept_labels.append(torch.full((keep.numel(),), c, dtype=torch.long, device=boxes.device))
            boxes_k, scores_k, labels_k = torch.cat(kept_boxes), torch.cat(kept_scores), torch.cat(kept_labels)
            order = torch.sort(scores_k, descending=True, stable=True).indices[: self.max_num]
            results.append({"boxes_3d": boxes_k[order], "scores_3d": scores_k[order], "labels_3d": labels_k[order]})
        return results
