"""Batches: the default collate function, resumable samplers and data loaders.

Contract: a dataset item is a ``dict``; the config's ``collate_fn`` (a name in
``FUNCTIONS``, default ``default_collate``) turns a list of items into the
batch dict that ``model.loss`` / ``model.predict`` receive.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from nsmae.errors import ConfigError, DataError
from nsmae.registry import DATASETS, FUNCTIONS
from nsmae.runner.dist import get_rank, get_world_size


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


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` that can start an epoch part-way, for exact resumption.

    Shuffling depends only on ``(seed, epoch)``, so the permutation of a resumed
    epoch is the one the killed run used; ``set_start(k)`` skips this rank's
    first ``k`` indices (the samples already trained on). In one process it is
    a plain seeded shuffle (``num_replicas=1``).
    """

    def __init__(self, dataset: Dataset, shuffle: bool = True, seed: int = 0, drop_last: bool = False):
        super().__init__(dataset, num_replicas=get_world_size(), rank=get_rank(), shuffle=shuffle, seed=seed,
                         drop_last=drop_last)
        self.start = 0

    def set_start(self, start: int) -> None:
        self.start = start

    def __iter__(self) -> Iterator[int]:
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


def _worker_init(worker_id: int, base_seed: int) -> None:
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


def build_dataset(cfg: Mapping, path: str):
    if cfg is None:
        raise ConfigError(f"{path} is missing: a dataset config dict(type=..., ...) is needed")
    return DATASETS.build(cfg, path=path)


def build_dataloader(cfg: Mapping, *, train: bool, seed: int, path: str) -> DataLoader:
    """A DataLoader from ``train_dataloader`` / ``val_dataloader`` / ``test_dataloader``.

    Keys: ``dataset`` (a DATASETS config), ``batch_size`` (per process),
    ``num_workers``, ``collate_fn`` (a FUNCTIONS config, default
    ``dict(type='default_collate')``), ``shuffle`` (train only, default True),
    ``drop_last`` (train only, default False), ``persistent_workers``,
    ``pin_memory``.
    """
    cfg = dict(cfg)
    known = {"dataset", "batch_size", "num_workers", "collate_fn", "shuffle", "drop_last", "persistent_workers",
             "pin_memory"}
    unknown = set(cfg) - known
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}; accepted: {sorted(known)}")
    dataset = build_dataset(cfg.get("dataset"), f"{path}.dataset")
    if len(dataset) == 0:
        raise DataError(f"{path}.dataset is empty ({type(dataset).__name__} has no samples)")
    collate_cfg = cfg.get("collate_fn") or {"type": "default_collate"}
    collate_name = collate_cfg.get("type") if isinstance(collate_cfg, Mapping) else collate_cfg
    collate = FUNCTIONS.get(collate_name) if isinstance(collate_name, str) else collate_name
    if collate is None:
        FUNCTIONS.build(collate_cfg, path=f"{path}.collate_fn")  # raises the registry's helpful error
    if isinstance(collate_cfg, Mapping) and len(collate_cfg) > 1:
        import functools

        collate = functools.partial(collate, **{k: v for k, v in collate_cfg.items() if k != "type"})
    batch_size = int(cfg.get("batch_size", 1))
    num_workers = int(cfg.get("num_workers", 0))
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
