"""A dataset over many info-file shards (``data_tools/shard.py``'s manifest), opened lazily and bounded in memory.

A fleet's logs are tens of thousands of files: indexing every shard in every process (each rank and each of its
dataloader workers) costs memory that grows with the number of shards. :class:`ShardedDataset` reads only the
manifest up front -- the frame count of every shard -- and maps a global index to ``(shard, frame)`` with a
binary search over the cumulative counts. A shard's info file is parsed when a frame of it is first asked for
and kept in a small LRU (``max_open_shards``), so a process holds at most that many parsed shards whatever
their number.

The order of an epoch is :meth:`ShardedDataset.epoch_order`: the shards permuted by ``(seed, epoch)``, the frames
of each shard permuted by ``(seed, epoch, shard)``, concatenated. The runner's sampler
(:class:`nsmae.runner.data.ResumableDistributedSampler`) takes it instead of a global shuffle, so consecutive
indices of a rank come from one shard (one open shard per worker at a time) and the order is reproducible;
splitting it across ranks (``indices[rank::world]``) and workers (the DataLoader hands each batch to one worker)
reads every frame once per epoch (when the frame count is a multiple of the world size; otherwise the first few
frames are repeated to even the ranks out, as ``DistributedSampler`` does). A killed run resumes mid-epoch at the
same position, as every dataset does: the checkpoint holds the epoch and the iterations done in it, and the order
depends only on ``(seed, epoch)``.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.datasets.multimodal import MultiModalDataset
from nsmae.errors import ConfigError, DataError
from nsmae.registry import DATASETS
from nsmae.structures import Geometry

__all__ = ["ShardedDataset"]


@DATASETS.register_module()
class ShardedDataset:
    """The frames of every shard of a ``data_tools/shard.py infos`` manifest.

    Args:
        manifest: the ``manifest.json`` (its shards' paths and ``data_root`` are relative to it).
        pipeline, test_mode, cameras, max_sweeps, classes, with_nusc_gt, geometry: as
            :class:`~nsmae.datasets.MultiModalDataset`, for every shard.
        max_open_shards: parsed shards kept per process (an LRU).
    """

    def __init__(self, manifest: str | os.PathLike, pipeline: Sequence | None = None, test_mode: bool = False,
                 cameras: Sequence[str] | None = None, max_sweeps: int | None = None,
                 classes: Sequence[str] | None = None, with_nusc_gt: bool | None = None,
                 geometry: Geometry | Mapping | None = None, max_open_shards: int = 4):
        self.manifest_path = Path(manifest)
        try:
            man = json.loads(self.manifest_path.read_text())
        except FileNotFoundError as e:
            raise DataError(f"ShardedDataset: manifest {self.manifest_path} does not exist (write it with "
                            f"data_tools/shard.py)") from e
        except (OSError, ValueError) as e:
            raise DataError(f"ShardedDataset: manifest {self.manifest_path} cannot be read as JSON: {e}") from e
        if not isinstance(man, dict) or man.get("kind") != "infos" or not isinstance(man.get("shards"), list):
            kind = man.get("kind") if isinstance(man, dict) else None
            raise DataError(
                f"ShardedDataset: {self.manifest_path} is not a manifest of info-file shards (kind {kind!r}; "
                f"expected 'infos' from data_tools/shard.py infos" + (
                    "; MCAP manifests are listed for validation only: read the logs with McapDataset" if kind ==
                    "mcap" else "") + ")")
        if isinstance(max_open_shards, bool) or not isinstance(max_open_shards, int) or max_open_shards < 1:
            raise ConfigError(f"ShardedDataset: max_open_shards must be an integer >= 1, got {max_open_shards!r}")
        base = self.manifest_path.resolve().parent  # shard paths are relative to it, not to the data root
        self.data_root = (base / str(man.get("data_root", "."))).resolve()
        shards = man["shards"]
        bad = [k for k, e in enumerate(shards) if not isinstance(e, dict) or not isinstance(e.get("path"), str)
               or isinstance(e.get("frames"), bool) or not isinstance(e.get("frames"), int) or e["frames"] < 0]
        if bad:
            raise DataError(f"ShardedDataset: {self.manifest_path}: shards{bad[:5]} lack a path and a frame count "
                            f"(an integer >= 0)")
        self.shard_paths = [base / e["path"] for e in shards]
        self.counts = np.array([e["frames"] for e in shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self.metainfo = dict(man.get("metainfo") or {})
        self._kwargs = dict(pipeline=pipeline, test_mode=test_mode, cameras=cameras, max_sweeps=max_sweeps,
                            classes=classes, with_nusc_gt=with_nusc_gt, geometry=geometry)
        self.classes = tuple(self.metainfo.get("classes", ()) if classes is None else classes)
        self.test_mode = bool(test_mode)
        self.max_open_shards = max_open_shards
        self._open: OrderedDict[int, MultiModalDataset] = OrderedDict()
        self.shards_opened = 0  # how many times a shard was parsed (an LRU miss)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __repr__(self) -> str:
        return f"ShardedDataset({self.manifest_path}, {len(self.counts)} shards, {len(self)} frames)"

    # ------------------------------------------------------------------------------------------------- shards
    def shard(self, k: int) -> MultiModalDataset:
        """Shard ``k`` as a MultiModalDataset (parsed on first use, kept in the LRU)."""
        ds = self._open.get(k)
        if ds is not None:
            self._open.move_to_end(k)
            return ds
        ds = MultiModalDataset(self.data_root, self.shard_paths[k], **self._kwargs)
        if len(ds) != self.counts[k]:
            raise DataError(f"ShardedDataset: shard {self.shard_paths[k]} holds {len(ds)} frames, the manifest "
                            f"{self.manifest_path} records {int(self.counts[k])} (a shard rewritten after the "
                            f"manifest: run data_tools/shard.py validate)")
        self.shards_opened += 1
        self._open[k] = ds
        while len(self._open) > self.max_open_shards:
            self._open.popitem(last=False)
        return ds

    def locate(self, index: int) -> tuple[int, int]:
        """``(shard, frame within it)`` of global ``index``."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"ShardedDataset index {index} out of range for {n} frames")
        index %= n
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return k, int(index - self.offsets[k])

    def get_data_info(self, index: int) -> dict:
        k, j = self.locate(index)
        return self.shard(k).get_data_info(j)

    def __getitem__(self, index: int) -> dict:
        k, j = self.locate(index)
        return self.shard(k)[j]

    # -------------------------------------------------------------------------------------------------- order
    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """The global indices of epoch ``epoch``: shards permuted, then each shard's frames permuted, concatenated."""
        rng = np.random.default_rng([int(seed), int(epoch)])
        parts = []
        for k in rng.permutation(len(self.counts)):
            local = np.random.default_rng([int(seed), int(epoch), int(k)]).permutation(int(self.counts[k]))
            parts.append(self.offsets[k] + local)
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def __getstate__(self) -> dict[str, Any]:  # workers start with no open shards (each opens its own)
        state = dict(self.__dict__)
        state["_open"] = OrderedDict()
        return state
