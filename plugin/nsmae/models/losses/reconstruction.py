"""Reconstruction losses: mean over valid rays of |A_hat - A|_p^p (docs/method.md, "Reconstruction losses", eq. 6).

The weight of every term is an explicit, constant constructor argument: there
is no default, no step-dependent schedule and no flag that can change it later
(the authors' ``early_stop_all_depth`` flag set both depth weights to 1e-8 on
every step and their released pre-training trained colour only). A weight of 0
is accepted only when given explicitly, and announced with a warning.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.registry import MODELS

__all__ = ["ReconstructionLoss"]


@MODELS.register_module()
class ReconstructionLoss(nn.Module):
    """``weight * mean_{valid rays r} sum_c |pred_rc - target_rc|^p``.

    A ray is one position of ``pred`` outside its channel dim (a pixel, a BEV
    cell, a sampled ray). Its error is the p-norm to the p-th power over the
    channels (``channel_reduction='sum'``, the paper's ``||.||_p^p``) or their
    mean (``'mean'``, what a plain ``F.mse_loss`` over all elements gives, i.e.
    the authors' code: 1/C of the former). The mean runs over the valid rays of
    the whole batch; with no valid ray the loss is 0 (no NaN) and the graph stays intact.

    Args:
        p: the power (2 for colour, 1 for depth in the paper); > 0.
        weight: lambda of this term (the paper: 1e4 colour, 1e-2 D^PER, 1e-2 D^BEV).
            Required; >= 0; 0 warns.
        modality: names the terms: ``'loss_<modality>'`` (weighted, optimised) and
            ``'<modality>_err'`` (unweighted, logged only), e.g. ``'color'``, ``'depth_per'``.
        loss_name: optional key of the weighted term instead of ``'loss_<modality>'``;
            must start with ``'loss'`` (the runner optimises only those keys).
        channel_dim: the channel dim of ``pred`` (e.g. 2 for (B, N, 3, H, W) colour),
            or None when every element is a ray (depth maps).
        channel_reduction: ``'sum'`` or ``'mean'`` over the channels of a ray.
    """

    def __init__(
        self,
        p: float,
        weight: float,
        modality: str,
        loss_name: str | None = None,
        channel_dim: int | None = None,
        channel_reduction: str = "sum",
    ):
        super().__init__()
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (p > 0 and math.isfinite(p)):
            raise ConfigError(f"ReconstructionLoss({modality!r}): p must be a positive number, got {p!r}")
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight < 0:
            raise ConfigError(
                f"ReconstructionLoss({modality!r}): weight must be a finite number >= 0, got {weight!r}"
            )
        if not isinstance(modality, str) or not modality.isidentifier():
            raise ConfigError(
                f"ReconstructionLoss: modality must be a name like 'color' or 'depth_per', got {modality!r}"
            )
        if loss_name is not None and (not isinstance(loss_name, str) or not loss_name.startswith("loss")):
            raise ConfigError(
                f"ReconstructionLoss({modality!r}): loss_name must start with 'loss' (the runner only optimises "
                f"such keys), got {loss_name!r}"
            )
        if channel_reduction not in ("sum", "mean"):
            raise ConfigError(
                f"ReconstructionLoss({modality!r}): channel_reduction must be 'sum' or 'mean', "
                f"got {channel_reduction!r}"
            )
        if weight == 0:
            warnings.warn(
                f"ReconstructionLoss({modality!r}) has weight 0: this term is logged but does not train anything",
                stacklevel=2,
            )
        self.p = float(p)
        self.weight = float(weight)
        self.modality = modality
        self.loss_name = loss_name or f"loss_{modality}"
        stem = self.loss_name[len("loss"):].lstrip("_") or modality
        self.err_name = f"{stem}_err"
        self.channel_dim = channel_dim
        self.channel_reduction = channel_reduction

    def forward(self, pred: Tensor, target: Tensor, valid: Tensor | None = None) -> dict[str, Tensor]:
        """Compute the term.

        Args:
            pred: (...) rendered map, e.g. (B, N, 3, H, W) colour, (B, N, H, W) depth, (B, Y, X) BEV depth.
            target: same shape as ``pred``.
            valid: optional bool (or 0/1) mask of the rays that have a target: ``pred``'s shape
                without the channel dim (or ``pred``'s shape). None = every ray.

        Returns:
            ``{loss_name: weight * value, err_name: value.detach()}``, float32 scalars.
        """
        name = f"ReconstructionLoss({self.modality!r})"
        if pred.shape != target.shape:
            raise ValueError(
                f"{name}: pred {tuple(pred.shape)} and target {tuple(target.shape)} must have the same shape"
            )
        pred, target = pred.float(), target.float()
        ray_shape = pred.shape
        if self.channel_dim is not None:
            ray_shape = pred.shape[: self.channel_dim % pred.dim()] + pred.shape[self.channel_dim % pred.dim() + 1 :]
        if valid is not None:
            valid = valid != 0  # bool or 0/1
            if valid.shape == pred.shape and self.channel_dim is not None:
                valid = valid.all(self.channel_dim)
            if valid.shape != ray_shape:
                raise ValueError(
                    f"{name}: valid {tuple(valid.shape)} must have the ray shape {tuple(ray_shape)} "
                    f"(pred {tuple(pred.shape)} without channel_dim={self.channel_dim})"
                )
            # A target of inf / NaN on an invalid ray must leak neither into the value nor the gradient.
            valid_b = valid if self.channel_dim is None else valid.unsqueeze(self.channel_dim)
            target = torch.where(valid_b, target, pred.detach())
        err = (pred - target).abs()
        if self.p == 2:
            err = err.square()
        elif self.p != 1:
            err = err.pow(self.p)
        if self.channel_dim is not None:
            err = err.sum(self.channel_dim) if self.channel_reduction == "sum" else err.mean(self.channel_dim)
        if valid is None:
            value = err.mean() if err.numel() else err.sum()
        else:
            value = torch.where(valid, err, 0.0).sum() / valid.sum().clamp(min=1).to(err.dtype)
        return {self.loss_name: value * self.weight, self.err_name: value.detach()}

    def extra_repr(self) -> str:
        return (f"modality={self.modality!r}, p={self.p}, weight={self.weight}, "
                f"channel_reduction={self.channel_reduction!r}")
