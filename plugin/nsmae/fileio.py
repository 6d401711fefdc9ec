"""Atomic file writes: a reader (or a crash) sees the old file or the whole new one, never a part.

Every output nsmae writes (checkpoints, configs, metrics, predictions, label
files) goes through :func:`atomic_open`: the data goes to a temporary file in
the same directory, is flushed and fsync'ed, then renamed over the target
(``os.replace`` is atomic on POSIX) and the directory entry is fsync'ed.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def _replace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """``os.replace``; its own function so that tests can inject a crash between write and rename."""
    os.replace(src, dst)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_dir(directory: str | os.PathLike) -> None:
    """Persist a directory entry (after a rename); silently skipped where the OS does not allow it."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO]:
    """``with atomic_open(path, 'w') as f: ...`` writes ``path`` atomically; on error the target is untouched."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open supports modes 'w' and 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600 files; outputs get the usual umask-derived mode
    try:
        with os.fdopen(fd, mode, encoding=None if mode == "wb" else encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def json_safe(obj: Any) -> Any:
    """``obj`` with tensors / arrays as lists and non-finite floats as None (JSON has no NaN)."""
    import numpy as np  # local: keep this module importable without the heavy stack
    import torch

    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().tolist()
    elif isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def npz_bytes(**arrays: Any) -> bytes:
    """The bytes of an ``np.savez_compressed`` archive of ``arrays``, with fixed zip timestamps.

    The same arrays give the same bytes on every run (``savez_compressed`` stamps each member with the
    current time), so written rasters can be compared by hash. Members are opened with
    ``force_zip64=True``: a member written through ``ZipFile.open`` has no size known in advance, and
    without zip64 headers the stream raises ``RuntimeError`` once a member passes 2 GiB (a large map
    raster can); ``np.load`` reads both forms. This was the synthetic writer's copy; the nuScenes
    converter's copy lacked the flag.
    """
    import numpy as np  # local: keep this module importable without the heavy stack

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> None:
    """Write ``json_safe(obj)`` as JSON atomically (NaN and inf become null)."""
    atomic_write_text(path, json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n")


# --------------------------------------------------------------------------- checkpoints with a checksum
#: where a checkpoint's checksum lives: ``obj["meta"][CHECKSUM_KEY] = {"sha256": <hex digest of the payload>}``
CHECKSUM_KEY = "checksum"


def _feed(h, obj: Any) -> None:
    """Hash ``obj`` canonically: tensors by dtype, shape and bytes; mappings in sorted key order."""
    import torch

    if isinstance(obj, torch.Tensor):
        t = obj.detach()
        if t.layout != torch.strided:
            t = t.to_dense()
        t = t.cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)};".encode())
        if t.numel():
            h.update(memoryview(t.view(torch.uint8).numpy()))
    elif isinstance(obj, dict):
        h.update(b"{%d;" % len(obj))
        for k in sorted(obj, key=lambda k: (type(k).__name__, repr(k))):
            _feed(h, k)
            _feed(h, obj[k])
        h.update(b"}")
    elif isinstance(obj, list | tuple):
        h.update(b"[%d;" % len(obj))  # a list and a tuple hash alike: containers may change kind on a round trip
        for v in obj:
            _feed(h, v)
        h.update(b"]")
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def payload_digest(obj: dict) -> str:
    """SHA-256 of a checkpoint dict's content, its own checksum entry left out."""
    import hashlib

    h = hashlib.sha256()
    meta = obj.get("meta")
    if isinstance(meta, dict) and CHECKSUM_KEY in meta:
        obj = {**obj, "meta": {k: v for k, v in meta.items() if k != CHECKSUM_KEY}}
    _feed(h, obj)
    return h.hexdigest()


def atomic_torch_save(obj: Any, path: str | os.PathLike, checksum: bool = True) -> None:
    """``torch.save`` to ``path`` atomically; a dict gets ``meta.checksum`` (see :func:`verify_checksum`).

    The checksum is SHA-256 over the tensors' bytes and the plain values, so a flipped byte anywhere in the
    payload (which ``torch.load`` itself does not notice: its zip reader skips the CRC) is caught on load.
    """
    import torch

    if checksum and isinstance(obj, dict):
        meta = dict(obj.get("meta") or {})
        meta.pop(CHECKSUM_KEY, None)
        obj = {**obj, "meta": meta}
        meta[CHECKSUM_KEY] = {"sha256": payload_digest(obj)}
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def verify_checksum(obj: Any, path: str | os.PathLike) -> bool:
    """Check a loaded checkpoint against its ``meta.checksum``; False when it carries none (older files).

    Raises :class:`~nsmae.errors.CheckpointError` naming ``path`` on a mismatch.
    """
    from nsmae.errors import CheckpointError

    meta = obj.get("meta") if isinstance(obj, dict) else None
    entry = meta.get(CHECKSUM_KEY) if isinstance(meta, dict) else None
    if entry is None:
        return False
    want = entry.get("sha256") if isinstance(entry, dict) else None
    if not isinstance(want, str):
        raise CheckpointError(f"checkpoint {path}: meta.{CHECKSUM_KEY} is {entry!r}, expected {{'sha256': <hex>}}")
    got = payload_digest(obj)
    if got != want:
        raise CheckpointError(
            f"checkpoint {path} is corrupted: the SHA-256 of its content is {got[:16]}..., its meta records "
            f"{want[:16]}... (bytes changed after it was written: a disk, copy or transfer error). Use another "
            f"checkpoint (train.py --resume falls back to the newest intact one in the work dir)"
        )
    return True
