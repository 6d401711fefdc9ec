"""Build a config's model, datasets and metrics the way the runner does: with its geometry and classes.

A config states ``geometry = dict(point_cloud_range=[...], voxel_size=[...])`` and ``class_names = [...]``
once (in its dataset base). Every builder here hands both down as build *context*
(:meth:`nsmae.registry.Registry.build`): a part receives them where its constructor has a ``geometry`` or
``classes`` parameter and its own dict does not set one. So a config changes its range or voxel size in one
place, and no part restates a grid (docs/conventions.md, "Grids")::

    cfg = Config.fromfile("configs/bevfusion/bevfusion-tiny_synthetic.py")
    model = build_model(cfg)
    train_set = build_dataset(cfg, "train")
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from nsmae.errors import ConfigError
from nsmae.registry import DATASETS, METRICS, MODELS
from nsmae.structures import Geometry, check_same_classes

__all__ = ["config_context", "build_model", "build_dataset", "build_metrics", "check_classes"]

_SPLITS = ("train", "val", "test")


def config_context(cfg: Mapping) -> dict[str, Any]:
    """``{"geometry": Geometry, "classes": tuple}`` of a config (each only where the config sets it)."""
    ctx: dict[str, Any] = {}
    if cfg.get("geometry") is not None:
        ctx["geometry"] = Geometry.build(cfg["geometry"], who="the config's geometry")
    names = cfg.get("class_names")
    if names is not None:
        if isinstance(names, str) or not isinstance(names, Sequence) or not all(isinstance(n, str) for n in names):
            raise ConfigError(f"class_names must be a list of class names, got {names!r}")
        ctx["classes"] = tuple(names)
    return ctx


def build_model(cfg: Mapping, path: str = "model"):
    """The config's ``model`` with its geometry and classes handed down."""
    if cfg.get("model") is None:
        raise ConfigError(f"{getattr(cfg, 'filename', 'the config')}: the config has no 'model' dict")
    return MODELS.build(cfg["model"], path=path, context=config_context(cfg))


def build_dataset(cfg: Mapping, split: str = "train"):
    """The dataset of ``{split}_dataloader`` (``split`` in train / val / test) with the config's context."""
    if split not in _SPLITS:
        raise ValueError(f"split must be one of {_SPLITS}, got {split!r}")
    key = f"{split}_dataloader"
    loader = cfg.get(key)
    if not isinstance(loader, Mapping) or loader.get("dataset") is None:
        raise ConfigError(f"{key}.dataset is missing: a dataset config dict(type=..., ...) is needed")
    return DATASETS.build(loader["dataset"], path=f"{key}.dataset", context=config_context(cfg))


def build_metrics(cfg: Mapping, key: str = "val_evaluator") -> list:
    """The metrics of ``val_evaluator`` / ``test_evaluator`` (one dict or a list), with the config's context."""
    entry = cfg.get(key)
    if entry is None:
        return []
    entries = entry if isinstance(entry, list | tuple) else [entry]
    ctx = config_context(cfg)
    return [METRICS.build(c, path=f"{key}[{i}]" if len(entries) > 1 else key, context=ctx)
            for i, c in enumerate(entries)]


def check_classes(**parts: Any) -> tuple[str, ...] | None:
    """Refuse parts (a model, datasets, metrics) whose ``classes`` differ; returns the common list.

    Each keyword names a part for the message (``model=..., train_dataset=...``); a part without a
    ``classes`` attribute (a map-only model, a depth metric) is skipped.
    """
    return check_same_classes({name: getattr(p, "classes", None) for name, p in parts.items()})
