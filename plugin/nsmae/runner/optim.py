"""Optimizers and learning-rate schedules, built from ``torch.optim`` by name.

Config::

    optim_wrapper = dict(
        optimizer=dict(type='AdamW', lr=1e-4, weight_decay=0.01),
        paramwise_cfg=dict(norm_decay_mult=0.0, bias_decay_mult=0.0),  # optional
        clip_grad=dict(max_norm=35, norm_type=2),                       # optional
        accumulative_counts=1,                                          # gradient accumulation
    )
    param_scheduler = dict(type='OneCycleLR', max_lr=1e-4, pct_start=0.4)  # or CosineAnnealingLR, None

Schedules are stepped once per optimizer step; the runner fills in the
length of the run (``total_steps`` for OneCycleLR, ``T_max`` for
CosineAnnealingLR) when the config leaves it out.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping

import torch
from torch import nn

from nsmae.errors import ConfigError

_NORM_TYPES = (nn.modules.batchnorm._NormBase, nn.GroupNorm, nn.LayerNorm, nn.LocalResponseNorm)


def _torch_class(module, name: str, what: str, path: str):
    obj = getattr(module, name, None) if isinstance(name, str) else name
    if not (inspect.isclass(obj)):
        import difflib

        names = [n for n in dir(module) if inspect.isclass(getattr(module, n)) and not n.startswith("_")]
        close = difflib.get_close_matches(str(name), names, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"{path}: {name!r} is not a {what} in {module.__name__}.{hint}")
    return obj


def build_optimizer(model: nn.Module, cfg: Mapping) -> torch.optim.Optimizer:
    """An optimizer over ``model``'s trainable parameters from ``optim_wrapper`` (see module doc)."""
    if "optimizer" not in cfg:
        raise ConfigError("optim_wrapper needs an 'optimizer' dict, e.g. dict(type='AdamW', lr=1e-4)")
    opt_cfg = dict(cfg["optimizer"])
    cls = _torch_class(torch.optim, opt_cfg.pop("type", None), "optimizer", "optim_wrapper.optimizer.type")
    for key in ("lr", "weight_decay"):
        v = opt_cfg.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"optim_wrapper.optimizer.{key} must be a finite number >= 0, got {v!r}")
    paramwise = dict(cfg.get("paramwise_cfg") or {})
    norm_mult = paramwise.pop("norm_decay_mult", None)
    bias_mult = paramwise.pop("bias_decay_mult", None)
    if paramwise:
        raise ConfigError(
            f"optim_wrapper.paramwise_cfg: unknown keys {sorted(paramwise)}; accepted: norm_decay_mult, bias_decay_mult"
        )
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ConfigError("the model has no trainable parameters (every parameter has requires_grad=False)")
    if norm_mult is None and bias_mult is None:
        groups = [{"params": params}]
    else:
        wd = opt_cfg.get("weight_decay", 0.0)
        norm_params = {id(p) for m in model.modules() if isinstance(m, _NORM_TYPES)
                       for p in m.parameters(recurse=False)}
        decay, no_norm, no_bias = [], [], []
        for name, p in model.named_parameters():
            if not p.requires_grad:
                continue
            if id(p) in norm_params and norm_mult is not None:
                no_norm.append(p)
            elif name.endswith("bias") and bias_mult is not None:
                no_bias.append(p)
            else:
                decay.append(p)
        groups = [{"params": decay}]
        if no_norm:
            groups.append({"params": no_norm, "weight_decay": wd * norm_mult})
        if no_bias:
            groups.append({"params": no_bias, "weight_decay": wd * bias_mult})
    try:
        return cls(groups, **opt_cfg)
    except (TypeError, ValueError) as e:  # torch: ValueError("Invalid beta parameter ...") and the like
        raise ConfigError(f"optim_wrapper.optimizer: {cls.__name__}({opt_cfg}) failed: {e}") from e


_LENGTH_ARGS = {"OneCycleLR": "total_steps", "CosineAnnealingLR": "T_max", "LinearLR": "total_iters",
                "PolynomialLR": "total_iters"}


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: Mapping | None, total_steps: int):
    """A per-step LR scheduler from ``param_scheduler`` (None: constant LR)."""
    if not cfg:
        return None
    cfg = dict(cfg)
    name = cfg.pop("type", None)
    cls = _torch_class(torch.optim.lr_scheduler, name, "learning-rate scheduler", "param_scheduler.type")
    length_arg = _LENGTH_ARGS.get(cls.__name__)
    if length_arg and length_arg not in cfg:
        cfg[length_arg] = max(1, total_steps)
    if cls.__name__ == "OneCycleLR" and "max_lr" not in cfg:
        cfg["max_lr"] = [g["lr"] for g in optimizer.param_groups]
    try:
        return cls(optimizer, **cfg)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"param_scheduler: {cls.__name__}({cfg}) failed: {e}") from e
