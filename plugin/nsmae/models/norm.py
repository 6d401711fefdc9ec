"""Normalisation layers from mmdet3d-style ``norm_cfg`` dicts, shared by the sparse and BEV networks."""

from __future__ import annotations

from collections.abc import Mapping

from torch import nn

from nsmae.errors import ConfigError

#: mmdet3d's defaults for voxel and BEV networks.
_DEFAULTS = {1: {"type": "BN1d", "eps": 1e-3, "momentum": 0.01}, 2: {"type": "BN", "eps": 1e-3, "momentum": 0.01}}
_TYPES = {1: ("BN1d", "BN"), 2: ("BN", "BN2d")}
_WHAT = {1: "BatchNorm1d on the active sites", 2: "BatchNorm2d"}


def build_norm(norm_cfg: Mapping | None, channels: int, who: str, dims: int) -> nn.Module:
    """BatchNorm1d (``dims=1``: sparse features) or BatchNorm2d (``dims=2``: BEV maps) from
    ``dict(type=..., eps=..., momentum=...)``; None gives mmdet3d's default (eps 1e-3, momentum 0.01)."""
    cfg = dict(_DEFAULTS[dims] if norm_cfg is None else norm_cfg)
    kind = cfg.pop("type", _DEFAULTS[dims]["type"])
    if kind not in _TYPES[dims]:
        raise ConfigError(f"{who}: norm_cfg type must be {_TYPES[dims][0]!r} ({_WHAT[dims]}), got {kind!r}")
    unknown = set(cfg) - {"eps", "momentum"}
    if unknown:
        raise ConfigError(f"{who}: norm_cfg accepts type, eps and momentum, got also {sorted(unknown)}")
    return (nn.BatchNorm1d if dims == 1 else nn.BatchNorm2d)(channels, **cfg)
