"""NSMAEPretrainer: masked inputs -> the detector's embedding network -> NeRF-style renders -> losses.

docs/method.md, "Pipeline" to "Reconstruction losses". The wrapper takes a DETECTOR config, builds only its
``embedding`` sub-module (the task heads are dropped), and adds maskers,
render heads and reconstruction losses. Its state-dict keys under
``embedding.`` are exactly the detector's, so :meth:`export_embedding` writes
a checkpoint that a fine-tune config loads with ``load_from``.

Targets are made from the UNMASKED inputs before any masking, as separate
tensors (colour from ``batch['img']``, depths from the data pipeline's
``MakeDepthTargets``), and the maskers return new tensors: nothing in the batch
is modified, so no target can alias a masked input (the authors' bug).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import torch
from torch import nn

from nsmae.errors import ConfigError, DataError
from nsmae.fileio import atomic_open
from nsmae.models.embedding import batch_size
from nsmae.models.renderers.ray_samplers import gather_rays
from nsmae.models.renderers.targets import make_color_target
from nsmae.models.view_transforms.lss import project_points_to_depth
from nsmae.registry import MODELS
from nsmae.structures import Geometry, geometry_context
from nsmae.typing import Batch, Tensor

logger = logging.getLogger(__name__)

#: Which render head each loss reads, and which rendered output / batch target it compares.
_LOSS_WIRING = {
    "color": ("per", "rendered", None),
    "depth_per": ("per", "depth", "depth_per"),
    "depth_bev": ("bev", "depth", "depth_bev"),
}


@MODELS.register_module()
class NSMAEPretrainer(nn.Module):
    """Pre-train a detector's embedding network by masked NeRF-style reconstruction.

    Args:
        detector: the detector config (e.g. ``dict(type='BEVFusion', embedding=dict(...), heads=...)``);
            only its ``embedding`` entry is built here, as ``self.embedding``.
        maskers: ``dict(img=ImagePatchMasker cfg, voxel=VoxelMasker / RangeAwareVoxelMasker cfg,
            depth=DepthPointMasker cfg)``; any may be None (no masking of that input).
        render_heads: ``dict(per=PerspectiveRenderHead cfg, bev=BEVRenderHead cfg)``; either may be None.
        losses: ``dict(color=..., depth_per=..., depth_bev=...)`` of ReconstructionLoss configs; each
            needs its render head (colour and D^PER: ``per``; D^BEV: ``bev``).
        freeze: parameter-name prefixes of ``embedding`` sub-modules to freeze, e.g.
            ``['embedding.pts_middle_encoder']``: their parameters get ``requires_grad = False`` and
            their norm layers stay in eval mode.
        mask_in_eval: apply the maskers in ``predict`` too (Fig. 5: depth error vs mask ratio).
        geometry: the config's :class:`~nsmae.structures.Geometry` (handed down by the runner, or the
            detector dict's own ``geometry``); the embedding, maskers and render heads get it.

    Batch keys: those of the embedding network, plus ``img_norm_mean`` / ``img_norm_std`` for the
    colour target and ``depth_per_target`` / ``depth_per_valid`` (B, N, H', W'),
    ``depth_bev_target`` / ``depth_bev_valid`` (B, Y, X) from ``MakeDepthTargets``.
    """

    def __init__(
        self,
        detector: Mapping,
        maskers: Mapping | None = None,
        render_heads: Mapping | None = None,
        losses: Mapping | None = None,
        freeze: Sequence[str] = (),
        mask_in_eval: bool = False,
        geometry: Geometry | Mapping | None = None,
    ):
        super().__init__()
        if not isinstance(detector, Mapping) or "embedding" not in detector:
            raise ConfigError("NSMAEPretrainer: detector must be a detector config dict with an 'embedding' entry "
                              "(the embedding network to pre-train); its task heads are not built")
        self.detector_type = detector.get("type")
        geometry = detector.get("geometry", geometry)
        ctx = geometry_context(geometry, "NSMAEPretrainer")
        self.geometry = ctx.get("geometry")
        self.embedding = MODELS.build(detector["embedding"], context=ctx)
        maskers = dict(maskers or {})
        unknown = set(maskers) - {"img", "voxel", "depth"}
        if unknown:
            raise ConfigError(f"NSMAEPretrainer.maskers: unknown keys {sorted(unknown)}; accepted: img, voxel, depth")
        self.maskers = nn.ModuleDict({k: MODELS.build(v, context=ctx) for k, v in maskers.items() if v})
        heads = dict(render_heads or {})
        unknown = set(heads) - {"per", "bev"}
        if unknown:
            raise ConfigError(f"NSMAEPretrainer.render_heads: unknown keys {sorted(unknown)}; accepted: per, bev")
        self.render_heads = nn.ModuleDict({k: MODELS.build(v, context=ctx) for k, v in heads.items() if v})
        if "per" in self.render_heads and not self.embedding.has_camera:
            raise ConfigError("NSMAEPretrainer: a 'per' render head needs a camera branch in the embedding")
        losses = dict(losses or {})
        for name, cfg in losses.items():
            if name not in _LOSS_WIRING:
                raise ConfigError(f"NSMAEPretrainer.losses: unknown key {name!r}; accepted: {sorted(_LOSS_WIRING)}")
            head = _LOSS_WIRING[name][0]
            if cfg and head not in self.render_heads:
                raise ConfigError(f"NSMAEPretrainer.losses.{name} needs render_heads.{head}, which is not configured")
        self.losses = nn.ModuleDict({k: MODELS.build(v) for k, v in losses.items() if v})
        if not self.losses:
            raise ConfigError("NSMAEPretrainer: no reconstruction loss is configured (losses=dict(color=..., ...))")
        for name, loss in self.losses.items():
            # Stated at start-up, every run: a weight can never be zeroed without anyone seeing it.
            logger.info("NS-MAE loss %s: p=%s weight=%s", name, getattr(loss, "p", "?"), getattr(loss, "weight", "?"))
        self.mask_in_eval = bool(mask_in_eval)
        self.frozen = self._freeze(list(freeze))

    # ------------------------------------------------------------------ freezing
    def _freeze(self, prefixes: list[str]) -> list[str]:
        names = dict(self.named_parameters())
        modules = dict(self.named_modules())
        for prefix in prefixes:
            key = prefix.rstrip(".")
            if key not in modules:
                raise ConfigError(
                    f"NSMAEPretrainer.freeze: no sub-module {key!r}; e.g. "
                    f"{sorted(n for n in modules if n.count('.') == 1 and n.startswith('embedding.'))}"
                )
            for n, p in names.items():
                if n == key or n.startswith(key + "."):
                    p.requires_grad_(False)  # the real attribute (the authors wrote require_grad)
        return [p.rstrip(".") for p in prefixes]

    def train(self, mode: bool = True):
        super().train(mode)
        for key in self.frozen:  # frozen parts keep their BatchNorm statistics
            dict(self.named_modules())[key].eval()
        return self

    # ------------------------------------------------------------------ forward
    def _masked_inputs(self, batch: Batch, apply: bool) -> tuple[dict, dict]:
        kwargs, masks = {}, {}
        if apply and "img" in self.maskers and self.embedding.has_camera:
            m = self.maskers["img"](batch["img"])
            kwargs["img"], masks["img"] = m.img, m.mask
        if apply and "voxel" in self.maskers and self.embedding.has_lidar:
            m = self.maskers["voxel"](batch["voxels"], batch["num_points"], batch["voxel_coords"],
                                      batch_size=batch_size(batch))
            kwargs.update(voxels=m.voxels, num_points=m.num_points, voxel_coords=m.coords)
            masks["voxel"] = m.mask
        vt = getattr(self.embedding, "view_transform", None)
        if apply and "depth" in self.maskers and vt is not None and getattr(vt, "depth_input", False):
            depth = project_points_to_depth(batch["points"], batch["cam_intrinsic"], batch["cam2lidar"],
                                            batch.get("img_aug_matrix"), batch.get("lidar_aug_matrix"),
                                            vt.image_size)
            m = self.maskers["depth"](depth)
            kwargs["sparse_depth"], masks["depth"] = m.depth, m.mask
        return kwargs, masks

    def render(self, batch: Batch, mask: bool = True) -> dict:
        """Mask, embed and render; returns ``{'embedding': ..., 'per': ..., 'bev': ..., 'masks': ...}``."""
        kwargs, masks = self._masked_inputs(batch, mask)
        emb = self.embedding(batch, **kwargs)
        out = {"embedding": emb, "masks": masks, "masked_img": kwargs.get("img")}
        if "per" in self.render_heads:
            out["per"] = self.render_heads["per"](emb["e_per"])
        if "bev" in self.render_heads:
            out["bev"] = self.render_heads["bev"](emb["bev"])
        return out

    def _targets(self, batch: Batch, out: dict) -> dict[str, tuple[Tensor, Tensor | None]]:
        targets = {}
        if "color" in self.losses:
            size = tuple(out["per"]["rendered"].shape[-2:]) if out["per"]["ray_index"] is None else \
                self._per_grid(out)
            targets["color"] = (make_color_target(batch["img"], batch["img_norm_mean"], batch["img_norm_std"],
                                                  size=size), None)
        for name in ("depth_per", "depth_bev"):
            if name in self.losses:
                key = _LOSS_WIRING[name][2]
                if f"{key}_target" not in batch:
                    raise DataError(f"NSMAEPretrainer: the {name} loss needs batch['{key}_target'] and "
                                    f"['{key}_valid']: add MakeDepthTargets to the pipeline")
                targets[name] = (batch[f"{key}_target"], batch.get(f"{key}_valid"))
        return targets

    def _per_grid(self, out: dict) -> tuple[int, int]:
        head = self.render_heads["per"]
        e = out["embedding"]["e_per"]
        return int(e.shape[-2]) * head.upsample, int(e.shape[-1]) * head.upsample

    def loss(self, batch: Batch) -> dict[str, Tensor]:
        """The weighted reconstruction terms ``loss_<modality>`` and their raw errors ``<modality>_err``."""
        out = self.render(batch, mask=True)
        targets = self._targets(batch, out)  # from the batch's unmasked tensors, never from masked copies
        result: dict[str, Tensor] = {}
        for name, loss in self.losses.items():
            head, pred_key, _ = _LOSS_WIRING[name]
            pred = out[head][pred_key]
            target, valid = targets[name]
            if head == "per" and out["per"]["ray_index"] is not None:
                idx = out["per"]["ray_index"]
                target = gather_rays(target, idx)
                valid = gather_rays(valid, idx) if valid is not None else None
            if target.shape[-2:] != pred.shape[-2:] and not (head == "per" and out["per"]["ray_index"] is not None):
                raise DataError(
                    f"NSMAEPretrainer: the {name} target is {tuple(target.shape)} but the render is "
                    f"{tuple(pred.shape)}; set MakeDepthTargets' downsample (PER) / bev_downsample (BEV) so the "
                    f"target grid equals the render grid"
                )
            result.update(loss(pred, target, valid))
        return result

    @torch.no_grad()
    def predict(self, batch: Batch) -> list[dict]:
        """Per sample: rendered colour / depths (for DepthMetric and the visualiser)."""
        out = self.render(batch, mask=self.mask_in_eval)
        n = int(next(iter(out["embedding"].values())).shape[0])
        results = [{} for _ in range(n)]
        if "per" in out:
            for i in range(n):
                results[i]["depth_per"] = out["per"]["depth"][i]
                results[i]["color_per"] = out["per"]["rendered"][i]
        if "bev" in out:
            for i in range(n):
                results[i]["depth_bev"] = out["bev"]["depth"][i]
        return results

    # ------------------------------------------------------------------ export
    def embedding_state_dict(self) -> dict[str, Tensor]:
        """The embedding weights with the detector's keys (``embedding.<...>``)."""
        return {f"embedding.{k}": v.detach().cpu() for k, v in self.embedding.state_dict().items()}

    def export_embedding(self, path) -> None:
        """Write the embedding weights (detector keys) for a fine-tune config's ``load_from``."""
        with atomic_open(path, "wb") as f:
            torch.save({"state_dict": self.embedding_state_dict(),
                        "meta": {"source": "NSMAEPretrainer", "detector": str(self.detector_type)}}, f)
