"""CenterPoint's detection head (``CenterHead``): class-grouped centre heatmaps plus per-cell box regression.

The semantics are mmdetection3d's ``CenterHead`` / ``SeparateHead`` / ``CenterPointBBoxCoder`` (Yin et al.,
"Center-based 3D Object Detection and Tracking", CVPR 2021), written with vectorised targets:

- The BEV map ``(B, C, Y, X)`` (rows along lidar y, columns along lidar x, cell (j, i) covering
  ``x in [x_min + i*s, x_min + (i+1)*s)`` with ``s = voxel_size[0] * out_size_factor``) goes through a shared
  3x3 conv, then one ``SeparateHead`` per task: a heatmap with one channel per class of the task and the
  common regression heads ``reg`` (2: sub-cell offset of the centre), ``height`` (1: centre z), ``dim``
  (3: log of dx, dy, dz), ``rot`` (2: sin, cos of yaw) and optionally ``vel`` (2: vx, vy).
- Targets (:meth:`CenterHead.get_targets`): a box's centre in cell units ``c = (x - x_min) / voxel / osf``;
  its cell ``floor(c)`` (boxes whose centre falls outside the map are skipped) gets the regression target
  ``(c - floor(c), z, log dx, log dy, log dz, sin yaw, cos yaw[, vx, vy])``; its class channel gets a
  Gaussian of radius ``max(min_radius, int(gaussian_radius(dy cells, dx cells, gaussian_overlap)))``
  (mmdet3d's rule, :mod:`nsmae.models.heads.gaussian`). At most ``max_objs`` boxes per task and sample
  (the first ones, grouped by class as mmdet3d orders them).
- Loss (:meth:`CenterHead.loss`): CenterNet's Gaussian focal loss (alpha 2, gamma 4) on the clipped sigmoid
  heatmap, summed and divided by max(number of cells where the target is 1, 1); L1 on the regressions
  gathered at the target cells, weighted by ``code_weights``, divided by (number of objects + 1e-4).
  Unknown (NaN) velocity targets get no loss (they are masked, not replaced by zero).
- Decoding (:meth:`CenterHead.predict`): sigmoid heatmap (optionally 3x3 max-pool peak extraction), top
  ``max_per_img`` over (class, cell) per task, regressions gathered there, ``exp`` of the sizes,
  ``atan2(sin, cos)``, centres to metres; boxes outside ``post_center_limit_range`` or not above
  ``score_threshold`` dropped; the best ``pre_max_size`` go through rotated BEV NMS (``nms_type='rotate'``,
  IoU > ``nms_thr``) or circle NMS (``'circle'``: centre distance^2 <= ``min_radius[task]``, CenterPoint's
  rule), class-agnostic within a task as in mmdet3d; at most ``post_max_size`` survive per task.

Deliberate differences from mmdet3d: boxes are our geometric-centre boxes (no bottom-centre shift);
the target cell is ``floor`` of the centre (mmdet3d truncates towards zero, which would keep a box up to a
cell outside the lower map edges with a negative offset); losses are keyed ``loss_heatmap_task{k}`` /
``loss_bbox_task{k}``; the merged detections are sorted by score. Sub-module names follow mmdet3d
(``shared_conv.conv``, ``shared_conv.bn``, ``task_heads.{k}.{head}.{i}.conv/.bn``, last layer
``task_heads.{k}.{head}.{n}``), so mmdet3d CenterPoint head weights load after stripping the
checkpoint's prefix (e.g. ``pts_bbox_head.``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.heads.gaussian import draw_gaussians, gaussian_focal_loss, gaussian_radius
from nsmae.models.heads.utils import merge_cfg
from nsmae.models.layers import BN2D_MMDET3D, BN2D_TORCH, RELU_INPLACE, ConvModule
from nsmae.ops.nms import circle_nms, nms_rotated_bev
from nsmae.registry import MODELS
from nsmae.structures import Geometry, require_classes, valid_box_mask, wrap_angle
from nsmae.typing import Tensor

__all__ = ["CenterHead", "SeparateHead", "gaussian_focal_loss"]

#: The regression heads in the order of the box code, with their channel counts.
_REG_HEADS = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}

_TRAIN_DEFAULTS = dict(gaussian_overlap=0.1, min_radius=2, max_objs=500, code_weights=None)
_TEST_DEFAULTS = dict(
    post_center_limit_range="geometry", max_per_img=500, max_pool_nms=False,
    score_threshold=0.1, pre_max_size=1000, post_max_size=83, nms_type="rotate", nms_thr=0.2,
    min_radius=(4, 12, 10, 1, 0.85, 0.175),
)
#: mmdet3d's clip_sigmoid bounds and GaussianFocalLoss epsilon.
_CLIP = 1e-4


def _gather_cells(maps: Tensor, cell: Tensor) -> Tensor:
    """(B, c, Y, X) maps at (B, K) flat cell indices -> (B, K, c)."""
    m = maps.flatten(2)  # (B, c, Y*X)
    return m.gather(2, cell[:, None, :].expand(-1, m.shape[1], -1)).transpose(1, 2)


class SeparateHead(nn.Module):
    """One small conv branch per output of a task (mmdet3d's ``SeparateHead``).

    Args:
        in_channels: input channels (the shared conv's output).
        heads: ``{name: (out_channels, num_conv)}``; each branch is ``num_conv - 1`` conv-BN-ReLU layers of
            ``head_conv`` channels and a final conv with bias to ``out_channels``.
        head_conv: hidden channels of the branches.
        final_kernel: kernel size of every conv of the branches.
        init_bias: initial bias of the ``heatmap`` branch's last conv (-2.19: a prior probability of 0.1).
        norm_cfg: norm of the hidden layers (:func:`nsmae.models.layers.build_norm`; mmdet3d's BN, eps 1e-3,
            momentum 0.01, by default; None: no norm, the convs get a bias).
        shared: one stack of hidden layers (``trunk``, ``num_conv - 1`` conv-BN-ReLU, the same for every head)
            shared by all the outputs, each with its own final conv (``{name}.0``), instead of a branch per
            output. With 7 outputs this is 7x fewer hidden-layer FLOPs at the same ``head_conv``: the separate
            branches were a quarter of a tiny CPU training step (docs/benchmarks.md, "Training step cost").
    """

    def __init__(self, in_channels: int, heads: Mapping[str, tuple[int, int]], head_conv: int = 64,
                 final_kernel: int = 3, init_bias: float = -2.19, norm_cfg: Mapping | None = BN2D_MMDET3D,
                 shared: bool = False):
        super().__init__()
        self.heads = dict(heads)
        self.shared = bool(shared)
        trunk_in = in_channels
        if self.shared:
            depths = {num_conv for _, num_conv in self.heads.values()}
            if len(depths) != 1:
                raise ConfigError(f"CenterHead(shared_branches=True): every output needs the same num_conv (one "
                                  f"shared trunk), got {{name: (channels, num_conv)}} = {self.heads}")
            layers = []
            for _ in range(depths.pop() - 1):
                layers.append(ConvModule(trunk_in, head_conv, final_kernel, padding=final_kernel // 2,
                                         norm_cfg=norm_cfg, act_cfg=RELU_INPLACE, where="CenterHead.trunk"))
                trunk_in = head_conv
            self.trunk = nn.Sequential(*layers)
        for name, (out_channels, num_conv) in self.heads.items():
            layers: list[nn.Module] = []
            c_in = trunk_in
            for _ in range(0 if self.shared else num_conv - 1):
                layers.append(ConvModule(c_in, head_conv, final_kernel, padding=final_kernel // 2, norm_cfg=norm_cfg,
                                         act_cfg=RELU_INPLACE, where=f"CenterHead.{name}"))
                c_in = head_conv
            last = nn.Conv2d(c_in, out_channels, final_kernel, padding=final_kernel // 2, bias=True)
            if name == "heatmap":
                nn.init.constant_(last.bias, init_bias)
            else:
                nn.init.kaiming_normal_(last.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(last.bias)
            layers.append(last)
            self.add_module(name, nn.Sequential(*layers))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """(B, C, Y, X) -> ``{name: (B, out_channels, Y, X)}``."""
        if not self.shared:
            return {name: getattr(self, name)(x) for name in self.heads}
        # The final convs all read the trunk's output: one conv with their weights stacked along the output
        # channels is the same sum, in one kernel call instead of one per output (a 2-channel conv's backward
        # costs as much as a 32-channel one's on the CPU).
        x = self.trunk(x)
        last = [getattr(self, name)[-1] for name in self.heads]
        y = F.conv2d(x, torch.cat([m.weight for m in last]), torch.cat([m.bias for m in last]),
                     padding=last[0].padding)
        return dict(zip(self.heads, y.split([m.out_channels for m in last], dim=1)))


def _loss_cfg(cfg: Mapping | None, kind: str, defaults: Mapping[str, float]) -> dict:
    """Check an mmdet-style loss dict (``type`` must be ``kind``) and return its numeric settings."""
    out = dict(defaults)
    if cfg is None:
        return out
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"CenterHead: loss config must be a dict, got {cfg!r}")
    allowed = {"type", "reduction", *defaults}
    unknown = set(cfg) - allowed
    if unknown:
        raise ConfigError(f"CenterHead: {kind} accepts keys {sorted(allowed)}, got also {sorted(unknown)}")
    if cfg.get("type", kind) != kind:
        raise ConfigError(f"CenterHead: only type={kind!r} is implemented for this loss, got {cfg['type']!r}")
    if cfg.get("reduction", "mean") not in ("mean", "none"):
        raise ConfigError(f"CenterHead: {kind} normalises as mmdet3d's 'mean' reduction, got {cfg['reduction']!r}")
    out.update({k: float(cfg[k]) for k in defaults if k in cfg})
    return out


@MODELS.register_module()
class CenterHead(nn.Module):
    """CenterPoint's centre-heatmap detection head over a BEV map.

    Args:
        in_channels: channels of the input BEV map (an int, or a one-element list as mmdet3d configs write it).
        tasks: ``[dict(class_names=[...]), ...]``: the class groups, one heatmap per group; every name must be
            in ``classes`` and in at most one task.
        classes: the detector's class list (handed down from the config's ``class_names``); labels index it.
        common_heads: ``{name: (channels, num_conv)}`` of the regression branches, from ``reg`` (2),
            ``height`` (1), ``dim`` (3), ``rot`` (2) (all four required) and ``vel`` (2, optional: without it
            boxes have 7 columns and velocity is not regressed).
        share_conv_channel: output channels of the shared 3x3 conv.
        head_conv: hidden channels of the branches.
        num_heatmap_convs: conv layers of the heatmap branch.
        final_kernel: kernel size of the branch convs (3 in CenterPoint's configs).
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector); the map cell
            is ``voxel_size[:2] * out_size_factor``.
        out_size_factor: the input map's stride in voxels (it must divide the voxel grid).
        train_cfg: ``gaussian_overlap`` (0.1), ``min_radius`` (2, cells), ``max_objs`` (500 per task and sample),
            ``code_weights`` (L1 weights of the 10 (or 8 without ``vel``) code entries; default 1 and 0.2 for
            the velocity).
        test_cfg: ``post_center_limit_range`` (6 numbers, None for no limit, or ``"geometry"``: the BEV range
            grown by 8 m, z in [-10, 10] m, :meth:`~nsmae.structures.Geometry.limit_range`), ``max_per_img``
            (top-k per task, 500),
            ``max_pool_nms`` (False), ``score_threshold`` (0.1), ``pre_max_size`` (1000), ``post_max_size`` (83
            per task), ``nms_type`` ('rotate' or 'circle'), ``nms_thr`` (BEV IoU, a float or one per task,
            0.2), ``min_radius`` (circle NMS, squared metres, one per task).
        loss_cls: ``dict(type='GaussianFocalLoss', loss_weight=1.0[, alpha=2, gamma=4])``.
        loss_bbox: ``dict(type='L1Loss', loss_weight=0.25)``.
        loss_dir: ``dict(type='CrossEntropyLoss', loss_weight=0.2)`` of the direction classifier (SECOND's 0.2).
        dir_offset: with a ``dir`` head (``common_heads.dir=(2, num_conv)``): the heading is split into an
            axis, regressed by ``rot`` as ``(sin 2 yaw, cos 2 yaw)`` (the same for a box and its reverse, so
            L1 never averages two opposite headings), and a half-turn, classified by ``dir``: class 1 where
            ``yaw - dir_offset`` wraps outside ``[-pi/2, pi/2)``. SECOND's ``dir_offset`` (pi/4) puts that
            boundary off the road axes, where headings are rare. Without ``dir``: ``rot`` is ``(sin, cos)``.
        norm_cfg: norm of the shared and hidden convs (:func:`nsmae.models.layers.build_norm`; mmdet3d's head
            default BatchNorm2d, eps 1e-5, momentum 0.1; None: no norm).
        init_bias: initial heatmap logit (-2.19).
        shared_branches: per task, one hidden stack shared by the heatmap and every regression output, each
            output with its own final conv (:class:`SeparateHead` ``shared``), instead of CenterPoint's separate
            branch per output (the default, mmdet3d's layout and weight names).
    """

    def __init__(self, in_channels: int | Sequence[int], tasks: Sequence[Mapping],
                 classes: Sequence[str] | None = None,
                 common_heads: Mapping[str, Sequence[int]] | None = None, share_conv_channel: int = 64,
                 head_conv: int = 64, num_heatmap_convs: int = 2, final_kernel: int = 3,
                 geometry: Geometry | Mapping | None = None, out_size_factor: int = 8,
                 train_cfg: Mapping | None = None, test_cfg: Mapping | None = None,
                 loss_cls: Mapping | None = None, loss_bbox: Mapping | None = None,
                 norm_cfg: Mapping | None = BN2D_TORCH, init_bias: float = -2.19,
                 loss_dir: Mapping | None = None, dir_offset: float = math.pi / 4, shared_branches: bool = False):
        super().__init__()
        if isinstance(in_channels, Sequence):
            if len(in_channels) != 1:
                raise ConfigError(f"CenterHead: in_channels must be an int (one BEV map), got {in_channels!r}")
            in_channels = in_channels[0]
        self.classes = require_classes(classes, "CenterHead")
        self._init_tasks(tasks)
        heads = dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2), vel=(2, 2)) if common_heads is None else \
            dict(common_heads)
        self._check_heads(heads)
        self.with_velocity = "vel" in heads
        self.with_dir = "dir" in heads
        self.dir_offset = float(dir_offset)
        self.code_size = 10 if self.with_velocity else 8
        self.box_dim = 9 if self.with_velocity else 7
        self._reg_names = [n for n in _REG_HEADS if n in heads]

        if not isinstance(out_size_factor, int) or out_size_factor < 1:
            raise ConfigError(f"CenterHead: out_size_factor must be a positive int, got {out_size_factor!r}")
        self.geometry = Geometry.build(geometry, "CenterHead")
        self.point_cloud_range = list(self.geometry.point_cloud_range)
        self.voxel_size = list(self.geometry.voxel_size)
        self.out_size_factor = out_size_factor
        #: (Y, X) cells of the map the head expects (mmdet3d: grid_size[:2] // out_size_factor).
        self.feature_size = self.geometry.bev_shape(out_size_factor)

        self.train_cfg = merge_cfg(_TRAIN_DEFAULTS, train_cfg, "train_cfg", "CenterHead")
        if self.train_cfg["code_weights"] is None:
            self.train_cfg["code_weights"] = [1.0] * 8 + ([0.2, 0.2] if self.with_velocity else [])
        if len(self.train_cfg["code_weights"]) != self.code_size:
            raise ConfigError(f"CenterHead: train_cfg.code_weights needs {self.code_size} values (offset 2, z, log "
                              f"size 3, sin/cos{', velocity 2' if self.with_velocity else ''}), got "
                              f"{list(self.train_cfg['code_weights'])}")
        if int(self.train_cfg["max_objs"]) < 1:
            raise ConfigError(f"CenterHead: train_cfg.max_objs must be >= 1, got {self.train_cfg['max_objs']!r}")
        self.register_buffer("code_weights", torch.tensor(self.train_cfg["code_weights"], dtype=torch.float32),
                             persistent=False)
        self.test_cfg = merge_cfg(_TEST_DEFAULTS, test_cfg, "test_cfg", "CenterHead")
        if self.test_cfg["post_center_limit_range"] == "geometry":
            self.test_cfg["post_center_limit_range"] = self.geometry.limit_range()
        self._check_test_cfg()
        self.loss_cls_cfg = _loss_cfg(loss_cls, "GaussianFocalLoss", dict(loss_weight=1.0, alpha=2.0, gamma=4.0))
        self.loss_bbox_cfg = _loss_cfg(loss_bbox, "L1Loss", dict(loss_weight=0.25))
        self.loss_dir_cfg = _loss_cfg(loss_dir, "CrossEntropyLoss", dict(loss_weight=0.2))

        self.shared_conv = ConvModule(in_channels, share_conv_channel, 3, padding=1, norm_cfg=norm_cfg,
                                      act_cfg=RELU_INPLACE, where="CenterHead.shared_conv")
        self.shared_branches = bool(shared_branches)
        self.task_heads = nn.ModuleList()
        for names in self.task_class_names:
            task_heads = {k: tuple(v) for k, v in heads.items()}
            task_heads["heatmap"] = (len(names), num_heatmap_convs)
            self.task_heads.append(SeparateHead(share_conv_channel, task_heads, head_conv, final_kernel, init_bias,
                                                norm_cfg, shared=shared_branches))

    # ------------------------------------------------------------------ config checks
    def _init_tasks(self, tasks: Sequence[Mapping]) -> None:
        if not isinstance(tasks, Sequence) or len(tasks) == 0:
            raise ConfigError(f"CenterHead: tasks must be a non-empty list of dict(class_names=[...]), got {tasks!r}")
        self.task_class_names: list[list[str]] = []
        lut_task = torch.full((len(self.classes),), -1, dtype=torch.long)
        lut_cls = torch.full((len(self.classes),), -1, dtype=torch.long)
        task_label_ids = []
        for t, task in enumerate(tasks):
            names = task.get("class_names") if isinstance(task, Mapping) else None
            if not names or isinstance(names, str):
                raise ConfigError(f"CenterHead: tasks[{t}] must be dict(class_names=[names...]), got {task!r}")
            ids = []
            for c, name in enumerate(names):
                if name not in self.classes:
                    raise ConfigError(f"CenterHead: tasks[{t}] class {name!r} is not in classes {list(self.classes)}")
                k = self.classes.index(name)
                if lut_task[k] >= 0:
                    raise ConfigError(f"CenterHead: class {name!r} is in tasks[{int(lut_task[k])}] and tasks[{t}]")
                lut_task[k], lut_cls[k] = t, c
                ids.append(k)
            self.task_class_names.append(list(names))
            task_label_ids.append(torch.tensor(ids, dtype=torch.long))
        self.num_classes = [len(n) for n in self.task_class_names]
        # label -> (task, channel) for targets; (task, channel) -> label for decoding
        self.register_buffer("_label_task", lut_task, persistent=False)
        self.register_buffer("_label_channel", lut_cls, persistent=False)
        for t, ids in enumerate(task_label_ids):
            self.register_buffer(f"_task_labels{t}", ids, persistent=False)

    @staticmethod
    def _check_heads(heads: dict) -> None:
        channels = {**_REG_HEADS, "dir": 2}
        unknown = set(heads) - set(channels)
        missing = {"reg", "height", "dim", "rot"} - set(heads)
        if unknown or missing:
            raise ConfigError(f"CenterHead: common_heads needs reg, height, dim, rot (and optionally vel, dir), "
                              f"got {sorted(heads)}")
        for name, spec in heads.items():
            if len(spec) != 2 or int(spec[0]) != channels[name] or int(spec[1]) < 1:
                raise ConfigError(f"CenterHead: common_heads.{name} must be ({channels[name]}, num_conv >= 1), "
                                  f"got {spec!r}")

    def _check_test_cfg(self) -> None:
        cfg, n = self.test_cfg, len(self.task_class_names)
        if cfg["nms_type"] not in ("rotate", "circle"):
            raise ConfigError(f"CenterHead: test_cfg.nms_type must be 'rotate' or 'circle', got {cfg['nms_type']!r}")
        thr = cfg["nms_thr"]
        cfg["nms_thr"] = [float(thr)] * n if isinstance(thr, (int, float)) else [float(v) for v in thr]
        if len(cfg["nms_thr"]) != n:
            raise ConfigError(f"CenterHead: test_cfg.nms_thr needs one value or {n} (one per task), got {thr!r}")
        if cfg["nms_type"] == "circle" and len(cfg["min_radius"]) != n:
            raise ConfigError(f"CenterHead: test_cfg.min_radius needs {n} values (one per task) for circle NMS, got "
                              f"{list(cfg['min_radius'])}")
        rng = cfg["post_center_limit_range"]
        if rng is not None and len(rng) not in (0, 6):
            raise ConfigError(f"CenterHead: test_cfg.post_center_limit_range needs 6 numbers or None, got {rng!r}")
        for key in ("max_per_img", "pre_max_size", "post_max_size"):
            if not isinstance(cfg[key], int) or cfg[key] < 1:
                raise ConfigError(f"CenterHead: test_cfg.{key} must be an int >= 1, got {cfg[key]!r}")

    # ------------------------------------------------------------------ forward
    def forward(self, feats: Tensor | Sequence[Tensor]) -> list[dict[str, Tensor]]:
        """Run the head.

        Args:
            feats: the (B, C, Y, X) BEV map (rows along lidar y, columns along x), or a one-element list of it.
        Returns:
            one dict per task: ``heatmap`` (B, num_classes[t], Y, X) logits, ``reg`` (B, 2, Y, X), ``height``
            (B, 1, Y, X), ``dim`` (B, 3, Y, X) log sizes, ``rot`` (B, 2, Y, X) (sin, cos), ``vel`` (B, 2, Y, X).
        """
        if not isinstance(feats, Tensor):
            if len(feats) != 1:
                raise ValueError(f"CenterHead: expected one BEV map, got {len(feats)} maps")
            feats = feats[0]
        if feats.dim() != 4:
            raise ValueError(f"CenterHead: expected a (B, C, Y, X) BEV map, got shape {tuple(feats.shape)}")
        x = self.shared_conv(feats)
        return [head(x) for head in self.task_heads]

    def _check_preds(self, preds: Sequence[Mapping[str, Tensor]], who: str) -> tuple[int, int, int]:
        if len(preds) != len(self.task_heads):
            raise ValueError(f"CenterHead.{who}: expected {len(self.task_heads)} task outputs, got {len(preds)}")
        hm = preds[0]["heatmap"]
        y, x = hm.shape[-2:]
        if (y, x) != self.feature_size:
            raise DataError(
                f"CenterHead.{who}: the BEV map is {y} x {x} (Y x X) cells but point_cloud_range "
                f"{self.point_cloud_range}, voxel_size {self.voxel_size} and out_size_factor {self.out_size_factor} "
                f"give {self.feature_size[0]} x {self.feature_size[1]}")
        return hm.shape[0], y, x

    # ------------------------------------------------------------------ targets
    def get_targets(self, gt_bboxes_3d: Sequence[Tensor], gt_labels_3d: Sequence[Tensor],
                    device: torch.device | str | None = None) -> list[dict[str, Tensor]]:
        """Training targets per task, vectorised over boxes.

        Args:
            gt_bboxes_3d: B float tensors (M_b, 9) ``(x, y, z, dx, dy, dz, yaw, vx, vy)`` (or (M_b, >=7) without
                a ``vel`` head), lidar frame, geometric centre; velocity may be NaN (unknown).
            gt_labels_3d: B long tensors (M_b,) indexing ``classes``; labels < 0 and classes in no task are ignored.
            device: where the targets go (default: that of the first boxes).
        Returns:
            one dict per task: ``heatmap`` (B, num_classes[t], Y, X) Gaussian targets (1 at object cells),
            ``anno_box`` (B, max_objs, code_size) ``(dx_cell, dy_cell, z, log dx, log dy, log dz, sin, cos[, vx,
            vy])``, ``ind`` (B, max_objs) flat cell index ``row * X + col``, ``mask`` (B, max_objs) bool (slot holds
            an object on the map).
        """
        if len(gt_bboxes_3d) != len(gt_labels_3d):
            raise ValueError(f"CenterHead: {len(gt_bboxes_3d)} box tensors but {len(gt_labels_3d)} label tensors")
        if device is None:
            device = gt_bboxes_3d[0].device if len(gt_bboxes_3d) else self.code_weights.device
        b_n = len(gt_bboxes_3d)
        ny, nx = self.feature_size
        max_objs = int(self.train_cfg["max_objs"])
        out = [dict(heatmap=torch.zeros(b_n, c, ny, nx, device=device),
                    anno_box=torch.zeros(b_n, max_objs, self.code_size, device=device),
                    ind=torch.zeros(b_n, max_objs, dtype=torch.long, device=device),
                    mask=torch.zeros(b_n, max_objs, dtype=torch.bool, device=device),
                    dir=torch.zeros(b_n, max_objs, dtype=torch.long, device=device)) for c in self.num_classes]
        x_min, y_min = self.point_cloud_range[:2]
        cell_x = self.voxel_size[0] * self.out_size_factor
        cell_y = self.voxel_size[1] * self.out_size_factor
        lut_task = self._label_task.to(device)
        lut_ch = self._label_channel.to(device)
        for b, (boxes, labels) in enumerate(zip(gt_bboxes_3d, gt_labels_3d)):
            boxes, labels = self._check_gt(b, boxes, labels)
            boxes, labels = boxes.to(device=device, dtype=torch.float32), labels.to(device)
            keep = labels >= 0
            task = torch.where(keep, lut_task[labels.clamp(min=0)], torch.full_like(labels, -1))
            channel = lut_ch[labels.clamp(min=0)]
            for t, target in enumerate(out):
                sel = (task == t).nonzero().squeeze(1)
                # mmdet3d concatenates a task's boxes class by class before capping at max_objs
                sel = sel[torch.argsort(channel[sel], stable=True)][:max_objs]
                n = sel.numel()
                if n == 0:
                    continue
                box, ch = boxes[sel], channel[sel]
                dx_cells = box[:, 3] / self.voxel_size[0] / self.out_size_factor
                dy_cells = box[:, 4] / self.voxel_size[1] / self.out_size_factor
                radius = gaussian_radius(dy_cells, dx_cells, float(self.train_cfg["gaussian_overlap"]))
                radius = torch.clamp(radius.floor().long(), min=int(self.train_cfg["min_radius"]))
                centre = torch.stack([(box[:, 0] - x_min) / cell_x, (box[:, 1] - y_min) / cell_y], dim=1)
                cell = centre.floor().long()  # (n, 2) (col, row)
                on_map = ((dx_cells > 0) & (dy_cells > 0) & (cell[:, 0] >= 0) & (cell[:, 0] < nx)
                          & (cell[:, 1] >= 0) & (cell[:, 1] < ny))
                draw_gaussians(target["heatmap"][b], cell[on_map], radius[on_map], ch[on_map])
                yaw = box[:, 6:7]
                rot = [torch.sin(2 * yaw), torch.cos(2 * yaw)] if self.with_dir else [torch.sin(yaw), torch.cos(yaw)]
                code = [centre - cell.to(centre.dtype), box[:, 2:3], box[:, 3:6].clamp(min=1e-12).log(), *rot]
                if self.with_velocity:
                    code.append(box[:, 7:9])
                code = torch.cat(code, dim=1)
                target["anno_box"][b, :n] = torch.where(on_map[:, None], code, torch.zeros_like(code))
                target["ind"][b, :n] = torch.where(on_map, cell[:, 1] * nx + cell[:, 0], torch.zeros_like(cell[:, 0]))
                target["mask"][b, :n] = on_map
                target["dir"][b, :n] = self.direction_class(box[:, 6])
        return out

    def direction_class(self, yaw: Tensor) -> Tensor:
        """The half-turn of each heading: 1 where ``yaw - dir_offset`` wraps outside ``[-pi/2, pi/2)``."""
        delta = wrap_angle(yaw - self.dir_offset)
        return ((delta < -math.pi / 2) | (delta >= math.pi / 2)).long()

    def decode_yaw(self, rot: Tensor, dir_logits: Tensor | None) -> Tensor:
        """Yaw in [-pi, pi) from the ``rot`` code ``(..., 2)`` and, with a ``dir`` head, its logits ``(..., 2)``."""
        if dir_logits is None:
            return wrap_angle(torch.atan2(rot[..., 0:1], rot[..., 1:2]))
        axis = torch.atan2(rot[..., 0:1], rot[..., 1:2]) / 2  # the axis, modulo pi
        axis = self.dir_offset + wrap_angle(2 * (axis - self.dir_offset)) / 2  # in [offset - pi/2, offset + pi/2)
        flip = dir_logits.argmax(-1, keepdim=True).to(axis.dtype)
        return wrap_angle(axis + math.pi * flip)

    def _check_gt(self, b: int, boxes: Tensor, labels: Tensor) -> tuple[Tensor, Tensor]:
        need = 9 if self.with_velocity else 7
        if not isinstance(boxes, Tensor) or boxes.dim() != 2 or boxes.shape[1] < need:
            shape = tuple(boxes.shape) if isinstance(boxes, Tensor) else type(boxes).__name__
            raise DataError(f"CenterHead: gt_bboxes_3d[{b}] must be (M, {need}) "
                            f"(x, y, z, dx, dy, dz, yaw{', vx, vy' if need == 9 else ''}), got {shape}")
        if not isinstance(labels, Tensor) or labels.shape != (boxes.shape[0],) or labels.is_floating_point():
            shape = tuple(labels.shape) if isinstance(labels, Tensor) else type(labels).__name__
            raise DataError(f"CenterHead: gt_labels_3d[{b}] must be a long tensor of shape ({boxes.shape[0]},), "
                            f"got {shape}")
        labels = labels.long()
        if labels.numel():
            if int(labels.max()) >= len(self.classes):
                raise DataError(f"CenterHead: gt_labels_3d[{b}] has label {int(labels.max())}, but classes has "
                                f"{len(self.classes)} entries")
            if not bool(torch.isfinite(boxes[:, :7]).all()):
                raise DataError(f"CenterHead: gt_bboxes_3d[{b}] has non-finite values in (x, y, z, dx, dy, dz, yaw) "
                                f"(only the velocity may be NaN)")
        return boxes, labels

    # ------------------------------------------------------------------ loss
    def loss(self, preds: Sequence[Mapping[str, Tensor]], gt_bboxes_3d: Sequence[Tensor],
             gt_labels_3d: Sequence[Tensor]) -> dict[str, Tensor]:
        """Heatmap focal loss and regression L1 loss of every task.

        Args:
            preds: the output of :meth:`forward`.
            gt_bboxes_3d, gt_labels_3d: as for :meth:`get_targets` (one entry per sample).
        Returns:
            ``loss_heatmap_task{t}`` and ``loss_bbox_task{t}`` for every task t (scalars, already weighted).
        """
        b_n, _, _ = self._check_preds(preds, "loss")
        if len(gt_bboxes_3d) != b_n:
            raise ValueError(f"CenterHead.loss: the predictions have batch size {b_n} but there are "
                             f"{len(gt_bboxes_3d)} ground-truth box tensors")
        device = preds[0]["heatmap"].device
        targets = self.get_targets(gt_bboxes_3d, gt_labels_3d, device)
        losses = {}
        for t, (pred, target) in enumerate(zip(preds, targets)):
            hm = pred["heatmap"].float().sigmoid().clamp(_CLIP, 1 - _CLIP)  # mmdet3d's clip_sigmoid
            hm_t = target["heatmap"]
            num_pos = hm_t.eq(1).sum().clamp(min=1)
            focal = gaussian_focal_loss(hm, hm_t, self.loss_cls_cfg["alpha"], self.loss_cls_cfg["gamma"])
            losses[f"loss_heatmap_task{t}"] = self.loss_cls_cfg["loss_weight"] * focal.sum() / num_pos

            code = torch.cat([pred[k].float() for k in self._reg_names], dim=1)  # (B, code, Y, X)
            gathered = _gather_cells(code, target["ind"])  # (B, max_objs, code)
            box_t = target["anno_box"]
            known = ~torch.isnan(box_t)  # unknown velocities get weight 0, and no NaN reaches the graph
            weight = (target["mask"][..., None] & known).float() * self.code_weights.to(device)
            diff = (gathered - torch.where(known, box_t, gathered.detach())).abs()
            num = target["mask"].float().sum()
            losses[f"loss_bbox_task{t}"] = self.loss_bbox_cfg["loss_weight"] * (diff * weight).sum() / (num + 1e-4)
            if self.with_dir:
                logits = _gather_cells(pred["dir"].float(), target["ind"])  # (B, max_objs, 2)
                ce = F.cross_entropy(logits.flatten(0, 1), target["dir"].flatten(), reduction="none")
                ce = (ce * target["mask"].flatten().float()).sum() / (num + 1e-4)
                losses[f"loss_dir_task{t}"] = self.loss_dir_cfg["loss_weight"] * ce
        return losses

    # ------------------------------------------------------------------ decoding
    @torch.no_grad()
    def decode(self, preds: Sequence[Mapping[str, Tensor]]) -> list[list[dict[str, Tensor]]]:
        """Top-k decoding per task, before NMS (``CenterPointBBoxCoder.decode`` plus the filters).

        Args:
            preds: the output of :meth:`forward`.
        Returns:
            ``[task][sample]`` dicts ``boxes_3d`` (K, box_dim), ``scores_3d`` (K,) (descending),
            ``labels_3d`` (K,) channel within the task, after the centre-range, score and finiteness filters.
        """
        b_n, ny, nx = self._check_preds(preds, "predict")
        cfg = self.test_cfg
        x_min, y_min = self.point_cloud_range[:2]
        cell_x = self.voxel_size[0] * self.out_size_factor
        cell_y = self.voxel_size[1] * self.out_size_factor
        rng = cfg["post_center_limit_range"]
        out = []
        for pred in preds:
            heat = pred["heatmap"].float().sigmoid()
            if cfg["max_pool_nms"]:  # keep only 3x3 local maxima (CenterNet's peak extraction)
                heat = heat * (F.max_pool2d(heat, 3, stride=1, padding=1) == heat)
            k = min(int(cfg["max_per_img"]), heat[0].numel())
            scores, idx = heat.flatten(1).topk(k, dim=1)  # (B, K) over (class, cell)
            cls = torch.div(idx, ny * nx, rounding_mode="floor")
            cell = idx % (ny * nx)

            def gather(name: str, pred: Mapping[str, Tensor] = pred, cell: Tensor = cell) -> Tensor:
                return _gather_cells(pred[name].float(), cell)

            reg = gather("reg")
            xs = (cell % nx).float() + reg[..., 0]
            ys = torch.div(cell, nx, rounding_mode="floor").float() + reg[..., 1]
            yaw = self.decode_yaw(gather("rot"), gather("dir") if self.with_dir else None)
            cols = [xs[..., None] * cell_x + x_min, ys[..., None] * cell_y + y_min, gather("height"),
                    gather("dim").exp(), yaw]
            if self.with_velocity:
                cols.append(gather("vel"))
            boxes = torch.cat(cols, dim=2)  # (B, K, box_dim)
            keep = (scores > float(cfg["score_threshold"])) & valid_box_mask(boxes)
            if rng is not None and len(rng) == 6:
                lo = boxes.new_tensor(rng[:3])
                hi = boxes.new_tensor(rng[3:])
                keep &= ((boxes[..., :3] >= lo) & (boxes[..., :3] <= hi)).all(2)
            out.append([dict(boxes_3d=boxes[i][keep[i]], scores_3d=scores[i][keep[i]], labels_3d=cls[i][keep[i]])
                        for i in range(b_n)])
        return out

    @torch.no_grad()
    def predict(self, preds: Sequence[Mapping[str, Tensor]]) -> list[dict[str, Tensor]]:
        """Decode, NMS and merge the tasks.

        Args:
            preds: the output of :meth:`forward`.
        Returns:
            B dicts: ``boxes_3d`` (K, 9) ``(x, y, z, dx, dy, dz, yaw, vx, vy)`` (or (K, 7) without ``vel``) in the
            lidar frame (geometric centre, yaw in [-pi, pi)), ``scores_3d`` (K,) in descending order,
            ``labels_3d`` (K,) long indices into ``classes``; at most ``post_max_size`` boxes per task.
        """
        cfg = self.test_cfg
        decoded = self.decode(preds)
        b_n = len(decoded[0])
        results = []
        for i in range(b_n):
            boxes, scores, labels = [], [], []
            for t, per_task in enumerate(decoded):
                det = per_task[i]
                bx, sc, lb = (det[k][: cfg["pre_max_size"]] for k in ("boxes_3d", "scores_3d", "labels_3d"))
                if cfg["nms_type"] == "circle":
                    keep = circle_nms(bx[:, :2], sc, math.sqrt(float(cfg["min_radius"][t])), cfg["post_max_size"])
                else:
                    keep = nms_rotated_bev(bx, sc, cfg["nms_thr"][t], cfg["post_max_size"])
                task_labels = getattr(self, f"_task_labels{t}")
                boxes.append(bx[keep])
                scores.append(sc[keep])
                labels.append(task_labels[lb[keep]])
            bx, sc, lb = torch.cat(boxes), torch.cat(scores), torch.cat(labels)
            order = torch.sort(sc, descending=True, stable=True).indices
            results.append(dict(boxes_3d=bx[order], scores_3d=sc[order], labels_3d=lb[order].long()))
        return results

    def extra_repr(self) -> str:
        return f"tasks={self.task_class_names}, feature_size={self.feature_size}, with_velocity={self.with_velocity}"

