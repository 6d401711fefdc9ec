"""Checkpoints: atomic writes, safe reads, partial loading with a prefix map.

A checkpoint is ``torch.save`` of a plain dict::

    {"meta": {...JSON-able: epoch, iter, seed, config text, metrics..., "checksum": {"sha256": ...}},
     "state_dict": model weights,
     "optimizer": ..., "scheduler": ..., "scaler": ..., "rng": ..., "sampler": ...}

It is always read with ``torch.load(..., weights_only=True)``, so nothing but
tensors and plain containers can come out of it; RNG states are stored as
tensors and lists for that reason. Every load verifies the payload's SHA-256
against ``meta.checksum`` (torch's zip reader does not check its CRCs: flipped
bytes in a tensor would otherwise load as wrong weights).
"""

from __future__ import annotations

import os
import random
import re
import shutil
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nsmae import fileio
from nsmae.errors import CheckpointError
from nsmae.fileio import atomic_torch_save, verify_checksum

__all__ = ["atomic_torch_save", "atomic_link_or_copy", "load_checkpoint_file", "extract_state_dict", "load_weights",
           "find_latest_checkpoint", "list_resume_candidates", "get_rng_state", "set_rng_state"]


def atomic_link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make ``dst`` a hard link to (or, across file systems, a copy of) ``src``, atomically."""
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.link.tmp")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copy2(src, tmp)
    fileio._replace(tmp, dst)
    fileio.fsync_dir(dst.parent)


def load_checkpoint_file(path: str | os.PathLike, map_location: str | torch.device = "cpu",
                         verify: bool = True) -> dict:
    """Read a checkpoint with ``weights_only=True``; a clear :class:`CheckpointError` on any failure.

    ``verify``: check the payload against the checksum it carries (``meta.checksum``, written by
    :func:`~nsmae.fileio.atomic_torch_save`); files without one (older or third-party) load unchecked.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist (or is not a file)")
    if not os.access(path, os.R_OK):
        raise CheckpointError(f"checkpoint {path} is not readable (permissions)")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        size = path.stat().st_size
        raise CheckpointError(
            f"cannot read checkpoint {path} ({size} bytes): it is truncated, corrupted or not a "
            f"torch checkpoint ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        ) from e
    except Exception as e:  # weights_only refuses pickled objects with UnpicklingError
        if not zipfile.is_zipfile(path):  # not torch's zip format: damaged (or something else altogether)
            raise CheckpointError(
                f"cannot read checkpoint {path} ({path.stat().st_size} bytes): it is not a torch zip checkpoint "
                f"(truncated, corrupted, or another kind of file)") from e
        first = str(e).splitlines()[0] if str(e) else ""
        raise CheckpointError(
            f"refusing to load checkpoint {path}: it holds objects other than tensors and plain "
            f"containers, which weights_only=True does not unpickle ({type(e).__name__}: {first})"
        ) from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(obj).__name__}, expected a dict")
    obj = dict(obj)
    if verify:
        verify_checksum(obj, path)
    return obj


def extract_state_dict(ckpt: Mapping, path: str | os.PathLike = "<checkpoint>") -> dict[str, torch.Tensor]:
    """The model weights of a checkpoint: its ``state_dict`` (or ``model``) entry, or the dict itself."""
    for key in ("state_dict", "model"):
        if key in ckpt and isinstance(ckpt[key], Mapping):
            sd = ckpt[key]
            break
    else:
        sd = ckpt
    # A module's get_extra_state() is saved under "<prefix>_extra_state" (NSMAEPretrainer records there which
    # embedding parts were not pre-trained).
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor) and not k.endswith("_extra_state")]
    if bad:
        raise CheckpointError(
            f"checkpoint {path}: no state_dict found (entries such as {bad[:3]} are not tensors)"
        )
    return dict(sd)


def remap_prefixes(state_dict: Mapping[str, torch.Tensor], prefix_map: Mapping[str, str] | None):
    """Rename keys by the first matching source prefix; keys matching none are dropped.

    ``prefix_map={'embedding.': 'embedding.'}`` keeps only the embedding
    network; ``{'': ''}`` or None keeps everything. Returns ``(renamed, dropped_keys)``.
    """
    if not prefix_map:
        return dict(state_dict), []
    # Longest source prefix first, so that 'a.b.' wins over 'a.'.
    rules = sorted(prefix_map.items(), key=lambda kv: -len(kv[0]))
    out, dropped = {}, []
    for k, v in state_dict.items():
        for src, dst in rules:
            if k.startswith(src):
                out[dst + k[len(src):]] = v
                break
        else:
            dropped.append(k)
    return out, dropped


def load_weights(
    model: nn.Module,
    path: str | os.PathLike,
    prefix_map: Mapping[str, str] | None = None,
    strict: bool = False,
    logger=None,
    min_loaded: float | None = None,
) -> dict[str, list[str]]:
    """Load model weights from ``path`` into ``model`` (``load_from``), refusing a file that does not fit.

    Keys are renamed by ``prefix_map`` first (see :func:`remap_prefixes`). What must load:

    - ``min_loaded=None`` (default): every model tensor the file is meant to cover -- the tensors under
      ``prefix_map``'s target prefixes, or, without one, under the top-level modules the file has weights for
      (an embedding export covers ``embedding.*``; a whole detector covers everything) -- except the model's
      task heads (``model.TASK_HEADS``, e.g. ``('heads.',)``: a fine-tune may change the classes) and the parts
      the file's ``meta.not_pretrained`` lists (an NS-MAE export leaves the frozen fuser out on purpose).
    - ``min_loaded=f``: at least that share of all the model's tensors.

    Anything short of it, or nothing loaded at all, is a :class:`CheckpointError` that lists the tensors that
    did not load and the shape mismatches. Returns ``{"missing", "unexpected", "shape_mismatch", "dropped"}``;
    ``strict=True`` also refuses any missing or unexpected key.
    """
    ckpt = load_checkpoint_file(path)
    sd, dropped = remap_prefixes(extract_state_dict(ckpt, path), prefix_map)
    own = model.state_dict()
    bad_shape = {k for k, v in sd.items() if k in own and isinstance(v, torch.Tensor) and own[k].shape != v.shape}
    mismatch = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}" for k in sorted(bad_shape)]
    sd = {k: v for k, v in sd.items() if k not in bad_shape}
    result = model.load_state_dict(sd, strict=False)
    report = {
        "missing": list(result.missing_keys),
        "unexpected": list(result.unexpected_keys),
        "shape_mismatch": mismatch,
        "dropped": dropped,
    }
    loaded = {k for k in sd if k in own}
    if strict and (report["missing"] or report["unexpected"] or mismatch):
        raise CheckpointError(f"load_from {path} (strict): {_summarise(report)}")

    meta = ckpt.get("meta") if isinstance(ckpt.get("meta"), Mapping) else {}
    heads = tuple(getattr(model, "TASK_HEADS", ()))
    skipped = tuple(str(p) for p in (meta.get("not_pretrained") or ()))
    if prefix_map and any(dst for dst in prefix_map.values()):
        covered = tuple(dst for dst in prefix_map.values())
        covers = [k for k in own if k.startswith(covered)]
    else:
        tops = {k.split(".")[0] for k in sd}
        covers = [k for k in own if k.split(".")[0] in tops]
    required = [k for k in covers if not k.startswith(heads) and not (skipped and k.startswith(skipped))]
    not_loaded = [k for k in required if k not in loaded]
    if not loaded:
        problem, not_loaded = f"none of the model's {len(own)} tensors loaded", list(own)
    elif min_loaded is not None:
        share = len(loaded) / max(1, len(own))
        problem = (f"{len(loaded)} of the model's {len(own)} tensors loaded ({share:.0%}), below load_cfg.min_loaded="
                   f"{min_loaded:g}") if share < min_loaded else None
    else:
        problem = (f"{len(not_loaded)} of the {len(required)} tensors it should provide did not load"
                   if not_loaded else None)
    if problem:
        lines = [f"load_from {path} does not fit the model ({type(model).__name__}): {problem}."]
        if not_loaded:
            lines.append("Not loaded: " + _list(not_loaded) + ".")
        if mismatch:
            lines.append("Shape mismatches: " + _list(mismatch) + ".")
        if report["unexpected"]:
            lines.append("In the file but not in the model: " + _list(report["unexpected"]) + ".")
        lines.append("Check that the file was written for this model (a wrapped model's keys may need "
                     "load_cfg.prefix_map, e.g. {'module.': ''}); to load a part on purpose, set "
                     "load_cfg.prefix_map to that part or load_cfg.min_loaded to the share that must load.")
        raise CheckpointError(" ".join(lines))
    if logger is not None:
        logger.info(f"load_from {path}: loaded {len(loaded)}/{len(own)} tensors; {_summarise(report)}")
        if mismatch:
            logger.warning(f"load_from {path}: shape mismatches (kept the model's initial weights): {_list(mismatch)}")
    return report


def _list(keys: list[str], n: int = 8) -> str:
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def _summarise(report: Mapping[str, list[str]]) -> str:
    parts = []
    for name, keys in report.items():
        if keys:
            shown = ", ".join(keys[:5]) + (f", ... ({len(keys)} in all)" if len(keys) > 5 else "")
            parts.append(f"{name}: {shown}")
    return "; ".join(parts) if parts else "every key matched"


# --------------------------------------------------------------------------- RNG


def get_rng_state() -> dict:
    """Python, NumPy and torch RNG states in a form ``weights_only=True`` can read back."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "python": [py_version, list(py_internal), py_gauss],
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    npst = state["numpy"]
    np.random.set_state(
        ("MT19937", npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"], npst["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


_CKPT_RE = re.compile(r"^(epoch|iter)_(\d+)\.pth$")


def find_latest_checkpoint(work_dir: str | os.PathLike) -> Path | None:
    """``latest.pth`` in ``work_dir``, else the newest ``epoch_N.pth`` / ``iter_N.pth`` (the first resume candidate)."""
    candidates = list_resume_candidates(work_dir)
    return candidates[0] if candidates else None


def list_resume_candidates(work_dir: str | os.PathLike) -> list[Path]:
    """The checkpoints ``--resume`` may take, newest first: ``latest.pth``, then ``epoch_N`` / ``iter_N`` files.

    A file that is the same inode as one before it (``latest.pth`` is a hard link to the newest) is listed once.
    ``best_*`` checkpoints are not resume points (they are older than the run's end).
    """
    work_dir = Path(work_dir)
    found = []
    for p in work_dir.glob("*.pth"):
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((p.stat().st_mtime, int(m.group(2)), p))
    ordered = ([work_dir / "latest.pth"] if (work_dir / "latest.pth").is_file() else []) + [
        p for *_, p in sorted(found, reverse=True)]
    out, seen = [], set()
    for p in ordered:
        st = p.stat()
        if (st.st_dev, st.st_ino) not in seen:
            seen.add((st.st_dev, st.st_ino))
            out.append(p)
    return out
