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
from nsmae.fileio import atomic_torch_save
from nsmae.models.embedding import batch_size
from nsmae.models.renderers.ray_samplers import gather_rays
from nsmae.models.renderers.targets import DEFAULT_TARGETS, make_color_target
from nsmae.models.view_transforms.lss import project_points_to_depth
from nsmae.registry import MODELS
from nsmae.structures import Geometry, geometry_context
from nsmae.typing import Batch, Tensor

logger = logging.getLogger(__name__)

#: What the BEV render head reads: the paper's concatenation of the branches' BEV embeddings, or the fuser's output.
BEV_INPUTS = ("concat", "fused")


@MODELS.register_module()
class NSMAEPretrainer(nn.Module):
    """Pre-train a detector's embedding network by masked NeRF-style reconstruction.

    Args:
        detector: the detector config (e.g. ``dict(type='BEVFusion', embedding=dict(...), heads=...)``);
            only its ``embedding`` entry is built here, as ``self.embedding``.
        maskers: ``dict(img=ImagePatchMasker cfg, voxel=VoxelMasker / RangeAwareVoxelMasker cfg,
            depth=DepthPointMasker cfg)``; any may be None (no masking of that input).
        render_heads: ``dict(per=PerspectiveRenderHead cfg, bev=BEVRenderHead cfg)``; either may be None.
        losses: ``dict(<name>=ReconstructionLoss cfg, ...)``, one term of eq. 3 each. A cfg's ``target`` is the
            :class:`~nsmae.models.renderers.targets.RenderTarget` it compares (which head and output, and the
            target from the unmasked inputs); the names ``color``, ``depth_per``, ``depth_bev``,
            ``intensity_per`` and ``intensity_bev`` default to the built-in ones, any other name needs
            ``target=dict(type=...)``. Each target needs its render head. ``modality`` defaults to the name.
        bev_input: what the BEV render head reads: ``'concat'`` (the paper: ``[e_I^BEV; e_L^BEV]``, the
            branches' maps concatenated, camera first, so D^BEV trains the encoders and never the fuser) or
            ``'fused'`` (the fuser's output: D^BEV also trains the fuser). A single-branch embedding reads its
            one map either way.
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
        bev_input: str = "concat",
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
        if bev_input not in BEV_INPUTS:
            raise ConfigError(f"NSMAEPretrainer.bev_input must be one of {BEV_INPUTS}, got {bev_input!r}")
        self.bev_input = bev_input
        vt = getattr(self.embedding, "view_transform", None)
        self.depth_input = bool(getattr(vt, "depth_input", False))
        if self.depth_input and "depth" not in self.maskers:
            # The lidar points are the depth targets: unmasked, the camera branch would be handed its answers.
            raise ConfigError("NSMAEPretrainer: the view transform is depth-aware (depth_input=True) but maskers has "
                              "no 'depth' entry: the camera branch would see every lidar point the depth targets "
                              "are made of; add maskers.depth=dict(type='DepthPointMasker', ratio=0.9)")
        if "depth" in self.maskers and not self.depth_input:
            raise ConfigError("NSMAEPretrainer: maskers.depth is set but the embedding's view transform takes no "
                              "depth input (set view_transform.depth_input=True, or drop the depth masker)")
        losses = dict(losses or {})
        self.losses, self.targets = nn.ModuleDict(), nn.ModuleDict()
        for name, cfg in losses.items():
            if not cfg:
                continue
            cfg = dict(cfg)
            target = cfg.pop("target", None) or DEFAULT_TARGETS.get(name)
            if target is None:
                raise ConfigError(f"NSMAEPretrainer.losses.{name}: no built-in target has this name "
                                  f"({sorted(DEFAULT_TARGETS)}); give target=dict(type=...), a registered "
                                  f"RenderTarget (ColorTarget, DepthTarget, IntensityTarget or your own)")
            cfg.setdefault("modality", name)
            self.targets[name] = MODELS.build(target)
            if self.targets[name].channel_dim is not None and cfg.get("type") == "ReconstructionLoss":
                cfg.setdefault("channel_dim", self.targets[name].channel_dim)  # colour, intensity: one ray per pixel
            head = self.targets[name].head
            if head not in self.render_heads:
                raise ConfigError(f"NSMAEPretrainer.losses.{name} needs render_heads.{head}, which is not configured")
            self.losses[name] = MODELS.build(cfg)
        if not self.losses:
            raise ConfigError("NSMAEPretrainer: no reconstruction loss is configured (losses=dict(color=..., ...))")
        for name, loss in self.losses.items():
            # Stated at start-up, every run: a weight can never be zeroed without anyone seeing it.
            logger.info("NS-MAE loss %s: p=%s weight=%s target=%s", name, getattr(loss, "p", "?"),
                        getattr(loss, "weight", "?"), self.targets[name].extra_repr())
        self.mask_in_eval = bool(mask_in_eval)
        self.frozen = self._freeze(list(freeze))
        for prefix in self.not_pretrained():  # no loss reaches them: they take no optimiser step, and no export
            for n, p in self.named_parameters():
                if n.startswith(prefix):
                    p.requires_grad_(False)
            logger.info("NS-MAE: %s is not pre-trained (bev_input=%r) and not exported", prefix.rstrip("."),
                        self.bev_input)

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
        vt = self.embedding.view_transform
        if apply and self.depth_input:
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
            head = self.render_heads["per"]
            if getattr(head, "reads", "e_per") == "img_feats":  # FPNPerspectiveRenderHead (VFF: no frustum)
                out["per"] = head(emb["img_feats"], cams=int(batch["img"].shape[1]))
            else:
                out["per"] = head(emb["e_per"])
        if "bev" in self.render_heads:
            out["bev"] = self.render_heads["bev"](self.bev_embedding(emb))
        return out

    def bev_embedding(self, emb: Mapping[str, Tensor]) -> Tensor:
        """The BEV render head's input: ``[e_I^BEV; e_L^BEV]`` (``bev_input='concat'``) or the fused map."""
        if self.bev_input == "fused":
            return emb["bev"]
        maps = [emb[k] for k in ("e_img_bev", "e_lidar_bev") if k in emb]
        if not maps:  # a custom embedding that returns only the fused map
            return emb["bev"]
        return maps[0] if len(maps) == 1 else torch.cat(maps, dim=1)

    def _grid(self, head: str, out: dict) -> tuple[int, int]:
        """The head's full render grid (H, W): its output's, or, with sampled rays, the frustum's x upsample."""
        if head == "per" and out["per"]["ray_index"] is not None:
            e = out["embedding"]["e_per"]
            up = self.render_heads["per"].upsample
            return int(e.shape[-2]) * up, int(e.shape[-1]) * up
        return tuple(out[head]["depth"].shape[-2:])

    def loss(self, batch: Batch) -> dict[str, Tensor]:
        """The weighted reconstruction terms ``loss_<modality>`` and their raw errors ``<modality>_err``."""
        out = self.render(batch, mask=True)
        result: dict[str, Tensor] = {}
        for name, loss in self.losses.items():
            spec = self.targets[name]
            pred = spec.prediction(out[spec.head])
            # From the batch's unmasked tensors, never from masked copies.
            target, valid = spec.make(batch, self._grid(spec.head, out))
            sampled = spec.head == "per" and out["per"]["ray_index"] is not None
            if sampled:
                idx = out["per"]["ray_index"]
                target = gather_rays(target, idx)
                valid = gather_rays(valid, idx) if valid is not None else None
            if target.shape[-2:] != pred.shape[-2:] and not sampled:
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
        n = batch_size(batch)
        results = [{} for _ in range(n)]
        if "per" in out:
            colour = out["per"]["rendered"][:, :, :3]  # (B, N, 3, H, W): colour comes first
            target = make_color_target(batch["img"], batch["img_norm_mean"], batch["img_norm_std"],
                                       size=tuple(colour.shape[-2:])) if colour.shape[2] == 3 else None
            for i in range(n):
                results[i]["depth_per"] = out["per"]["depth"][i]
                results[i]["color_per"] = colour[i]
                if target is not None:  # what the colour loss trains against (ColorMetric)
                    results[i]["color_per_target"] = target[i]
        if "bev" in out:
            for i in range(n):
                results[i]["depth_bev"] = out["bev"]["depth"][i]
        for name, spec in self.targets.items():  # every other modality under its loss name, e.g. intensity_per
            if name not in ("color", "depth_per", "depth_bev"):
                pred = spec.prediction(out[spec.head])
                for i in range(n):
                    results[i][name] = pred[i]
        return results

    # ------------------------------------------------------------------ export
    def embedding_state_dict(self) -> dict[str, Tensor]:
        """The pre-trained embedding weights with the detector's keys (``embedding.<...>``).

        With ``bev_input='concat'`` no loss reaches the fuser, so its (initial) weights are left out: the
        fine-tune initialises the fuser as a scratch run does (the paper pre-trains the two encoders only).
        """
        skip = tuple(self.not_pretrained())
        return {k: v.detach().cpu() for k, v in
                ((f"embedding.{k}", v) for k, v in self.embedding.state_dict().items()) if not k.startswith(skip)}

    def not_pretrained(self) -> list[str]:
        """Key prefixes of embedding parts no reconstruction loss reaches (left out of the export)."""
        return ["embedding.fuser."] if self.bev_input == "concat" and self.embedding.fuser is not None else []

    def get_extra_state(self) -> dict:
        # Saved in every checkpoint, so data_tools/export_embedding.py leaves out the same keys as
        # export_embedding() without the config.
        return {"not_pretrained": self.not_pretrained()}

    def set_extra_state(self, state) -> None:
        pass  # derived from the config (bev_input), not from the checkpoint

    def export_embedding(self, path, inputs: Mapping | None = None) -> None:
        """Write the embedding weights (detector keys) for a fine-tune config's ``load_from``.

        ``inputs``: what the weights read (``nsmae.apis.input_metadata(cfg)``); a fine-tune checks it.
        """
        # not_pretrained: the fine-tune's load_from expects every embedding tensor but these.
        atomic_torch_save({"state_dict": self.embedding_state_dict(),
                           "meta": {"source": "NSMAEPretrainer", "detector": str(self.detector_type),
                                    "not_pretrained": self.not_pretrained(),
                                    "inputs": None if inputs is None else dict(inputs)}}, path)
