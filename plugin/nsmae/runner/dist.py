"""Distributed helpers over ``torch.distributed`` (launched by ``torchrun``).

Everything here degrades to the single-process case when no process group is
initialised, so the runner never branches on ``--launcher`` itself.
"""

from __future__ import annotations

import datetime
import os
import re
from collections.abc import Mapping
from typing import Any

import torch
import torch.distributed as dist

from nsmae.errors import ConfigError


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def get_rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def get_world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main_process() -> bool:
    return get_rank() == 0


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def init_dist(launcher: str, backend: str | None = None, timeout_s: int = 1800) -> torch.device:
    """Initialise the process group for ``launcher`` and return this rank's device.

    ``launcher='none'`` runs in one process (CUDA device 0 when available).
    ``launcher='pytorch'`` reads the environment ``torchrun`` sets (RANK,
    WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT) -- or, in a task that
    SLURM's ``srun`` started without torchrun, derives it from SLURM's (see
    :func:`slurm_env`); the backend is nccl when CUDA is available and gloo
    otherwise, unless ``backend`` says otherwise.
    """
    if launcher == "none":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if launcher != "pytorch":
        raise ConfigError(f"--launcher must be 'none' or 'pytorch', got {launcher!r}")
    if "RANK" not in os.environ and "SLURM_PROCID" in os.environ:
        os.environ.update(slurm_env(os.environ))  # srun started one task per process: torchrun's variables from it
    missing = [k for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise ConfigError(
            f"--launcher pytorch expects the environment torchrun sets, but {', '.join(missing)} "
            f"{'is' if len(missing) == 1 else 'are'} not set. Start with "
            f"`torchrun --nproc_per_node N train.py CONFIG --launcher pytorch`."
        )
    local_rank = int(os.environ["LOCAL_RANK"])
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    backend = backend or ("nccl" if device.type == "cuda" else "gloo")
    if not is_distributed():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return device


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list: ``'gpu[03-05,09],cpu1'`` -> ``'gpu03'`` (what ``scontrol show
    hostnames`` prints first, without needing scontrol on the compute node)."""
    m = re.match(r"\s*([^,\[\s]+)(?:\[([^\]]+)\])?", nodelist or "")
    if not m:
        raise ConfigError(f"cannot read a host from the SLURM node list {nodelist!r}")
    prefix, ranges = m.group(1), m.group(2)
    return prefix + ranges.split(",")[0].split("-")[0] if ranges else prefix


def slurm_env(env: Mapping[str, str]) -> dict[str, str]:
    """torchrun's variables from an ``srun`` task's: RANK = SLURM_PROCID, WORLD_SIZE = SLURM_NTASKS,
    LOCAL_RANK = SLURM_LOCALID, MASTER_ADDR = the first host of the step's (or job's) node list unless set,
    MASTER_PORT = 20000 + SLURM_JOB_ID mod 20000 unless set (two jobs sharing a node get different ports)."""
    missing = [k for k in ("SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID") if k not in env]
    if missing:
        raise ConfigError(f"a SLURM task without {', '.join(missing)}: start it with srun (one task per process), "
                          f"or use torchrun")
    nodes = env.get("SLURM_STEP_NODELIST") or env.get("SLURM_JOB_NODELIST") or env.get("SLURM_NODELIST")
    if "MASTER_ADDR" not in env and not nodes:
        raise ConfigError("a SLURM task with neither MASTER_ADDR nor SLURM_JOB_NODELIST: set MASTER_ADDR")
    return {
        "RANK": env["SLURM_PROCID"], "WORLD_SIZE": env["SLURM_NTASKS"], "LOCAL_RANK": env["SLURM_LOCALID"],
        "MASTER_ADDR": env.get("MASTER_ADDR") or first_host(nodes),
        "MASTER_PORT": env.get("MASTER_PORT") or str(20000 + int(env.get("SLURM_JOB_ID", "0")) % 20000),
    }


def destroy_dist() -> None:
    if is_distributed():
        dist.destroy_process_group()


def all_gather_object(obj: Any) -> list[Any]:
    """Objects of every rank, in rank order (``[obj]`` in one process)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """``obj`` of rank ``src`` on every rank."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_reduce_mean(values: dict[str, float], device: torch.device) -> dict[str, float]:
    """Mean of scalar logs over ranks (for logging only; gradients are averaged by DDP)."""
    if not is_distributed() or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    t /= get_world_size()
    return dict(zip(keys, t.tolist()))
