"""Load a trained model and a sample batch from a config, and render what a pre-trainer sees.

The loading half of the tools (``data_tools/visualize_render.py``, ``data_tools/depth_vs_mask_ratio.py``) and
of notebooks: :func:`load_config` (a file or a loaded config, with ``--cfg-options`` overrides),
:func:`load_model` / :func:`load_pretrainer` (build with :func:`nsmae.apis.builders.build_model`, so with the
config's geometry and classes, then a strict checkpoint load), :func:`load_sample_batch` (a dataset item of a
split through that split's pipeline and collate function). :func:`collect_render` runs an
``NSMAEPretrainer``'s render on a batch and reduces one sample to the NumPy *record* that the figures of
:mod:`nsmae.visualization.render` draw; :func:`visualize_render` does all of it and writes the figures.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nsmae import register_all_modules
from nsmae.apis.builders import build_dataset, build_model
from nsmae.config import Config, parse_cfg_options
from nsmae.datasets.collate import build_collate
from nsmae.datasets.mcap import Ros2McapWriter
from nsmae.errors import ConfigError, DataError
from nsmae.models.maskers.base import check_ratio
from nsmae.models.pretrainers.nsmae import NSMAEPretrainer
from nsmae.models.renderers.targets import make_color_target
from nsmae.registry import MODELS
from nsmae.runner.checkpoint import load_weights
from nsmae.structures import to_numpy
from nsmae.visualization.render import plot_rays, plot_render_bev, plot_render_cameras, save_figure

__all__ = ["load_config", "load_model", "load_pretrainer", "load_sample_batch", "collect_render",
           "visualize_render"]

_SPLITS = ("train", "val", "test")


def load_config(config: str | os.PathLike | Config, cfg_options: Sequence[str] | Mapping | None = None) -> Config:
    """``config`` (a file, or a loaded :class:`~nsmae.config.Config`) with ``cfg_options`` merged in.

    ``cfg_options``: ``--cfg-options`` style ``['a.b=1', ...]`` overrides, or their parsed dict.
    """
    cfg = config if isinstance(config, Config) else Config.fromfile(config)
    if cfg_options:
        opts = parse_cfg_options(cfg_options) if not isinstance(cfg_options, Mapping) else dict(cfg_options)
        cfg.merge_from_dict(opts)
    return cfg


def load_model(
    config: str | os.PathLike | Config,
    checkpoint: str | os.PathLike | None,
    cfg_options: Sequence[str] | Mapping | None = None,
    device: str | torch.device = "cpu",
) -> tuple[nn.Module, Config]:
    """Build a config's ``model`` and load ``checkpoint`` into it (strict: every key must fit).

    Args:
        config: a config file or a loaded :class:`~nsmae.config.Config`.
        checkpoint: a checkpoint of that model (a runner ``epoch_N.pth`` / ``best_*.pth``), or None to keep
            the fresh initialisation.
        cfg_options: ``--cfg-options`` style overrides (see :func:`load_config`).
        device: where the model lives.

    Returns:
        ``(model in eval mode, the merged config)``. A missing, unreadable or mismatching checkpoint is a
        ``CheckpointError``.
    """
    register_all_modules()
    cfg = load_config(config, cfg_options)
    model = build_model(cfg).to(device)
    if checkpoint is not None:
        load_weights(model, checkpoint, strict=True)
    return model.eval(), cfg


def load_pretrainer(
    config: str | os.PathLike | Config,
    checkpoint: str | os.PathLike | None,
    cfg_options: Sequence[str] | Mapping | None = None,
    device: str | torch.device = "cpu",
) -> tuple[NSMAEPretrainer, Config]:
    """:func:`load_model` for a config whose model is an ``NSMAEPretrainer`` (what the render figures draw).

    A config whose model is anything else is a :class:`ConfigError` (checked before anything is built).
    """
    register_all_modules()
    cfg = load_config(config, cfg_options)
    where = cfg.filename or "<config>"
    model_cfg = cfg.get("model")
    if not isinstance(model_cfg, Mapping) or "type" not in model_cfg:
        raise ConfigError(f"{where}: no model dict(type=...) to build; the render visualiser needs an NSMAEPretrainer")
    cls = MODELS.get(model_cfg["type"]) if isinstance(model_cfg["type"], str) else model_cfg["type"]
    if not (isinstance(cls, type) and issubclass(cls, NSMAEPretrainer)):
        raise ConfigError(
            f"{where}: model.type is {model_cfg['type']!r}, not an NSMAEPretrainer; the render visualiser draws "
            f"what a pre-training config's render heads produce (e.g. configs/nsmae/*_pretrain_*.py)"
        )
    return load_model(cfg, checkpoint, device=device)


def load_sample_batch(cfg: Config, index: int = 0, split: str = "val") -> dict:
    """The batch (of one sample) that the ``<split>_dataloader`` would give for dataset item ``index``.

    The dataset (built with the config's geometry and classes), its pipeline and the collate function come
    from the config's ``<split>_dataloader`` (train items go through the train-time augmentations).
    """
    if split not in _SPLITS:
        raise ConfigError(f"split must be 'train', 'val' or 'test', got {split!r}")
    key = f"{split}_dataloader"
    loader_cfg = cfg.get(key)
    if not isinstance(loader_cfg, Mapping) or "dataset" not in loader_cfg:
        raise ConfigError(f"{cfg.filename or '<config>'}: no {key}.dataset to take the sample from")
    dataset = build_dataset(cfg, split)
    if not -len(dataset) <= index < len(dataset):
        raise DataError(f"{key}.dataset has {len(dataset)} samples; index {index} is out of range")
    collate = build_collate(loader_cfg.get("collate_fn"), f"{key}.collate_fn")
    return collate([dataset[index % len(dataset)]])


def _to_device(obj: Any, device: torch.device) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, Mapping):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


def _f32(x: torch.Tensor) -> np.ndarray:
    return to_numpy(x, np.float32)


def _footprint(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, h, w) 0/1 map -> (N, H', W'): the fraction of each render pixel's footprint it covers."""
    m = mask.float().unsqueeze(1)  # (N, 1, h, w)
    h, w = m.shape[-2:]
    if h % size[0] == 0 and w % size[1] == 0:
        return F.avg_pool2d(m, (h // size[0], w // size[1]))[:, 0]
    if size[0] % h == 0 and size[1] % w == 0:
        return F.interpolate(m, size=size, mode="nearest")[:, 0]
    return F.interpolate(m, size=size, mode="area")[:, 0]


@torch.no_grad()
def collect_render(
    model: NSMAEPretrainer,
    batch: Mapping,
    sample: int = 0,
    mask: bool = True,
    mask_ratio: float | None = None,
    seed: int | None = 0,
) -> dict[str, Any]:
    """Render ``batch`` with ``model`` (eval mode) and keep sample ``sample`` as NumPy arrays.

    Args:
        model: an NSMAEPretrainer.
        batch: a collated batch (e.g. from :func:`load_sample_batch`).
        sample: which sample of the batch to keep.
        mask: apply the model's maskers (the pre-training input); False: render the clean input.
        mask_ratio: override the IMAGE masker's ratio for this render (the paper's Fig. 4 (b) / Fig. 5).
        seed: seed of the global RNG the maskers draw from (None: leave the RNG alone).

    Returns:
        The record (arrays are float32 unless noted; N cameras, render grid H' x W', D depth
        samples, BEV grid Y x X):

        - ``sample_token``, ``cam_names`` (N,), ``mask_ratio`` (image, or None), ``voxel_mask_ratio``;
        - PER (when the model has a ``per`` head): ``input_img`` / ``masked_img`` (N, H, W, 3) in
          [0, 1] (the masked input de-normalised; equal to ``input_img`` without image masking),
          ``img_mask`` (N, H/s, W/s) bool or None, ``ray_masked`` (N, H', W') fraction of each
          ray's footprint that was masked, ``color_pred`` / ``color_target`` (N, H', W', 3),
          ``depth_pred`` / ``depth_target`` (N, H', W') metres, ``depth_valid`` (N, H', W') bool,
          ``acc`` (N, H', W'), ``sigma`` / ``transmittance`` / ``weights`` (N, D, H', W'),
          ``sample_depths`` / ``deltas`` (D,) metres, ``dbound`` [d_min, d_max, step],
          ``depth_probs`` (N, D, h, w) the view transform's depth distribution on its feature grid;
        - BEV (with a ``bev`` head): ``bev_depth_pred`` / ``bev_depth_target`` / ``bev_acc`` (Y, X),
          ``bev_valid`` (Y, X) bool, ``point_cloud_range`` (6,);
        - ``points`` (P, 3) the sample's lidar points, ``kept_points`` (P', 3) the points of the
          voxels the encoder saw (all points without a voxel masker).
    """
    model.eval()
    device = next(model.parameters()).device
    batch = _to_device(dict(batch), device)
    n_batch = int(batch["img"].shape[0]) if "img" in batch else len(batch["points"])
    if not 0 <= sample < n_batch:
        raise DataError(f"collect_render: sample {sample} is out of range for a batch of {n_batch}")
    img_masker = model.maskers["img"] if "img" in model.maskers else None
    old_ratio = img_masker.ratio if img_masker is not None else None
    if mask_ratio is not None:
        if img_masker is None:
            raise ConfigError("collect_render: mask_ratio is set but the model has no image masker (maskers.img)")
        img_masker.ratio = check_ratio(mask_ratio, "collect_render", "mask_ratio")
    try:
        if seed is not None:
            torch.manual_seed(seed)
        out = model.render(batch, mask=mask)
    finally:
        if img_masker is not None:
            img_masker.ratio = old_ratio
    masks = out["masks"]
    rec: dict[str, Any] = {
        "sample_token": str(batch["sample_token"][sample]) if "sample_token" in batch else str(sample),
        "mask_ratio": (img_masker.ratio if mask_ratio is None else float(mask_ratio))
        if (mask and img_masker is not None) else None,
        "voxel_mask_ratio": float(model.maskers["voxel"].ratio) if (mask and "voxel" in model.maskers) else None,
    }
    names = batch.get("cam_names")
    if "per" in out:
        per = out["per"]
        if per["ray_index"] is not None:  # only in training; eval renders every ray
            raise DataError("collect_render: the perspective head rendered a ray subset; call it in eval mode")
        grid = tuple(per["depth"].shape[-2:])
        mean, std = batch["img_norm_mean"], batch["img_norm_std"]
        img = batch["img"]
        masked = out["masked_img"] if out["masked_img"] is not None else img
        rec["cam_names"] = list(names[sample]) if names is not None else [str(i) for i in range(img.shape[1])]
        rec["input_img"] = _f32(make_color_target(img, mean, std)[sample].permute(0, 2, 3, 1))  # (N, H, W, 3)
        rec["masked_img"] = _f32(make_color_target(masked, mean, std)[sample].permute(0, 2, 3, 1))
        img_mask = masks.get("img")
        rec["img_mask"] = to_numpy(img_mask[sample], bool) if img_mask is not None else None
        rec["ray_masked"] = _f32(_footprint(img_mask[sample], grid)) if img_mask is not None else \
            np.zeros((img.shape[1], *grid), np.float32)
        rec["color_pred"] = _f32(per["rendered"][sample, :, :3].permute(0, 2, 3, 1))  # (N, H', W', 3): RGB first
        rec["color_target"] = _f32(make_color_target(img, mean, std, size=grid)[sample].permute(0, 2, 3, 1))
        rec["depth_pred"] = _f32(per["depth"][sample])
        rec["acc"] = _f32(per["acc"][sample])
        for key in ("sigma", "transmittance", "weights"):
            rec[key] = _f32(per[key][sample])  # (N, D, H', W')
        head = model.render_heads["per"]
        rec["sample_depths"] = _f32(head.sample_depths)
        rec["deltas"] = _f32(head.sample_deltas)
        rec["dbound"] = list(head.dbound)
        if "depth_probs" in out["embedding"]:
            rec["depth_probs"] = _f32(out["embedding"]["depth_probs"][sample])  # (N, D, h, w) feature grid
        if "depth_per_target" in batch:
            target = batch["depth_per_target"][sample]
            valid = batch["depth_per_valid"][sample] if "depth_per_valid" in batch else target > 0
            if tuple(target.shape[-2:]) != grid:
                raise DataError(
                    f"collect_render: depth_per_target is {tuple(target.shape)} but the render grid is {grid}; "
                    f"set MakeDepthTargets' downsample so that the two agree"
                )
            rec["depth_target"], rec["depth_valid"] = _f32(target), to_numpy(valid, bool)
    if "bev" in out:
        bev = out["bev"]
        rec["bev_depth_pred"] = _f32(bev["depth"][sample])
        rec["bev_acc"] = _f32(bev["acc"][sample])
        rec["point_cloud_range"] = np.asarray(model.render_heads["bev"].point_cloud_range, np.float32)
        if "depth_bev_target" in batch:
            target = batch["depth_bev_target"][sample]
            valid = batch["depth_bev_valid"][sample] if "depth_bev_valid" in batch else target >= 0
            rec["bev_depth_target"], rec["bev_valid"] = _f32(target), to_numpy(valid, bool)
    if "points" in batch:
        rec["points"] = _f32(batch["points"][sample][:, :3])
        rec["kept_points"] = rec["points"]
        if "voxel" in masks and "voxels" in batch:
            of_sample = batch["voxel_coords"][:, 0] == sample
            keep = of_sample & ~masks["voxel"]
            vox, num = batch["voxels"][keep], batch["num_points"][keep]  # (V', K, F), (V',)
            filled = torch.arange(vox.shape[1], device=vox.device) < num[:, None]  # (V', K)
            rec["kept_points"] = _f32(vox[filled][:, :3])
    return rec


def visualize_render(
    config: str | os.PathLike | Config,
    checkpoint: str | os.PathLike | None,
    out_dir: str | os.PathLike,
    index: int = 0,
    split: str = "val",
    cfg_options: Sequence[str] | Mapping | None = None,
    mask_ratio: float | None = None,
    mask: bool = True,
    num_rays: int = 4,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, Path]:
    """Build, load, render sample ``index`` of ``split`` and write the three figures into ``out_dir``.

    Returns ``{'cameras': .../render_cameras.png, 'bev': .../render_bev.png, 'rays': .../rays.png}``
    (a figure whose render head the model lacks is skipped).
    """
    model, cfg = load_pretrainer(config, checkpoint, cfg_options, device)
    batch = load_sample_batch(cfg, index, split)
    record = collect_render(model, batch, mask=mask, mask_ratio=mask_ratio, seed=seed)
    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    if "color_pred" in record:
        written["cameras"] = save_figure(plot_render_cameras(record), out_dir / "render_cameras.png")
        written["rays"] = save_figure(plot_rays(record, num_rays), out_dir / "rays.png")
    if "bev_depth_pred" in record:
        written["bev"] = save_figure(plot_render_bev(record), out_dir / "render_bev.png")
    if not written:
        raise DataError("visualize_render: the model renders neither a perspective nor a BEV view")
    return written


def _png(rgb01: np.ndarray) -> bytes:
    img = np.ascontiguousarray((np.clip(rgb01, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)[..., ::-1])  # BGR
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise DataError("render_to_mcap: PNG encoding failed")
    return data.tobytes()


def _depth_png(depth: np.ndarray, max_depth: float) -> bytes:
    """A depth map (m) as a turbo-coloured PNG, near = blue, ``max_depth`` and beyond = red."""
    scaled = np.clip(np.nan_to_num(depth, nan=0.0) / max(max_depth, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap((scaled * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_TURBO)
    ok, data = cv2.imencode(".png", bgr)
    if not ok:
        raise DataError("render_to_mcap: PNG encoding failed")
    return data.tobytes()


def render_to_mcap(model: NSMAEPretrainer, cfg: Config, out: str | os.PathLike, indices: Sequence[int],
                   split: str = "val", mask: bool = True, seed: int = 0) -> dict:
    """Write what ``model`` renders for dataset items ``indices`` as ROS 2 image topics, for Foxglove.

    Per camera ``/render/<CAM>/color/compressed`` (rendered colour) and ``/render/<CAM>/depth/compressed``
    (rendered perspective depth, turbo-coloured up to the depth bins' far end), and ``/render/bev_depth/compressed``
    (BEV depth below the top of the range), PNG ``sensor_msgs/CompressedImage`` at each sample's lidar stamp (its
    index in seconds where the dataset has none), frame = the camera name (``LIDAR_TOP`` for BEV). Returns
    ``{"samples", "topics", "path"}``.
    """
    topics: set[str] = set()
    with Ros2McapWriter(out) as w:
        for n, index in enumerate(indices):
            batch = load_sample_batch(cfg, int(index), split)
            rec = collect_render(model, batch, mask=mask, seed=seed + n)
            stamp = float(batch["timestamp"][0]) if "timestamp" in batch else float(index)
            t = int(round(max(stamp, 0.0) * 1e9)) or int(index + 1) * 10 ** 9
            if "color_pred" in rec:
                far = float(rec["dbound"][1])
                for c, cam in enumerate(rec["cam_names"]):
                    for kind, data in (("color", _png(rec["color_pred"][c])),
                                       ("depth", _depth_png(rec["depth_pred"][c], far))):
                        topic = f"/render/{cam}/{kind}/compressed"
                        w.compressed_image(topic, t, str(cam), data, "png")
                        topics.add(topic)
            if "bev_depth_pred" in rec:
                pcr = rec["point_cloud_range"]
                # rows along y with y up, as one looks at a map
                w.compressed_image("/render/bev_depth/compressed", t, "LIDAR_TOP",
                                   _depth_png(rec["bev_depth_pred"][::-1], float(pcr[5] - pcr[2])), "png")
                topics.add("/render/bev_depth/compressed")
    if not topics:
        raise DataError("render_to_mcap: the model renders neither a perspective nor a BEV view")
    return {"samples": len(indices), "topics": sorted(topics), "path": str(out)}
