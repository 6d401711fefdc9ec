"""Checkpoints: atomic writes, safe reads, partial loading with a prefix map.

A checkpoint is ``torch.save`` of a plain dict::

    {"meta": {...JSON-able: epoch, iter, seed, config text, metrics...},
     "state_dict": model weights,
     "optimizer": ..., "scheduler": ..., "scaler": ..., "rng": ..., "sampler": ...}

It is always read with ``torch.load(..., weights_only=True)``, so nothing but
tensors and plain containers can come out of it; RNG states are stored as
tensors and lists for that reason.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from nsmae import fileio
from nsmae.errors import CheckpointError


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path`` so that a crash at any moment leaves either the old or the new file."""
    with fileio.atomic_open(path, "wb") as f:
        torch.save(obj, f)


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


def load_checkpoint_file(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint with ``weights_only=True``; a clear :class:`CheckpointError` on any failure."""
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
        raise CheckpointError(
            f"refusing to load checkpoint {path}: it holds objects other than tensors and plain "
            f"containers, which weights_only=True does not unpickle ({type(e).__name__}: {e})"
        ) from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(obj).__name__}, expected a dict")
    return dict(obj)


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
) -> dict[str, list[str]]:
    """Load model weights from ``path`` into ``model`` (``load_from``), reporting what did not fit.

    Keys are renamed by ``prefix_map`` first (see :func:`remap_prefixes`).
    Returns ``{"missing": [...], "unexpected": [...], "shape_mismatch": [...],
    "dropped": [...]}``; with ``strict=True`` any missing, unexpected or
    mismatched key is a :class:`CheckpointError`.
    """
    ckpt = load_checkpoint_file(path)
    sd, dropped = remap_prefixes(extract_state_dict(ckpt, path), prefix_map)
    own = model.state_dict()
    mismatch = [
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in sd.items() if k in own and isinstance(v, torch.Tensor) and own[k].shape != v.shape
    ]
    sd = {k: v for k, v in sd.items() if not (k in own and isinstance(v, torch.Tensor) and own[k].shape != v.shape)}
    result = model.load_state_dict(sd, strict=False)
    report = {
        "missing": list(result.missing_keys),
        "unexpected": list(result.unexpected_keys),
        "shape_mismatch": mismatch,
        "dropped": dropped,
    }
    if strict and (report["missing"] or report["unexpected"] or mismatch):
        raise CheckpointError(f"load_from {path} (strict): {_summarise(report)}")
    if logger is not None:
        loaded = len(sd) - len(report["unexpected"])
        logger.info(f"load_from {path}: loaded {loaded}/{len(own)} tensors; {_summarise(report)}")
    return report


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
    """``latest.pth`` in ``work_dir``, else the highest-numbered ``epoch_N.pth`` / ``iter_N.pth``."""
    work_dir = Path(work_dir)
    latest = work_dir / "latest.pth"
    if latest.is_file():
        return latest
    found = []
    for p in work_dir.glob("*.pth"):
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((p.stat().st_mtime, int(m.group(2)), p))
    return max(found)[2] if found else None
