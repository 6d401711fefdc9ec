"""Norm / activation builders and the conv-norm-activation block shared by every network.

Configs follow mmcv: ``norm_cfg`` / ``act_cfg`` are ``dict(type=..., ...)`` or None, and None means NO
layer (no normalisation, no activation), the same in every module. A module whose mmdet3d / mmdet
counterpart normalises by default carries that norm dict as its default argument value (the constants
below), so omitting ``norm_cfg`` builds what the original builds and ``norm_cfg=None`` removes the norm.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from torch import Tensor, nn

from nsmae.errors import ConfigError

__all__ = [
    "BN1D_MMDET3D", "BN2D_MMDET3D", "BN2D_TORCH", "RELU", "RELU_INPLACE", "ConvModule", "build_activation",
    "build_norm",
]

#: mmdet3d's BatchNorm of voxel / sparse networks (SparseEncoder): eps 1e-3, momentum 0.01.
BN1D_MMDET3D: Mapping = MappingProxyType({"type": "BN1d", "eps": 1e-3, "momentum": 0.01})
#: mmdet3d's BatchNorm of BEV networks (SECOND, SECONDFPN, SeparateHead, BEVSegHead): eps 1e-3, momentum 0.01.
BN2D_MMDET3D: Mapping = MappingProxyType({"type": "BN", "eps": 1e-3, "momentum": 0.01})
#: torch's BatchNorm2d defaults (eps 1e-5, momentum 0.1): CenterHead's and BEVFusion's camera neck's norm.
BN2D_TORCH: Mapping = MappingProxyType({"type": "BN2d", "eps": 1e-5, "momentum": 0.1})
#: ReLU (GeneralizedLSSFPN's default activation) and ReLU in place (CenterHead's conv blocks).
RELU: Mapping = MappingProxyType({"type": "ReLU"})
RELU_INPLACE: Mapping = MappingProxyType({"type": "ReLU", "inplace": True})

# SyncBN is built as plain BatchNorm2d (nn.SyncBatchNorm.convert_sync_batchnorm converts it for DDP).
_BN_TYPES = {1: ("BN1d", "BN"), 2: ("BN", "BN2d", "SyncBN")}
_WHAT = {1: "BatchNorm1d on the active sites", 2: "BatchNorm2d"}
_ACTS = {"ReLU": nn.ReLU, "GELU": nn.GELU, "SiLU": nn.SiLU, "Swish": nn.SiLU, "LeakyReLU": nn.LeakyReLU}


def _or(names) -> str:
    names = [repr(n) for n in names]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def build_norm(norm_cfg: Mapping | None, channels: int, who: str, dims: int = 2,
               group_norm: bool = False) -> nn.Module | None:
    """A normalisation layer of ``channels`` from ``norm_cfg``, or None where ``norm_cfg`` is None.

    Args:
        norm_cfg: ``dict(type=..., eps=..., momentum=..., requires_grad=...)``; type ``'BN1d'`` / ``'BN'``
            (``dims=1``: BatchNorm1d of sparse features), ``'BN'`` / ``'BN2d'`` / ``'SyncBN'`` (``dims=2``:
            BatchNorm2d), or with ``group_norm`` ``dict(type='GN', num_groups=..., eps=...)``. Keys left out
            take torch's defaults; ``requires_grad=False`` freezes the affine parameters (mmcv's meaning).
        channels: C of the normalised features.
        who: the module, for error messages.
        dims: 1 (``(V, C)`` features) or 2 (``(B, C, H, W)`` maps).
        group_norm: whether this module accepts GroupNorm.
    """
    if norm_cfg is None:
        return None
    kinds = _BN_TYPES[dims] + (("GN",) if group_norm and dims == 2 else ())
    kind = norm_cfg.get("type") if isinstance(norm_cfg, Mapping) else None
    if kind not in kinds:
        what = _WHAT[dims] + (", GroupNorm" if "GN" in kinds else "")
        raise ConfigError(f"{who}: norm_cfg type must be {_or(kinds)} ({what}) or norm_cfg=None for no norm "
                          f"layer, got {norm_cfg!r}")
    args = {k: v for k, v in norm_cfg.items() if k not in ("type", "requires_grad")}
    accepted = {"num_groups", "eps"} if kind == "GN" else {"eps", "momentum"}
    unknown = set(args) - accepted
    if unknown:
        raise ConfigError(f"{who}: norm_cfg {kind} accepts type, {', '.join(sorted(accepted))} and requires_grad, "
                          f"got also {sorted(unknown)}")
    if kind == "GN":
        groups = args.pop("num_groups", None)
        if not isinstance(groups, int) or groups < 1 or channels % groups:
            raise ConfigError(f"{who}: norm_cfg GN needs num_groups dividing {channels}, got {norm_cfg!r}")
        layer = nn.GroupNorm(groups, channels, **args)
    else:
        layer = (nn.BatchNorm1d if dims == 1 else nn.BatchNorm2d)(channels, **args)
    if not norm_cfg.get("requires_grad", True):
        layer.requires_grad_(False)
    return layer


def build_activation(act_cfg: Mapping | None, who: str) -> nn.Module | None:
    """An activation from ``dict(type=..., **its arguments)`` (``inplace``, ``negative_slope``, ...), or None."""
    if act_cfg is None:
        return None
    kind = act_cfg.get("type") if isinstance(act_cfg, Mapping) else None
    if kind not in _ACTS:
        raise ConfigError(f"{who}: act_cfg type must be one of {list(_ACTS)} (or act_cfg=None), got {act_cfg!r}")
    try:
        return _ACTS[kind](**{k: v for k, v in act_cfg.items() if k != "type"})
    except TypeError as e:
        raise ConfigError(f"{who}: act_cfg {act_cfg!r}: {e}") from e


class ConvModule(nn.Module):
    """Conv2d -> optional norm (``bn`` / ``gn``) -> optional activation (``activate``), as mmcv's ConvModule.

    Sub-module names are mmcv's, so mmdetection / mmdet3d checkpoint keys (``conv.weight``, ``bn.running_mean``)
    match. The conv has a bias only when there is no norm layer (a norm's shift makes it redundant); its weight
    is kaiming-normal (fan_out, relu) initialised and its bias zero. ``norm_cfg`` / ``act_cfg``: see
    :func:`build_norm` (GroupNorm allowed) / :func:`build_activation`; None: no such layer.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 padding: int = 0, norm_cfg: Mapping | None = None, act_cfg: Mapping | None = None,
                 where: str = "ConvModule"):
        super().__init__()
        norm = build_norm(norm_cfg, out_channels, where, dims=2, group_norm=True)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding, bias=norm is None)
        self.norm_name = None
        if norm is not None:
            self.norm_name = "gn" if isinstance(norm, nn.GroupNorm) else "bn"
            self.add_module(self.norm_name, norm)
        self.activate = build_activation(act_cfg, where)
        nn.init.kaiming_normal_(self.conv.weight, mode="fan_out", nonlinearity="relu")
        if self.conv.bias is not None:
            nn.init.zeros_(self.conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, H, W) -> (B, C_out, H', W')."""
        x = self.conv(x)
        if self.norm_name is not None:
            x = getattr(self, self.norm_name)(x)
        if self.activate is not None:
            x = self.activate(x)
        return x
