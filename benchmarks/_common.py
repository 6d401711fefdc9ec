"""What the kernel benchmarks share: the ``--device`` / ``--json`` options, CUDA synchronisation around the
timings, the peak allocated CUDA memory, and the JSON file they write (atomically: a reader never sees half).

Not a benchmark itself (the name does not match ``bench_*.py``, so ``make bench`` skips it).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import torch


def add_device_json_args(parser: argparse.ArgumentParser, default_device: str = "cpu") -> None:
    parser.add_argument("--device", default=default_device,
                        help=f"torch device to run on: cpu, cuda, cuda:1 ... (default {default_device})")
    parser.add_argument("--json", metavar="FILE", help="also write the results to this JSON file")


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def sync(device) -> None:
    """Wait for the device's queued kernels (a no-op on the CPU), so that a wall-clock reading means something."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def cuda_peak_gb(device) -> float | None:
    """Peak allocated CUDA memory since the last :func:`reset_peak` (GB, 1e9 bytes); None off CUDA."""
    if torch.device(device).type != "cuda":
        return None
    return torch.cuda.max_memory_allocated(device) / 1e9


def cuda_allocated_gb(device) -> float | None:
    if torch.device(device).type != "cuda":
        return None
    return torch.cuda.memory_allocated(device) / 1e9


def device_name(device) -> str:
    device = torch.device(device)
    return torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())


ANCHOR_PACKAGES = ("numpy", "spconv", "nerfacc")  # versions recorded in ``machine["packages"]`` (None: absent)


def _package_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine() -> dict:
    """The machine a benchmark ran on, as ``benchmarks/readme_table.py`` names it in the README: the CPU's model
    name, its cores, the memory, torch and its threads, the Python, the anchor libraries' versions and the date
    (UTC, ISO 8601, when the JSON was written)."""
    try:
        memory_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (OSError, ValueError, AttributeError):
        memory_gib = None
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "memory_gib": memory_gib,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "packages": {name: _package_version(name) for name in ANCHOR_PACKAGES},
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def meta(device) -> dict:
    """Where the numbers come from: the machine, the device, the versions, the command line (``machine``: the
    fields of :func:`machine`)."""
    device = torch.device(device)
    out = {
        "argv": sys.argv,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "device": str(device),
        "device_name": device_name(device),
        "machine": machine(),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        out.update(capability=list(torch.cuda.get_device_capability(device)),
                   device_memory_gb=props.total_memory / 1e9, multiprocessors=props.multi_processor_count)
    return out


def write_json(path: str | os.PathLike | None, benchmark: str, device, args: argparse.Namespace, results) -> None:
    """Write ``{"benchmark", "meta", "args", "results"}`` to ``path`` (nothing when ``path`` is None)."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": benchmark, "meta": meta(device), "args": vars(args), "results": results}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2, default=str)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
