"""Data loaders: resumable samplers, per-worker seeds and the loader of a ``<split>_dataloader`` config.

Contract: a dataset item is a ``dict``; the config's ``collate_fn`` (a name in
``FUNCTIONS``, default ``default_collate``; the collate functions live in
:mod:`nsmae.datasets.collate`) turns a list of items into the batch dict that
``model.loss`` / ``model.predict`` receive.
"""

from __future__ import annotations

import ctypes
import math
import random
import signal
import sys
from collections.abc import Iterator, Mapping

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from nsmae.datasets.collate import build_collate
from nsmae.errors import ConfigError, DataError
from nsmae.registry import DATASETS
from nsmae.runner.dist import get_rank, get_world_size


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` that can start an epoch part-way, for exact resumption.

    Shuffling depends only on ``(seed, epoch)``, so the permutation of a resumed
    epoch is the one the killed run used; ``set_start(k)`` skips this rank's
    first ``k`` indices (the samples already trained on). In one process it is
    a plain seeded shuffle (``num_replicas=1``). ``num_replicas`` / ``rank``
    default to the process group's (pass them to split without one).
    """

    def __init__(self, dataset: Dataset, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                 num_replicas: int | None = None, rank: int | None = None):
        super().__init__(dataset, num_replicas=get_world_size() if num_replicas is None else num_replicas,
                         rank=get_rank() if rank is None else rank, shuffle=shuffle, seed=seed, drop_last=drop_last)
        self.start = 0

    def set_start(self, start: int) -> None:
        self.start = start

    def __iter__(self) -> Iterator[int]:
        order = getattr(self.dataset, "epoch_order", None)
        if self.shuffle and callable(order):
            # A sharded dataset orders an epoch itself (shards, then frames within each, by (seed, epoch)), so a
            # rank reads one shard at a time; the split across ranks is DistributedSampler's.
            indices = [int(i) for i in order(self.seed, self.epoch)]
            if len(indices) != len(self.dataset):
                raise DataError(f"{type(self.dataset).__name__}.epoch_order gave {len(indices)} indices for "
                                f"{len(self.dataset)} samples")
            if not self.drop_last:
                pad = self.total_size - len(indices)
                if pad > 0:
                    indices += (indices * math.ceil(pad / len(indices)))[:pad]
            else:
                indices = indices[: self.total_size]
            indices = indices[self.rank:self.total_size:self.num_replicas]
        else:
            indices = list(super().__iter__())
        start, self.start = self.start, 0  # only the first epoch after a resume is partial
        return iter(indices[start:])

    def __len__(self) -> int:
        return self.num_samples - self.start


class ShardSampler(Sampler[int]):
    """Evaluation sampler: rank r takes indices r, r + W, r + 2W, ... with no padding, so no sample counts twice."""

    def __init__(self, dataset: Dataset):
        self.n = len(dataset)
        self.rank, self.world = get_rank(), get_world_size()

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.n, self.world))

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world))


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this worker when its parent dies.

    A DataLoader worker notices a dead parent only between batches, and then joins its queue's feeder thread; when
    the parent was killed (SIGKILL, an OOM kill) with that queue's pipe full, the join never returns and the worker
    is left holding its memory forever (seen: ``kill -9`` of a training run with two workers). ``prctl
    (PR_SET_PDEATHSIG)`` makes the kernel end it with the parent. Elsewhere than Linux, nothing is done.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # no prctl in this libc: PyTorch's own watchdog is all there is
        pass


def _worker_init(worker_id: int, base_seed: int) -> None:
    _die_with_parent()
    seed = (base_seed + worker_id) % 2**32
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class WorkerInit:
    """Picklable worker_init_fn: distinct, reproducible seeds per rank, epoch and worker.

    The runner calls ``set_epoch`` before each epoch; worker processes are
    created when the epoch's iterator is, so they see that epoch's seed.
    """

    def __init__(self, seed: int):
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __call__(self, worker_id: int) -> None:
        _worker_init(worker_id, self.seed + 100_003 * self.epoch)


def build_dataset(cfg: Mapping, path: str, context: Mapping | None = None):
    if cfg is None:
        raise ConfigError(f"{path} is missing: a dataset config dict(type=..., ...) is needed")
    return DATASETS.build(cfg, path=path, context=context)


def build_dataloader(cfg: Mapping, *, train: bool, seed: int, path: str,
                     context: Mapping | None = None) -> DataLoader:
    """A DataLoader from ``train_dataloader`` / ``val_dataloader`` / ``test_dataloader``.

    Keys: ``dataset`` (a DATASETS config), ``batch_size`` (per process),
    ``num_workers``, ``collate_fn`` (a FUNCTIONS config, default
    ``dict(type='default_collate')``), ``shuffle`` (train only, default True),
    ``drop_last`` (train only, default False), ``persistent_workers``,
    ``pin_memory``. ``context`` (the config's geometry and classes, :func:`nsmae.apis.config_context`) is
    handed to the dataset.
    """
    cfg = dict(cfg)
    known = {"dataset", "batch_size", "num_workers", "collate_fn", "shuffle", "drop_last", "persistent_workers",
             "pin_memory"}
    unknown = set(cfg) - known
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}; accepted: {sorted(known)}")
    dataset = build_dataset(cfg.get("dataset"), f"{path}.dataset", context)
    if len(dataset) == 0:
        raise DataError(f"{path}.dataset is empty ({type(dataset).__name__} has no samples)")
    collate = build_collate(cfg.get("collate_fn"), f"{path}.collate_fn")
    batch_size, num_workers = cfg.get("batch_size", 1), cfg.get("num_workers", 0)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"{path}.batch_size must be an integer >= 1 (samples per process), got {batch_size!r}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
        raise ConfigError(f"{path}.num_workers must be an integer >= 0, got {num_workers!r}")
    if train:
        sampler = ResumableDistributedSampler(dataset, shuffle=cfg.get("shuffle", True), seed=seed,
                                              drop_last=cfg.get("drop_last", False))
        n_batches = math.ceil(len(sampler) / batch_size)
        if 0 < n_batches <= num_workers and not cfg.get("persistent_workers", False):
            # Workers start afresh every epoch (that is what seeds them per epoch): an epoch of no more batches
            # than workers has nothing to prefetch behind, and starting them cost more than the loading itself
            # (seen: 1 labelled batch per epoch, 2 workers: 3.5 s per iteration against 1.6 s).
            num_workers = 0
    else:
        sampler = ShardSampler(dataset)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate,
        drop_last=bool(cfg.get("drop_last", False)) if train else False,
        persistent_workers=bool(cfg.get("persistent_workers", False)) and num_workers > 0,
        pin_memory=bool(cfg.get("pin_memory", False)),
        worker_init_fn=WorkerInit(seed + 1000 * get_rank()) if num_workers > 0 else None,
    )


def batches_per_epoch(loader: DataLoader) -> int:
    """Full number of batches of an epoch, ignoring a pending resume offset."""
    sampler = loader.sampler
    n = sampler.num_samples if isinstance(sampler, ResumableDistributedSampler) else len(sampler)
    return n // loader.batch_size if loader.drop_last else math.ceil(n / loader.batch_size)
