"""What an embedding was trained to read, from its config; and the check that a fine-tune reads the same.

``input_metadata(cfg)`` collects, from a training config, what the embedding's weights assume about their
inputs: the modalities, the geometry (range, voxel size), the lidar frame and point features (the loaded
columns, the intensity range the model sees, the time-lag column), the image size and
normalisation. The runner writes it
into every checkpoint (``meta.inputs``) and the embedding exports carry it; when a fine-tune loads an export
(``load_from``), :func:`compare_inputs` names every difference and the runner refuses the load
(``load_cfg = dict(check_inputs=False)`` loads anyway, for a user who means it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["input_metadata", "compare_inputs"]


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _dataset(cfg: Mapping) -> Mapping:
    ds = (cfg.get("train_dataloader") or {}).get("dataset") or {}
    while isinstance(ds, Mapping) and "dataset" in ds and "pipeline" not in ds:  # dataset wrappers
        ds = ds["dataset"]
    return ds if isinstance(ds, Mapping) else {}


def _step(pipeline, kind: str) -> Mapping | None:
    for s in pipeline or ():
        if isinstance(s, Mapping) and s.get("type") == kind:
            return s
    return None


def _seen_range(normalize: bool, raw) -> list | None:
    """The intensity range the model sees: [0, 1] when normalised, else the raw range (None: unknown)."""
    if normalize:
        return [0.0, 1.0]
    return None if raw is None else [float(v) for v in raw]


def input_metadata(cfg: Mapping, dataset: Any = None) -> dict:
    """The inputs an embedding trained with ``cfg`` reads (JSON-able; absent parts are left out; None: unknown).

    ``dataset``: the built training dataset, whose infos' ``metainfo.intensity_range`` says the raw intensity
    scale of an info dataset (unknown from the config alone).
    """
    model = cfg.get("model") or {}
    det = model.get("detector", model) if model.get("type") == "NSMAEPretrainer" else model
    emb = det.get("embedding") or {}
    modalities = [m for m, key in (("camera", "img_backbone"), ("lidar", "pts_middle_encoder")) if emb.get(key)]
    out: dict[str, Any] = {"modalities": modalities}
    geo = cfg.get("geometry")
    if geo:
        out["geometry"] = {k: _plain(geo[k]) for k in ("point_cloud_range", "voxel_size") if k in geo}
    ds = _dataset(cfg)
    pipeline = ds.get("pipeline") or cfg.get("train_pipeline")
    if "lidar" in modalities:
        lidar: dict[str, Any] = {}
        if ds.get("type") == "McapDataset":
            lc = ds.get("lidar") or {}
            lc = {"topic": lc} if isinstance(lc, str) else lc
            lidar["frame"] = lc.get("frame")  # None: the messages' frame_id
            lidar["features"] = _plain(lc.get("features", ["x", "y", "z", "intensity"]))
            lidar["intensity"] = _seen_range(bool(lc.get("normalize_intensity", False)),
                                             lc.get("intensity_range", (0.0, 255.0)))
            lidar["time_lag"] = bool(lc.get("time_lag", False))
        else:
            lp = _step(pipeline, "LoadPoints") or {}
            meta = getattr(dataset, "metainfo", None) or {}
            lidar["frame"] = None  # the infos' lidar frame: no name to compare
            lidar["use_dims"] = _plain(lp.get("use_dims"))
            lidar["intensity"] = _seen_range(bool(lp.get("normalize_intensity", False)), meta.get("intensity_range"))
            lidar["time_lag"] = bool(lp.get("time_lag", True))
        out["lidar"] = lidar
    if "camera" in modalities:
        aug, norm = _step(pipeline, "ImageAug3D") or {}, _step(pipeline, "NormalizeImages") or {}
        out["images"] = {"size": _plain(aug.get("final_dim")), "mean": _plain(norm.get("mean")),
                         "std": _plain(norm.get("std"))}
    return out


def _diff(a: Any, b: Any, path: str, out: list[str]) -> None:
    if a is None or b is None:  # unknown on one side: nothing to compare
        return
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for k in sorted(set(a) & set(b)):
            _diff(a[k], b[k], f"{path}.{k}" if path else k, out)
        return
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if abs(float(a) - float(b)) > 1e-9 * max(1.0, abs(float(a))):
            out.append(f"{path}: {a!r} vs {b!r}")
        return
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", out)
        return
    if a != b:
        out.append(f"{path}: {a!r} vs {b!r}")


def compare_inputs(trained: Mapping, model: Mapping) -> list[str]:
    """The differences between an export's ``inputs`` and the loading config's, ``'key: export vs config'``.

    Only what both record is compared; a modality the export has and the model lacks (a lidar-only fine-tune
    of a camera + lidar pre-training) is not a difference, since those weights simply go unused.
    """
    a, b = dict(trained), dict(model)
    out: list[str] = []
    shared = [m for m in b.get("modalities", []) if m in a.get("modalities", [])]
    if b.get("modalities") and not shared:
        out.append(f"modalities: {a.get('modalities')!r} vs {b.get('modalities')!r}")
    for key in ("geometry", *(("lidar",) if "lidar" in shared else ()), *(("images",) if "camera" in shared else ())):
        if key in a and key in b:
            _diff(a[key], b[key], key, out)
    return out
