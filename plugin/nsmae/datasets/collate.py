"""Batches of dataset items: the collate functions (``FUNCTIONS``) that configs name in ``collate_fn``.

A dataset item is a ``dict``; a collate function turns a list of items into the batch dict that
``model.loss`` / ``model.predict`` receive. :func:`default_collate` is the generic rule (equal-shape
arrays stacked, everything else a list); :func:`multimodal_collate` is the multi-modal samples' layout
(the batch keys are documented in :mod:`nsmae.pipelines`). :func:`build_collate` resolves a config's
``collate_fn`` to the callable the data loader uses.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from nsmae.errors import DataError
from nsmae.registry import FUNCTIONS

__all__ = ["build_collate", "default_collate", "multimodal_collate"]


def build_collate(cfg: Mapping | str | Callable | None, path: str) -> Callable[[list], dict]:
    """The collate callable of a ``<split>_dataloader.collate_fn`` config.

    ``cfg``: a FUNCTIONS name, ``dict(type=<name or callable>, **kwargs)`` (the kwargs are bound with
    ``functools.partial``), a callable, or None for :func:`default_collate`. ``path`` names the config key in
    the registry's error for an unknown name.
    """
    cfg = cfg or {"type": "default_collate"}
    name = cfg.get("type") if isinstance(cfg, Mapping) else cfg
    collate = FUNCTIONS.get(name) if isinstance(name, str) else name
    if collate is None:
        FUNCTIONS.build(cfg if isinstance(cfg, Mapping) else {"type": cfg}, path=path)  # raises the helpful error
    if isinstance(cfg, Mapping) and len(cfg) > 1:
        collate = functools.partial(collate, **{k: v for k, v in cfg.items() if k != "type"})
    return collate


@FUNCTIONS.register_module()
def default_collate(items: Sequence[Mapping]) -> dict:
    """Collate dict items into a batch dict, key by key.

    Tensors and NumPy arrays of equal shape are stacked along a new first
    dimension (arrays become tensors); numbers become a tensor; tensors of
    different shapes (e.g. point clouds) and every other value stay a list
    with one entry per sample; nested dicts are collated recursively.
    """
    if not items:
        raise DataError("default_collate got an empty list of items")
    first = items[0]
    if not isinstance(first, Mapping):
        raise DataError(f"a dataset item must be a dict, got {type(first).__name__}")
    keys = list(first)
    for i, it in enumerate(items[1:], 1):
        if list(it) != keys and set(it) != set(keys):
            raise DataError(
                f"dataset items of one batch have different keys: item 0 has {sorted(keys)}, item {i} has {sorted(it)}"
            )
    return {k: _collate_values([it[k] for it in items]) for k in keys}


def _collate_values(values: list):
    v0 = values[0]
    if isinstance(v0, Mapping):
        return default_collate(values)
    if isinstance(v0, np.ndarray) and v0.dtype != object:
        values = [torch.from_numpy(np.ascontiguousarray(v)) for v in values]
        v0 = values[0]
    if isinstance(v0, torch.Tensor):
        if all(isinstance(v, torch.Tensor) and v.shape == v0.shape and v.dtype == v0.dtype for v in values):
            return torch.stack(values)
        return values
    if isinstance(v0, bool | int | float) and all(type(v) is type(v0) for v in values):
        return torch.tensor(values)
    return list(values)


# Variable-size per-sample values: always a list of B tensors.
_LIST_TENSOR_KEYS = ("points", "gt_bboxes_3d", "gt_labels_3d")
# Kept as a list of per-sample values, as they are (dicts of arrays read by the metrics).
_LIST_KEYS = ("gt_kitti_anno", "gt_nusc_boxes")
# Stacked along a new batch axis (every sample must have one of the same shape).
_STACK_KEYS = (
    "cam_intrinsic", "cam2lidar", "lidar2cam", "lidar2img", "cam2ego", "img_aug_matrix", "lidar_aug_matrix",
    "lidar2ego", "ego2global", "ego_translation", "img_shape", "depth_per_target", "depth_per_valid",
    "depth_bev_target", "depth_bev_valid", "intensity_per_target", "intensity_per_valid", "intensity_bev_target",
    "intensity_bev_valid", "img_norm_mean", "img_norm_std",
)
_VOXEL_KEYS = ("voxels", "voxel_coords", "num_points")


def _tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    arr = np.asarray(x)
    if arr.dtype.kind in "US" or arr.dtype == object:
        raise DataError(f"multimodal_collate: cannot make a tensor of {arr.dtype} values")
    return torch.from_numpy(np.ascontiguousarray(arr))


def _stack(key: str, values: list) -> torch.Tensor:
    ts = [_tensor(v) for v in values]
    shapes = {tuple(t.shape) for t in ts}
    if len(shapes) != 1:
        raise DataError(f"multimodal_collate: {key!r} must have one shape across the batch to be stacked, got "
                        f"{sorted(shapes)}")
    return torch.stack(ts)


@FUNCTIONS.register_module()
def multimodal_collate(items: Sequence[Mapping]) -> dict:
    """Collate multi-modal sample dicts into a batch (keys documented in :mod:`nsmae.pipelines`).

    - ``img`` (N, H, W, 3) per sample -> (B, N, 3, H, W) float32;
    - matrices, depth targets, normalisation constants: stacked (B, ...);
    - ``points``, ``gt_bboxes_3d``, ``gt_labels_3d``: lists of B tensors;
    - ``voxels`` / ``num_points`` concatenated over the batch, ``voxel_coords``
      (V, 3) -> (V, 4) ``(b, z, y, x)`` with the sample's batch index;
    - ``gt_masks_bev``: stacked (B, C, Y, X); when only some samples have a map
      the others get zeros and ``gt_masks_bev_valid`` (B,) bool says which are
      real (when no sample has one, the key is absent);
    - ``sample_idx`` (B,) int64 tensor; ``sample_token`` and every other value:
      :func:`default_collate`'s rule (equal-shape arrays stacked,
      else a list).
    """
    if not items:
        raise DataError("multimodal_collate got an empty list of items")
    keys = list(items[0])
    for i, it in enumerate(items[1:], 1):
        if set(it) - {"gt_masks_bev", "map_bev_range", "map_resolution"} != \
                set(keys) - {"gt_masks_bev", "map_bev_range", "map_resolution"}:
            raise DataError(f"multimodal_collate: items of one batch have different keys: item 0 has "
                            f"{sorted(keys)}, item {i} has {sorted(it)}")
    for it in items[1:]:
        keys += [k for k in it if k not in keys]
    batch: dict = {}
    for key in keys:
        if key in ("gt_masks_bev", "voxel_coords", "num_points"):
            continue
        values = [it.get(key) for it in items]
        if key == "img":
            img = _stack("img", values)  # (B, N, H, W, 3)
            batch["img"] = img.permute(0, 1, 4, 2, 3).contiguous().float()  # (B, N, 3, H, W)
        elif key in _LIST_TENSOR_KEYS:
            batch[key] = [_tensor(v) for v in values]
        elif key in _LIST_KEYS:
            batch[key] = list(values)
        elif key in _STACK_KEYS:
            batch[key] = _stack(key, values)
        elif key == "voxels":
            batch["voxels"] = torch.cat([_tensor(v) for v in values])  # (V, K, F)
            batch["num_points"] = torch.cat([_tensor(it["num_points"]) for it in items])  # (V,)
            coords = []
            for b, it in enumerate(items):
                c = _tensor(it["voxel_coords"]).long()
                coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.long), c], dim=1))
            batch["voxel_coords"] = torch.cat(coords)  # (V, 4) b, z, y, x
        elif key in ("sample_idx",):
            batch[key] = torch.tensor([int(v) for v in values], dtype=torch.long)
        else:
            batch[key] = default_collate([{key: v} for v in values])[key]
    masks = [it.get("gt_masks_bev") for it in items]
    present = [m is not None for m in masks]
    if any(present):
        ref = _tensor(next(m for m in masks if m is not None))
        filled = [_tensor(m) if m is not None else torch.zeros_like(ref) for m in masks]
        batch["gt_masks_bev"] = _stack("gt_masks_bev", filled)  # (B, C, Y, X)
        if not all(present):
            batch["gt_masks_bev_valid"] = torch.tensor(present, dtype=torch.bool)
    return batch
