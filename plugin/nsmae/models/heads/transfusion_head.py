"""BEVFusion's TransFusion detection head (TransFusion-L, Bai et al. 2022), in plain PyTorch.

The head BEVFusion's detection numbers were obtained with (mmdetection3d ``projects/BEVFusion``
``TransFusionHead``, ``TransformerDecoderLayer``, ``HungarianAssigner3D``, ``TransFusionBBoxCoder``):

1. A 3x3 shared conv maps the (B, C, Y, X) BEV map to ``hidden_channel`` features; a conv-BN-ReLU +
   conv branch predicts a dense class heatmap (B, num_classes, Y, X).
2. Query initialisation: the sigmoid heatmap (detached) keeps only its 3x3 local maxima
   (``nms_kernel_size``; the classes in ``local_max_exempt``, small objects, keep every cell), and the
   top ``num_proposals`` (class, cell) pairs over all classes become object queries: the BEV features
   of the cell plus a learned class embedding (a 1x1 conv of the one-hot class), positioned at the
   cell centre.
3. ``num_decoder_layers`` transformer decoder layers (post-norm; self-attention among the queries,
   cross-attention to the flattened BEV map, FFN), with learned positional embeddings of the cell
   coordinates (``PositionEmbeddingLearned``); queries and keys carry their embeddings in the values
   too, as BEVFusion does. After every layer 1x1-conv heads predict the box (centre offset from the
   query position, height, log size, (sin, cos) yaw, velocity) and class logits; the next layer's
   query position is that layer's centre (detached). Every layer is supervised (auxiliary losses).
4. Training targets per sample and layer: a Hungarian assignment (:func:`nsmae.ops.assignment.
   linear_sum_assignment`) of proposals to ground truth on the cost ``0.15 * focal class cost +
   0.25 * L1 distance of BEV centres normalised by the range - 0.25 * 3D IoU``; matched proposals get
   encoded box targets and the box's class, the rest the background (all-zero one-hot). Losses:
   sigmoid focal loss on the class logits (1.0), L1 on the encoded boxes (0.25, ``code_weights``),
   Gaussian focal loss on the dense heatmap (1.0) against CenterPoint Gaussians.
5. ``predict``: the last layer's boxes, scored ``sigmoid(cls) * heatmap score of the query's (class,
   cell)`` (only the query's class can score), then the score threshold and ``post_center_range``.

Where this differs from mmdetection3d, on purpose:

- Geometry follows nsmae's conventions: boxes are geometric-centre (mmdet3d's bottom-centre shift in
  the coder is gone), the BEV map is (B, C, Y, X) with rows along y (mmdet3d's BEVFusion port lays
  it out (X, Y) and swaps the heatmap axes to match), centres and positional embeddings use
  (column + 0.5, row + 0.5) cell coordinates.
- The local-max filter pads the map, so border cells can be proposals (mmdet3d zeroes the border
  ring of the filter, which silently drops objects in the outermost cells).
- Each layer's focal and L1 terms are averaged over that layer's matched proposals (mmdet3d divides
  every layer by the positives of all layers together; the same with one decoder layer).
- No NMS by default (BEVFusion's nuScenes config uses none either); ``test_cfg['nms']`` adds per-class
  rotated-BEV-IoU or circle NMS (:mod:`nsmae.ops.nms`).

Coordinates: ``cell (row j, column i)`` covers x in [x_min + i*sx, x_min + (i+1)*sx), y likewise, with
``sx = voxel_size[0] * out_size_factor``, ``sy = voxel_size[1] * out_size_factor`` and ``(x_min,
y_min) = point_cloud_range[:2]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nsmae.errors import ConfigError, DataError, NonFiniteLossError
from nsmae.models.heads.bev_seg_head import sigmoid_focal_loss
from nsmae.models.heads.gaussian import draw_gaussians, gaussian_focal_loss, gaussian_radius
from nsmae.models.heads.utils import merge_cfg
from nsmae.ops.assignment import linear_sum_assignment
from nsmae.ops.box_iou import box_iou_3d, box_iou_rotated_bev
from nsmae.ops.nms import batched_nms_rotated_bev, circle_nms
from nsmae.registry import MODELS
from nsmae.structures import Geometry, require_classes, valid_box_mask
from nsmae.typing import Tensor

__all__ = [
    "TransFusionHead", "TransFusionBBoxCoder", "TransFusionDecoderLayer", "PositionEmbeddingLearned",
    "gaussian_focal_loss", "focal_match_cost",
]

_DEFAULT_HEADS = {"center": (2, 2), "height": (1, 2), "dim": (3, 2), "rot": (2, 2), "vel": (2, 2)}
_BOX_HEADS = {"center": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}
_TRAIN_DEFAULTS = {
    "gaussian_overlap": 0.1, "min_radius": 2, "code_weights": None,
    "assigner": {"cls_cost": 0.15, "reg_cost": 0.25, "iou_cost": 0.25, "iou": "3d", "alpha": 0.25, "gamma": 2.0},
}
_TEST_DEFAULTS = {"score_threshold": 0.0, "post_center_range": "geometry", "nms": None}
_NMS_KEYS = {"rotated": {"type", "iou_threshold", "max_out"}, "circle": {"type", "dist_threshold", "max_out"}}
_LOSS_DEFAULTS = {
    "loss_cls": {"loss_weight": 1.0, "alpha": 0.25, "gamma": 2.0},
    "loss_bbox": {"loss_weight": 0.25},
    "loss_heatmap": {"loss_weight": 1.0, "alpha": 2.0, "gamma": 4.0},
}


def focal_match_cost(cls_logits: Tensor, gt_labels: Tensor, alpha: float = 0.25, gamma: float = 2.0,
                     eps: float = 1e-12) -> Tensor:
    """mmdet's ``FocalLossCost``: (P, M) cost of giving proposal p the class of ground truth m.

    Args:
        cls_logits: (P, C) class logits.
        gt_labels: (M,) class indices.
    Returns:
        (P, M) ``pos_cost[p, label_m] - neg_cost[p, label_m]`` with the focal-loss terms of a positive
        and a negative target for that class.
    """
    p = cls_logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, gt_labels] - neg[:, gt_labels]


class TransFusionBBoxCoder:
    """Boxes <-> TransFusion regression codes (mmdet3d's ``TransFusionBBoxCoder``, geometric centre).

    Code of a box ``(x, y, z, dx, dy, dz, yaw[, vx, vy])``: ``(cx, cy, z, log dx, log dy, log dz,
    sin yaw, cos yaw[, vx, vy])`` with ``cx = (x - x_min) / sx``, ``cy = (y - y_min) / sy`` the
    centre in BEV cell units (cell (row j, column i) spans [i, i + 1) x [j, j + 1)).

    Args:
        point_cloud_range: ``[x_min, y_min, z_min, x_max, y_max, z_max]`` (m).
        voxel_size: ``[vx, vy, ...]`` (m).
        out_size_factor: BEV cells per voxel along x and y (``sx = vx * out_size_factor``).
        with_velocity: code and box carry ``(vx, vy)`` (code size 10, box 9) or not (8, 7).
    """

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float], out_size_factor: int,
                 with_velocity: bool = True):
        self.x_min, self.y_min = float(point_cloud_range[0]), float(point_cloud_range[1])
        self.sx = float(voxel_size[0]) * out_size_factor
        self.sy = float(voxel_size[1]) * out_size_factor
        self.with_velocity = bool(with_velocity)
        self.code_size = 10 if with_velocity else 8
        self.box_dim = 9 if with_velocity else 7

    def encode(self, boxes: Tensor) -> Tensor:
        """(M, box_dim) boxes -> (M, code_size) codes (sizes must be positive)."""
        code = [(boxes[:, 0] - self.x_min) / self.sx, (boxes[:, 1] - self.y_min) / self.sy, boxes[:, 2],
                boxes[:, 3].log(), boxes[:, 4].log(), boxes[:, 5].log(), torch.sin(boxes[:, 6]), torch.cos(boxes[:, 6])]
        if self.with_velocity:
            code += [boxes[:, 7], boxes[:, 8]]
        return torch.stack(code, dim=1)

    def decode(self, center: Tensor, height: Tensor, dim: Tensor, rot: Tensor, vel: Tensor | None = None) -> Tensor:
        """Predictions -> boxes.

        Args:
            center: (B, 2, P) centres in cell units; height: (B, 1, P) centre z (m); dim: (B, 3, P) log
            sizes; rot: (B, 2, P) (sin, cos); vel: (B, 2, P) (m/s), needed iff ``with_velocity``.
        Returns:
            (B, P, box_dim) boxes, yaw ``atan2(sin, cos)`` in [-pi, pi).
        """
        x = center[:, 0] * self.sx + self.x_min
        y = center[:, 1] * self.sy + self.y_min
        yaw = torch.atan2(rot[:, 0], rot[:, 1])
        yaw = torch.where(yaw >= math.pi, yaw - 2 * math.pi, yaw)  # atan2 gives (-pi, pi]
        cols = [x, y, height[:, 0], dim[:, 0].exp(), dim[:, 1].exp(), dim[:, 2].exp(), yaw]
        if self.with_velocity:
            if vel is None:
                raise ValueError("TransFusionBBoxCoder.decode: with_velocity=True needs the vel predictions")
            cols += [vel[:, 0], vel[:, 1]]
        return torch.stack(cols, dim=-1)


class PositionEmbeddingLearned(nn.Module):
    """Learned absolute position embedding (BEVFusion's ``PositionEncodingLearned``).

    Args:
        input_channel: coordinates per position (2: BEV cell coordinates).
        num_pos_feats: embedding channels.
    """

    def __init__(self, input_channel: int = 2, num_pos_feats: int = 128):
        super().__init__()
        self.position_embedding_head = nn.Sequential(
            nn.Conv1d(input_channel, num_pos_feats, kernel_size=1), nn.BatchNorm1d(num_pos_feats),
            nn.ReLU(inplace=True), nn.Conv1d(num_pos_feats, num_pos_feats, kernel_size=1))

    def forward(self, xyz: Tensor) -> Tensor:
        """(B, N, input_channel) positions -> (B, N, num_pos_feats) embeddings."""
        return self.position_embedding_head(xyz.transpose(1, 2)).transpose(1, 2)


class TransFusionDecoderLayer(nn.Module):
    """One TransFusion decoder layer (post-norm): self-attention, cross-attention to the BEV map, FFN.

    Positional embeddings are added to queries, keys and values alike (BEVFusion's choice).

    Args:
        d_model: query / key channels.
        nhead: attention heads.
        dim_feedforward: FFN hidden channels.
        dropout: dropout of the attention weights, the residual branches and the FFN.
        pos_channels: coordinates fed to the positional embeddings.
    """

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int = 256, dropout: float = 0.1,
                 pos_channels: int = 2):
        super().__init__()
        if d_model % nhead != 0:
            raise ConfigError(f"TransFusionHead: hidden_channel {d_model} must be divisible by num_heads {nhead}")
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d_model), nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1, self.dropout2, self.dropout3 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)
        self.self_posembed = PositionEmbeddingLearned(pos_channels, d_model)
        self.cross_posembed = PositionEmbeddingLearned(pos_channels, d_model)

    def forward(self, query: Tensor, key: Tensor, query_pos: Tensor, key_pos: Tensor) -> Tensor:
        """Update the queries.

        Args:
            query: (B, P, C) query features; key: (B, Y*X, C) flattened BEV features;
            query_pos: (B, P, 2) and key_pos: (B, Y*X, 2) cell coordinates.
        Returns:
            (B, P, C) updated queries.
        """
        qpe = self.self_posembed(query_pos)
        kpe = self.cross_posembed(key_pos)
        q = query + qpe
        query = self.norm1(query + self.dropout1(self.self_attn(q, q, q, need_weights=False)[0]))
        k = key + kpe
        query = self.norm2(query + self.dropout2(self.cross_attn(query + qpe, k, k, need_weights=False)[0]))
        ffn = self.linear2(self.dropout(F.relu(self.linear1(query))))
        return self.norm3(query + self.dropout3(ffn))


class _SeparateHead1d(nn.Module):
    """CenterPoint's ``SeparateHead`` on query features: per output, (n - 1) 1x1 conv-BN-ReLU + a 1x1 conv."""

    def __init__(self, in_channels: int, heads: Mapping[str, tuple[int, int]], head_conv: int, init_bias: float):
        super().__init__()
        self.heads = nn.ModuleDict()
        for name, (out_channels, num_conv) in heads.items():
            layers: list[nn.Module] = []
            c = in_channels
            for _ in range(num_conv - 1):
                layers += [nn.Conv1d(c, head_conv, 1, bias=False), nn.BatchNorm1d(head_conv), nn.ReLU(inplace=True)]
                c = head_conv
            layers.append(nn.Conv1d(c, out_channels, 1))
            self.heads[name] = nn.Sequential(*layers)
            if name == "heatmap":
                nn.init.constant_(self.heads[name][-1].bias, init_bias)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """(B, C, P) -> {name: (B, out_channels, P)}."""
        return {name: head(x) for name, head in self.heads.items()}


@MODELS.register_module()
class TransFusionHead(nn.Module):
    """TransFusion-L detection head on a BEV map (see the module docstring).

    Args:
        in_channels: channels of the input (B, C, Y, X) BEV map (rows along y, columns along x).
        classes: the detector's class names (handed down from the config's ``class_names``); labels index it.
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector), whose BEV
            range the map covers.
        out_size_factor: voxels per BEV cell along x and y; the map is ``geometry.bev_shape(out_size_factor)``.
        hidden_channel: channels of the shared conv, queries and decoder.
        num_proposals: object queries per sample.
        num_decoder_layers: decoder layers, each with its own prediction heads and losses.
        num_heads: attention heads.
        ffn_channel: FFN hidden channels.
        dropout: decoder dropout.
        nms_kernel_size: window of the heatmap local-max filter.
        local_max_exempt: class names (if in ``classes``) whose heatmap keeps every cell (BEVFusion:
            pedestrian and traffic cone on nuScenes).
        common_heads: ``{name: (channels, num_conv)}`` box heads: ``center`` (2), ``height`` (1),
            ``dim`` (3), ``rot`` (2) and optionally ``vel`` (2: boxes have 9 columns; without it 7).
        num_heatmap_convs: convs of the per-query class head.
        head_conv: hidden channels of the per-query heads.
        train_cfg: ``gaussian_overlap`` (0.1), ``min_radius`` (2), ``code_weights`` (None: 1 for every code
            entry, 0.2 for velocity), ``assigner=dict(cls_cost=0.15, reg_cost=0.25, iou_cost=0.25,
            iou='3d' | 'bev', alpha=0.25, gamma=2.0)``.
        test_cfg: ``score_threshold`` (0.0: keep scores > 0; None: keep all), ``post_center_range``
            (``[x_min, y_min, z_min, x_max, y_max, z_max]`` filter on the box centre, None: none; default
            ``"geometry"``: the BEV range grown by 8 m, z in [-10, 10] m), ``nms``
            (None; ``dict(type='rotated', iou_threshold=..., max_out=None)`` or ``dict(type='circle',
            dist_threshold=..., max_out=None)`` (m): greedy NMS within each class after the filters).
        loss_cls: ``dict(loss_weight=1.0, alpha=0.25, gamma=2.0)`` sigmoid focal loss on query classes.
        loss_bbox: ``dict(loss_weight=0.25)`` L1 loss on the box codes.
        loss_heatmap: ``dict(loss_weight=1.0, alpha=2.0, gamma=4.0)`` Gaussian focal loss on the dense heatmap.
        bn_momentum: momentum of every BatchNorm.
    """

    def __init__(
        self,
        in_channels: int,
        classes: Sequence[str] | None = None,
        geometry: Geometry | Mapping | None = None,
        out_size_factor: int = 8,
        hidden_channel: int = 128,
        num_proposals: int = 200,
        num_decoder_layers: int = 1,
        num_heads: int = 8,
        ffn_channel: int = 256,
        dropout: float = 0.1,
        nms_kernel_size: int = 3,
        local_max_exempt: Sequence[str] = ("pedestrian", "traffic_cone"),
        common_heads: Mapping[str, Sequence[int]] | None = None,
        num_heatmap_convs: int = 2,
        head_conv: int = 64,
        train_cfg: Mapping | None = None,
        test_cfg: Mapping | None = None,
        loss_cls: Mapping | None = None,
        loss_bbox: Mapping | None = None,
        loss_heatmap: Mapping | None = None,
        bn_momentum: float = 0.1,
    ):
        super().__init__()
        self.classes = require_classes(classes, "TransFusionHead")
        self.num_classes = len(self.classes)
        if self.num_classes == 0:
            raise ConfigError("TransFusionHead: classes is empty")
        self.geometry = Geometry.build(geometry, "TransFusionHead")
        self.point_cloud_range = list(self.geometry.point_cloud_range)
        self.voxel_size = list(self.geometry.voxel_size)
        self.out_size_factor = int(out_size_factor)
        self.grid_y, self.grid_x = self.geometry.bev_shape(self.out_size_factor)
        if nms_kernel_size < 1 or nms_kernel_size % 2 == 0:
            raise ConfigError(f"TransFusionHead: nms_kernel_size must be a positive odd number, got {nms_kernel_size}")
        self.nms_kernel_size = int(nms_kernel_size)
        self.num_proposals = int(num_proposals)
        if not 1 <= self.num_proposals <= self.num_classes * self.grid_x * self.grid_y:
            raise ConfigError(f"TransFusionHead: num_proposals {num_proposals} must be in [1, classes x Y x X = "
                              f"{self.num_classes * self.grid_x * self.grid_y}]")
        if num_decoder_layers < 1:
            raise ConfigError(f"TransFusionHead: num_decoder_layers must be >= 1, got {num_decoder_layers}")
        self.num_decoder_layers = int(num_decoder_layers)
        self.exempt_classes = [i for i, c in enumerate(self.classes) if c in set(local_max_exempt)]

        heads = {k: tuple(int(x) for x in v) for k, v in (_DEFAULT_HEADS if common_heads is None
                                                           else common_heads).items()}
        for name, (channels, num_conv) in heads.items():
            if name not in _BOX_HEADS or channels != _BOX_HEADS[name] or num_conv < 1:
                raise ConfigError(f"TransFusionHead: common_heads[{name!r}] = {heads[name]} is not one of "
                                  f"{ {k: (c, '>=1') for k, c in _BOX_HEADS.items()} }")
        missing = {"center", "height", "dim", "rot"} - set(heads)
        if missing:
            raise ConfigError(f"TransFusionHead: common_heads lacks {sorted(missing)}")
        self.with_velocity = "vel" in heads
        self.box_heads = [k for k in ("center", "height", "dim", "rot", "vel") if k in heads]
        self.bbox_coder = TransFusionBBoxCoder(self.point_cloud_range, self.voxel_size, self.out_size_factor,
                                               self.with_velocity)
        self.box_dim = self.bbox_coder.box_dim

        self.train_cfg = merge_cfg(_TRAIN_DEFAULTS, train_cfg, "train_cfg", "TransFusionHead")
        self.test_cfg = merge_cfg(_TEST_DEFAULTS, test_cfg, "test_cfg", "TransFusionHead")
        self.loss_cfg = {k: merge_cfg(v, g, k, "TransFusionHead")
                         for (k, v), g in zip(_LOSS_DEFAULTS.items(), (loss_cls, loss_bbox, loss_heatmap))}
        if self.train_cfg["assigner"]["iou"] not in ("3d", "bev"):
            raise ConfigError(f"TransFusionHead: train_cfg.assigner.iou must be '3d' or 'bev', got "
                              f"{self.train_cfg['assigner']['iou']!r}")
        cw = self.train_cfg["code_weights"]
        if cw is None:
            cw = [1.0] * 8 + ([0.2, 0.2] if self.with_velocity else [])
        if len(cw) != self.bbox_coder.code_size:
            raise ConfigError(f"TransFusionHead: train_cfg.code_weights needs {self.bbox_coder.code_size} values "
                              f"(x, y, z, log dx, log dy, log dz, sin, cos{', vx, vy' if self.with_velocity else ''})"
                              f", got {len(cw)}")
        self.register_buffer("code_weights", torch.tensor([float(w) for w in cw]), persistent=False)
        if self.test_cfg["post_center_range"] == "geometry":
            self.test_cfg["post_center_range"] = self.geometry.limit_range()
        pcr = self.test_cfg["post_center_range"]
        if pcr is not None and len(pcr) != 6:
            raise ConfigError(f"TransFusionHead: test_cfg.post_center_range needs 6 values, got {list(pcr)}")
        nms = self.test_cfg["nms"]
        if nms is not None:
            kind = nms.get("type") if isinstance(nms, Mapping) else None
            need = "iou_threshold" if kind == "rotated" else "dist_threshold"
            if kind not in _NMS_KEYS or set(nms) - _NMS_KEYS[kind] or need not in nms:
                raise ConfigError("TransFusionHead: test_cfg.nms must be None, dict(type='rotated', "
                                  "iou_threshold=..., max_out=None) or dict(type='circle', dist_threshold=..., "
                                  f"max_out=None), got {nms!r}")

        self.shared_conv = nn.Conv2d(in_channels, hidden_channel, 3, padding=1)
        self.heatmap_head = nn.Sequential(
            nn.Conv2d(hidden_channel, hidden_channel, 3, padding=1, bias=False), nn.BatchNorm2d(hidden_channel),
            nn.ReLU(inplace=True), nn.Conv2d(hidden_channel, self.num_classes, 3, padding=1))
        self.class_encoding = nn.Conv1d(self.num_classes, hidden_channel, 1)
        self.decoder = nn.ModuleList(
            TransFusionDecoderLayer(hidden_channel, num_heads, ffn_channel, dropout) for _ in range(num_decoder_layers))
        pred_heads = dict(heads)
        pred_heads["heatmap"] = (self.num_classes, int(num_heatmap_convs))
        self.prediction_heads = nn.ModuleList(
            _SeparateHead1d(hidden_channel, pred_heads, head_conv, init_bias=-2.19) for _ in range(num_decoder_layers))

        # Cell-centre coordinates (column + 0.5, row + 0.5) of the flattened (Y, X) map, row-major.
        rows, cols = torch.meshgrid(torch.arange(self.grid_y), torch.arange(self.grid_x), indexing="ij")
        bev_pos = torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1).float() + 0.5  # (Y*X, 2)
        self.register_buffer("bev_pos", bev_pos[None], persistent=False)
        self._init_weights(bn_momentum)

    def _init_weights(self, bn_momentum: float) -> None:
        for p in self.decoder.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        nn.init.constant_(self.heatmap_head[-1].bias, -2.19)  # prior 0.1 for the focal losses (CenterPoint)
        for m in self.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                m.momentum = bn_momentum

    # ------------------------------------------------------------------ forward

    def select_proposals(self, heatmap: Tensor) -> dict[str, Tensor]:
        """Query initialisation from a (B, C, Y, X) heatmap of probabilities.

        Keeps the ``nms_kernel_size`` local maxima of every class (all cells of the exempt classes) and
        takes the top ``num_proposals`` (class, cell) pairs over all classes.

        Returns:
            ``labels`` (B, P) class of each query, ``index`` (B, P) flat cell index ``row * X + column``,
            ``pos`` (B, P, 2) cell-centre coordinates ``(column + 0.5, row + 0.5)``, ``heatmap_score``
            (B, C, P) the filtered heatmap of every class at each query's cell.
        """
        b, c, h, w = heatmap.shape
        k = self.nms_kernel_size
        local_max = F.max_pool2d(heatmap, kernel_size=k, stride=1, padding=k // 2) if k > 1 else heatmap
        if self.exempt_classes:
            keep_all = torch.zeros(c, dtype=torch.bool, device=heatmap.device)
            keep_all[self.exempt_classes] = True
            local_max = torch.where(keep_all.view(1, c, 1, 1), heatmap, local_max)
        heatmap = (heatmap * (heatmap == local_max)).view(b, c, h * w)
        top = heatmap.view(b, -1).topk(self.num_proposals, dim=-1).indices  # (B, P) over C * Y * X
        labels = torch.div(top, h * w, rounding_mode="floor")
        index = top % (h * w)
        pos = self.bev_pos.expand(b, -1, -1).gather(1, index[..., None].expand(-1, -1, 2))
        score = heatmap.gather(2, index[:, None, :].expand(-1, c, -1))
        return {"labels": labels, "index": index, "pos": pos, "heatmap_score": score}

    def forward(self, feats: Tensor | Sequence[Tensor]) -> dict:
        """Run the head.

        Args:
            feats: (B, in_channels, Y, X) BEV map (rows along y, columns along x), or a one-element list of it.
        Returns:
            dict with ``dense_heatmap`` (B, C, Y, X) logits, ``query_labels`` (B, P), ``query_index`` (B, P),
            ``query_heatmap_score`` (B, C, P) and ``layers``: one dict per decoder layer with ``center``
            (B, 2, P) (cell units, absolute), ``height`` (B, 1, P), ``dim`` (B, 3, P) (log m), ``rot`` (B, 2,
            P) (sin, cos), ``vel`` (B, 2, P) if predicted, and ``heatmap`` (B, C, P) class logits.
        """
        if isinstance(feats, (list, tuple)):
            if len(feats) != 1:
                raise ValueError(f"TransFusionHead: expected one BEV map, got a list of {len(feats)}")
            feats = feats[0]
        if feats.dim() != 4 or feats.shape[1] != self.shared_conv.in_channels or \
                tuple(feats.shape[2:]) != (self.grid_y, self.grid_x):
            raise DataError(f"TransFusionHead: expected a (B, {self.shared_conv.in_channels}, {self.grid_y}, "
                            f"{self.grid_x}) BEV map for point_cloud_range {self.point_cloud_range}, voxel_size "
                            f"{self.voxel_size} and out_size_factor {self.out_size_factor}, got {tuple(feats.shape)}")
        b = feats.shape[0]
        x = self.shared_conv(feats)
        flat = x.flatten(2)  # (B, C, Y*X)
        dense = self.heatmap_head(x)
        prop = self.select_proposals(dense.detach().sigmoid())
        query = flat.gather(2, prop["index"][:, None, :].expand(-1, flat.shape[1], -1))  # (B, C, P)
        one_hot = F.one_hot(prop["labels"], self.num_classes).permute(0, 2, 1).to(query.dtype)
        query = (query + self.class_encoding(one_hot)).transpose(1, 2)  # (B, P, C)
        key = flat.transpose(1, 2)  # (B, Y*X, C)
        key_pos = self.bev_pos.expand(b, -1, -1).to(x.dtype)
        query_pos = prop["pos"].to(x.dtype)
        layers = []
        for decoder, heads in zip(self.decoder, self.prediction_heads):
            query = decoder(query, key, query_pos, key_pos)
            res = heads(query.transpose(1, 2))
            res["center"] = res["center"] + query_pos.transpose(1, 2)
            layers.append(res)
            query_pos = res["center"].detach().transpose(1, 2)
        return {"dense_heatmap": dense, "query_labels": prop["labels"], "query_index": prop["index"],
                "query_heatmap_score": prop["heatmap_score"], "layers": layers}

    def decode_layer(self, layer: Mapping[str, Tensor]) -> Tensor:
        """(B, P, box_dim) lidar-frame boxes of one decoder layer's predictions."""
        return self.bbox_coder.decode(layer["center"], layer["height"], layer["dim"], layer["rot"], layer.get("vel"))

    # ------------------------------------------------------------------ targets

    def _check_gt(self, gt_bboxes_3d: Sequence[Tensor], gt_labels_3d: Sequence[Tensor], batch: int,
                  device: torch.device, dtype: torch.dtype) -> list[tuple[Tensor, Tensor]]:
        if len(gt_bboxes_3d) != batch or len(gt_labels_3d) != batch:
            raise ValueError(f"TransFusionHead.loss: {batch} samples predicted but {len(gt_bboxes_3d)} gt_bboxes_3d "
                             f"and {len(gt_labels_3d)} gt_labels_3d given")
        out = []
        for i, (boxes, labels) in enumerate(zip(gt_bboxes_3d, gt_labels_3d)):
            boxes = torch.as_tensor(boxes, device=device)
            labels = torch.as_tensor(labels, device=device)
            if boxes.dim() != 2 or boxes.shape[1] < self.box_dim or labels.shape != boxes.shape[:1]:
                raise DataError(f"TransFusionHead.loss: sample {i}: expected gt_bboxes_3d (M, {self.box_dim}) and "
                                f"gt_labels_3d (M,), got {tuple(boxes.shape)} and {tuple(labels.shape)}")
            if labels.dtype.is_floating_point or labels.dtype == torch.bool:
                raise DataError(f"TransFusionHead.loss: sample {i}: gt_labels_3d must be integer, got {labels.dtype}")
            if (labels >= self.num_classes).any():
                raise DataError(f"TransFusionHead.loss: sample {i}: label {int(labels.max())} is not an index into "
                                f"the {self.num_classes} classes {list(self.classes)}")
            keep = labels >= 0  # negative labels: ignored boxes
            boxes, labels = boxes[keep, :self.box_dim].to(dtype), labels[keep].long()
            if not torch.isfinite(boxes[:, :7]).all():
                raise DataError(f"TransFusionHead.loss: sample {i}: gt_bboxes_3d has non-finite position, size or "
                                "yaw (only velocity may be NaN)")
            if (boxes[:, 3:6] <= 0).any():
                raise DataError(f"TransFusionHead.loss: sample {i}: gt_bboxes_3d has a box with a non-positive size "
                                f"{boxes[(boxes[:, 3:6] <= 0).any(1)][0, 3:6].tolist()}")
            out.append((boxes, labels))
        return out

    def dense_heatmap_target(self, boxes: Tensor, labels: Tensor) -> Tensor:
        """(C, Y, X) CenterPoint Gaussian targets of one sample's (M, >=7) boxes and (M,) labels."""
        heatmap = boxes.new_zeros(self.num_classes, self.grid_y, self.grid_x)
        if boxes.shape[0] == 0:
            return heatmap
        sx, sy = self.bbox_coder.sx, self.bbox_coder.sy
        width, length = boxes[:, 3] / sx, boxes[:, 4] / sy
        radius = gaussian_radius(length, width, self.train_cfg["gaussian_overlap"])
        radius = radius.floor().long().clamp(min=int(self.train_cfg["min_radius"]))
        centers = torch.stack([(boxes[:, 0] - self.bbox_coder.x_min) / sx,
                               (boxes[:, 1] - self.bbox_coder.y_min) / sy], dim=1).floor().long()
        return draw_gaussians(heatmap, centers, radius, labels)

    @torch.no_grad()
    def assign(self, pred_boxes: Tensor, cls_logits: Tensor, gt_boxes: Tensor, gt_labels: Tensor
               ) -> tuple[Tensor, Tensor]:
        """Hungarian assignment of one sample's proposals to its ground truth (``HungarianAssigner3D``).

        Args:
            pred_boxes: (P, box_dim) decoded proposal boxes; cls_logits: (P, C) class logits;
            gt_boxes: (M, box_dim) and gt_labels: (M,) the sample's ground truth.
        Returns:
            ``assigned`` (P,) long: index of the matched ground truth or -1 (background), and ``ious``
            (P,) the IoU of each matched pair (0 for background).
        """
        p, m = pred_boxes.shape[0], gt_boxes.shape[0]
        assigned = torch.full((p,), -1, dtype=torch.long, device=pred_boxes.device)
        ious = pred_boxes.new_zeros(p)
        if m == 0 or p == 0:
            return assigned, ious
        cfg = self.train_cfg["assigner"]
        pcr = self.point_cloud_range
        start = pred_boxes.new_tensor(pcr[:2])
        extent = pred_boxes.new_tensor([pcr[3] - pcr[0], pcr[4] - pcr[1]])
        reg_cost = torch.cdist((pred_boxes[:, :2] - start) / extent, (gt_boxes[:, :2] - start) / extent, p=1)
        iou_fn = box_iou_3d if cfg["iou"] == "3d" else box_iou_rotated_bev
        iou = iou_fn(pred_boxes[:, :7].float(), gt_boxes[:, :7].float()).to(pred_boxes.dtype)
        cost = (cfg["cls_cost"] * focal_match_cost(cls_logits, gt_labels, cfg["alpha"], cfg["gamma"])
                + cfg["reg_cost"] * reg_cost - cfg["iou_cost"] * iou)
        if not torch.isfinite(cost).all():
            raise NonFiniteLossError("TransFusionHead.assign: the matching cost has non-finite entries (the "
                                     "predicted boxes or class logits are NaN or infinite)")
        rows, cols = linear_sum_assignment(cost.detach().double().cpu().numpy())
        rows = torch.from_numpy(rows).to(pred_boxes.device)
        cols = torch.from_numpy(cols).to(pred_boxes.device)
        assigned[rows] = cols
        ious[rows] = iou[rows, cols]
        return assigned, ious

    @torch.no_grad()
    def get_targets(self, preds: Mapping, gt_bboxes_3d: Sequence[Tensor], gt_labels_3d: Sequence[Tensor]) -> dict:
        """Training targets of every layer and sample.

        Returns:
            dict with ``heatmap`` (B, C, Y, X), and per layer (lists of length ``num_decoder_layers``):
            ``labels`` (B, P) class or ``num_classes`` (background), ``bbox_targets`` (B, P, code_size),
            ``bbox_weights`` (B, P, code_size) (1 on matched proposals, 0 on NaN velocity), ``ious`` (B, P),
            ``num_pos`` (int).
        """
        dense = preds["dense_heatmap"]
        b, device = dense.shape[0], dense.device
        gts = self._check_gt(gt_bboxes_3d, gt_labels_3d, b, device, dense.dtype)
        heatmap = torch.stack([self.dense_heatmap_target(bx, lb) for bx, lb in gts]).to(dense.dtype)
        out = {"heatmap": heatmap, "labels": [], "bbox_targets": [], "bbox_weights": [], "ious": [], "num_pos": []}
        code = self.bbox_coder.code_size
        for layer in preds["layers"]:
            boxes = self.decode_layer({k: v.detach() for k, v in layer.items()})  # (B, P, box_dim)
            logits = layer["heatmap"].detach().transpose(1, 2)  # (B, P, C)
            p = boxes.shape[1]
            labels = torch.full((b, p), self.num_classes, dtype=torch.long, device=device)
            targets = boxes.new_zeros(b, p, code)
            weights = boxes.new_zeros(b, p, code)
            ious = boxes.new_zeros(b, p)
            for i, (gt_boxes, gt_labels) in enumerate(gts):
                assigned, ious[i] = self.assign(boxes[i], logits[i], gt_boxes, gt_labels)
                pos = assigned >= 0
                matched = gt_boxes[assigned[pos]]
                enc = self.bbox_coder.encode(matched)
                valid = torch.isfinite(enc)  # only velocity can be NaN (checked)
                targets[i, pos] = torch.where(valid, enc, torch.zeros_like(enc))
                weights[i, pos] = valid.to(weights.dtype)
                labels[i, pos] = gt_labels[assigned[pos]]
            out["labels"].append(labels)
            out["bbox_targets"].append(targets)
            out["bbox_weights"].append(weights)
            out["ious"].append(ious)
            out["num_pos"].append(int((labels < self.num_classes).sum()))
        return out

    # ------------------------------------------------------------------ loss / predict

    def loss(self, preds: Mapping, gt_bboxes_3d: Sequence[Tensor], gt_labels_3d: Sequence[Tensor]
             ) -> dict[str, Tensor]:
        """Training losses.

        Args:
            preds: :meth:`forward`'s output.
            gt_bboxes_3d: B tensors (M_b, 9) (or (M_b, 7) without velocity) lidar-frame boxes ``(x, y, z, dx, dy,
                dz, yaw, vx, vy)``, geometric centre; NaN velocity gets no velocity loss.
            gt_labels_3d: B long tensors (M_b,) indexing ``classes``; negative labels are ignored.
        Returns:
            ``loss_heatmap`` and, for the last decoder layer, ``loss_cls`` and ``loss_bbox``; earlier layers
            add ``loss_cls_layer{i}`` and ``loss_bbox_layer{i}``.
        """
        t = self.get_targets(preds, gt_bboxes_3d, gt_labels_3d)
        dense = preds["dense_heatmap"]
        cfg = self.loss_cfg["loss_heatmap"]
        prob = dense.sigmoid().clamp(1e-4, 1 - 1e-4)  # BEVFusion's clip_sigmoid
        num_peaks = max(float(t["heatmap"].eq(1).sum()), 1.0)
        losses = {"loss_heatmap": cfg["loss_weight"] * gaussian_focal_loss(
            prob, t["heatmap"], cfg["alpha"], cfg["gamma"]).sum() / num_peaks}
        cls_cfg, box_w = self.loss_cfg["loss_cls"], self.loss_cfg["loss_bbox"]["loss_weight"]
        last = len(preds["layers"]) - 1
        for i, layer in enumerate(preds["layers"]):
            avg = max(t["num_pos"][i], 1)
            logits = layer["heatmap"].transpose(1, 2)  # (B, P, C)
            onehot = F.one_hot(t["labels"][i], self.num_classes + 1)[..., :self.num_classes].to(logits.dtype)
            loss_cls = sigmoid_focal_loss(logits, onehot, cls_cfg["alpha"], cls_cfg["gamma"]).sum() / avg
            pred = torch.cat([layer[k] for k in self.box_heads], dim=1).transpose(1, 2)  # (B, P, code_size)
            weights = t["bbox_weights"][i] * self.code_weights.to(pred.dtype)
            loss_bbox = ((pred - t["bbox_targets"][i]).abs() * weights).sum() / avg
            suffix = "" if i == last else f"_layer{i}"
            losses[f"loss_cls{suffix}"] = cls_cfg["loss_weight"] * loss_cls
            losses[f"loss_bbox{suffix}"] = box_w * loss_bbox
        return losses

    @torch.no_grad()
    def predict(self, preds: Mapping) -> list[dict[str, Tensor]]:
        """Detections of the last decoder layer.

        Args:
            preds: :meth:`forward`'s output.
        Returns:
            One dict per sample: ``boxes_3d`` (K, box_dim) lidar-frame boxes (geometric centre), ``scores_3d``
            (K,) ``sigmoid(class logit) x heatmap score`` of the query's class, ``labels_3d`` (K,) long indices
            into ``classes``; ordered by query (heatmap rank), or by descending score after NMS; filtered by
            ``test_cfg``.
        """
        layer = preds["layers"][-1]
        one_hot = F.one_hot(preds["query_labels"], self.num_classes).permute(0, 2, 1).to(layer["heatmap"].dtype)
        score = layer["heatmap"].sigmoid() * preds["query_heatmap_score"] * one_hot  # (B, C, P)
        scores, labels = score.max(dim=1)
        boxes = self.decode_layer(layer)
        keep = valid_box_mask(boxes)
        thr = self.test_cfg["score_threshold"]
        if thr is not None:
            keep &= scores > thr
        pcr = self.test_cfg["post_center_range"]
        if pcr is not None:
            lo, hi = boxes.new_tensor(pcr[:3]), boxes.new_tensor(pcr[3:])
            keep &= ((boxes[..., :3] >= lo) & (boxes[..., :3] <= hi)).all(-1)
        out = []
        for i in range(boxes.shape[0]):
            b, s, lb = boxes[i, keep[i]], scores[i, keep[i]], labels[i, keep[i]]
            if self.test_cfg["nms"] is not None:
                idx = self._nms(b, s, lb)
                b, s, lb = b[idx], s[idx], lb[idx]
            out.append({"boxes_3d": b, "scores_3d": s, "labels_3d": lb})
        return out

    def _nms(self, boxes: Tensor, scores: Tensor, labels: Tensor) -> Tensor:
        """Kept indices (descending score) of the per-class NMS of ``test_cfg['nms']``."""

        cfg = self.test_cfg["nms"]
        max_out = cfg.get("max_out")
        if cfg["type"] == "rotated":
            return batched_nms_rotated_bev(boxes, scores, labels, float(cfg["iou_threshold"]), max_out)
        kept = []
        for c in labels.unique():
            members = torch.nonzero(labels == c).flatten()
            kept.append(members[circle_nms(boxes[members], scores[members], float(cfg["dist_threshold"]))])
        idx = torch.cat(kept) if kept else labels.new_zeros(0)
        idx = idx[scores[idx].argsort(descending=True, stable=True)]
        return idx if max_out is None else idx[:max_out]
