"""A dataset over many shards (``data_tools/shard.py``'s manifest): info files or MCAP logs, opened lazily and
bounded in memory.

A fleet's logs are tens of thousands of files: indexing every shard in every process (each rank and each of its
dataloader workers) costs memory that grows with the number of shards. :class:`ShardedDataset` reads only the
manifest up front -- the frame count of every shard -- and maps a global index to ``(shard, frame)`` with a
binary search over the cumulative counts. A shard is opened when a frame of it is first asked for and kept in a
small LRU (``max_open_shards``), so a process holds at most that many open shards whatever their number. A shard
is an info file of whole scenes (``shard.py infos``; a :class:`~nsmae.datasets.MultiModalDataset`) or one MCAP
log (``shard.py mcap``; a :class:`~nsmae.datasets.mcap.McapDataset` of that file).

An MCAP file's frame count is not its lidar message count: the dataset's options decide which sweeps are samples
(``load_interval`` thins them, a camera image farther than ``tolerance`` skips a sweep, ``bad_frames='skip'`` drops
bad calibration). ``shard.py mcap --config`` therefore builds each file's ``McapDataset`` with the dataset's
options once, offline, and records its length, the options (``mcap_options``) and :func:`mcap_selection` of them
with its digest (``selection_sha256``): the options that decide the count, normalised. A ``ShardedDataset`` whose
options select differently is refused when it is built (naming what differs), and an opened shard whose length
is not the manifest's count is refused when it is opened, so a frame index never points at another frame.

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

import hashlib
import inspect
import json
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nsmae.datasets.mcap.dataset import CameraConfig, LidarConfig, McapDataset, mcap_metainfo
from nsmae.datasets.multimodal import MultiModalDataset
from nsmae.errors import ConfigError, DataError
from nsmae.registry import DATASETS
from nsmae.structures import CLASSES, Geometry

__all__ = ["ShardedDataset", "check_mcap_options", "mcap_selection", "selection_digest"]

#: McapDataset arguments the MCAP options may not set: the shard supplies the file (and its scene token), the
#: ShardedDataset the pipeline, geometry and test_mode.
MCAP_SUPPLIED = ("files", "data_root", "scene_tokens", "pipeline", "geometry", "test_mode")
_MCAP_DEFAULTS = {k: p.default for k, p in inspect.signature(McapDataset.__init__).parameters.items()
                  if k != "self" and p.default is not inspect.Parameter.empty}


def check_mcap_options(options: Any, where: str) -> dict:
    """``options`` as a dict of McapDataset arguments for a shard (``lidar`` required, none of
    :data:`MCAP_SUPPLIED`, no unknown name); ConfigError naming ``where`` otherwise."""
    if not isinstance(options, Mapping) or "lidar" not in options:
        raise ConfigError(f"{where}: the MCAP options must be a dict of McapDataset arguments with at least 'lidar' "
                          f"(e.g. dict(lidar=dict(topic='/points'), cameras=..., tolerance=...)), got {options!r}")
    options = dict(options)
    supplied = sorted(set(options) & set(MCAP_SUPPLIED))
    if supplied:
        raise ConfigError(f"{where}: the MCAP options must not set {supplied} (the manifest gives each shard's file "
                          f"and scene token; pipeline, geometry and test_mode are ShardedDataset's own arguments)")
    unknown = sorted(set(options) - set(_MCAP_DEFAULTS) - {"lidar"})
    if unknown:
        raise ConfigError(f"{where}: unknown McapDataset arguments {unknown} in the MCAP options (known: "
                          f"{sorted(set(_MCAP_DEFAULTS) - set(MCAP_SUPPLIED) | {'lidar'})})")
    return options


def mcap_selection(options: Mapping) -> dict:
    """The McapDataset options that decide which lidar sweeps of a file are samples, normalised: a file's sample
    count depends on these alone (the point columns, frames, TF, ``max_sweeps`` and caches shape a sample or refuse
    a file, but never change the count), so a manifest's counts hold for any options with the same selection.

    ``lidar_topic`` and ``load_interval`` always; with cameras also ``cameras`` (sorted by image topic: each
    ``image_topic`` and, unless its intrinsics are fixed, the ``info_topic`` and ``intrinsic`` whose calibration is
    checked), ``tolerance``, ``time_source`` and (when some calibration is checked) ``bad_frames``.
    """
    opts = check_mcap_options(options, "McapDataset options")
    lidar = LidarConfig.parse(opts["lidar"])
    cams = opts.get("cameras") or {}
    if not isinstance(cams, Mapping):
        raise ConfigError(f"McapDataset: cameras must be a dict name -> camera config, got {cams!r}")
    sel: dict[str, Any] = {"lidar_topic": lidar.topic,
                           "load_interval": int(opts.get("load_interval", _MCAP_DEFAULTS["load_interval"]))}
    if cams:
        entries = []
        for name, c in cams.items():
            cam = CameraConfig.parse(str(name), c)
            entries.append({"image_topic": cam.image_topic} if cam.cam_intrinsic is not None else
                           {"image_topic": cam.image_topic, "info_topic": cam.info_topic, "intrinsic": cam.intrinsic})
        sel["cameras"] = sorted(entries, key=lambda e: json.dumps(e, sort_keys=True))
        sel["tolerance"] = float(opts.get("tolerance", _MCAP_DEFAULTS["tolerance"]))
        sel["time_source"] = str(opts.get("time_source", _MCAP_DEFAULTS["time_source"]))
        if any("info_topic" in e for e in entries):
            sel["bad_frames"] = str(opts.get("bad_frames", _MCAP_DEFAULTS["bad_frames"]))
    return sel


def selection_digest(selection: Mapping) -> str:
    """SHA-256 of a :func:`mcap_selection` (canonical JSON)."""
    return hashlib.sha256(json.dumps(selection, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@DATASETS.register_module()
class ShardedDataset:
    """The frames of every shard of a ``data_tools/shard.py`` manifest (``infos`` or ``mcap``).

    Args:
        manifest: the ``manifest.json`` (its shards' paths and ``data_root`` are relative to it).
        pipeline, geometry: as :class:`~nsmae.datasets.MultiModalDataset` / ``McapDataset``, for every shard.
        test_mode: as MultiModalDataset (default False) for info files; MCAP logs are unlabelled, so an MCAP
            manifest takes only True (its default).
        cameras, max_sweeps, classes, with_nusc_gt: as :class:`~nsmae.datasets.MultiModalDataset`, for every
            info-file shard (an MCAP manifest refuses them: they go into ``mcap``).
        max_open_shards: open shards kept per process (an LRU).
        mcap: for an MCAP manifest, the :class:`~nsmae.datasets.mcap.McapDataset` arguments each file is read
            with: the ``mcap_topics`` dict of an MCAP config (``lidar``, ``cameras``, ``ego_frame``,
            ``global_frame``, ``tolerance``, ``load_interval``, ``max_sweeps``, ``bad_frames``, ``chunk_cache_mb``,
            ...; not ``files``, ``data_root``, ``scene_tokens``, ``pipeline``, ``geometry``, ``test_mode``), e.g.
            ``dict(type='ShardedDataset', manifest='logs/manifest.json', pipeline=..., mcap=mcap_topics)``.
            None: the options the manifest was written with (its ``mcap_options``). They must select the same
            samples as those (:func:`mcap_selection`; the manifest's ``selection_sha256``), else DataError naming
            what differs; the rest (point features, frames, sweeps, caches) may differ. Each open shard holds up
            to ``chunk_cache_mb`` of decompressed chunks: lower it when ``max_open_shards`` is large.

    A sample of an MCAP shard is McapDataset's, its ``scene_token`` the manifest's ``scene`` of the file (the
    file stem, or its path within the folder where stems repeat) and ``sample_idx`` the global index (unique over
    the manifest; McapDataset's own is the index within the file).
    """

    def __init__(self, manifest: str | os.PathLike, pipeline: Sequence | None = None, test_mode: bool | None = None,
                 cameras: Sequence[str] | None = None, max_sweeps: int | None = None,
                 classes: Sequence[str] | None = None, with_nusc_gt: bool | None = None,
                 geometry: Geometry | Mapping | None = None, max_open_shards: int = 4,
                 mcap: Mapping | None = None):
        self.manifest_path = Path(manifest)
        try:
            man = json.loads(self.manifest_path.read_text())
        except FileNotFoundError as e:
            raise DataError(f"ShardedDataset: manifest {self.manifest_path} does not exist (write it with "
                            f"data_tools/shard.py)") from e
        except (OSError, ValueError) as e:
            raise DataError(f"ShardedDataset: manifest {self.manifest_path} cannot be read as JSON: {e}") from e
        kind = man.get("kind") if isinstance(man, dict) else None
        if kind not in ("infos", "mcap") or not isinstance(man.get("shards"), list):
            raise DataError(f"ShardedDataset: {self.manifest_path} is not a manifest of shards (kind {kind!r}; "
                            f"expected 'infos' or 'mcap' and a list of 'shards', from data_tools/shard.py)")
        if isinstance(max_open_shards, bool) or not isinstance(max_open_shards, int) or max_open_shards < 1:
            raise ConfigError(f"ShardedDataset: max_open_shards must be an integer >= 1, got {max_open_shards!r}")
        self.kind = kind
        base = self.manifest_path.resolve().parent  # shard paths are relative to it, not to the data root
        shards = man["shards"]
        bad = [k for k, e in enumerate(shards) if not isinstance(e, dict) or not isinstance(e.get("path"), str)
               or isinstance(e.get("frames"), bool) or not isinstance(e.get("frames"), int) or e["frames"] < 0]
        if bad:
            raise DataError(f"ShardedDataset: {self.manifest_path}: shards{bad[:5]} lack a path and a frame count "
                            f"(an integer >= 0)")
        self.shard_paths = [base / e["path"] for e in shards]
        self.counts = np.array([e["frames"] for e in shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        if kind == "infos":
            if mcap is not None:
                raise ConfigError(f"ShardedDataset: mcap=... is for an MCAP manifest; {self.manifest_path} is a "
                                  f"manifest of info-file shards (set cameras, max_sweeps, ... directly)")
            self.data_root = (base / str(man.get("data_root", "."))).resolve()
            self.metainfo = dict(man.get("metainfo") or {})
            self._kwargs = dict(pipeline=pipeline, test_mode=bool(test_mode), cameras=cameras, max_sweeps=max_sweeps,
                                classes=classes, with_nusc_gt=with_nusc_gt, geometry=geometry)
            self.classes = tuple(self.metainfo.get("classes", ()) if classes is None else classes)
            self.test_mode = bool(test_mode)
        else:
            self._init_mcap(man, shards, mcap, pipeline, test_mode, geometry,
                            dict(cameras=cameras, max_sweeps=max_sweeps, classes=classes, with_nusc_gt=with_nusc_gt))
        self.max_open_shards = max_open_shards
        self._open: OrderedDict[int, MultiModalDataset | McapDataset] = OrderedDict()
        self.shards_opened = 0  # how many times a shard was parsed (an LRU miss)

    def _init_mcap(self, man: dict, shards: list, mcap: Mapping | None, pipeline, test_mode, geometry,
                   info_args: dict) -> None:
        """Check an MCAP manifest against the options its files are read with (without opening a file)."""
        where = f"ShardedDataset({self.manifest_path})"
        given = sorted(k for k, v in info_args.items() if v is not None)
        if given:
            raise ConfigError(f"{where}: {given} are options of info-file shards; an MCAP manifest's files are read "
                              f"with the McapDataset arguments in mcap=dict(...) (e.g. mcap=dict(lidar=..., "
                              f"cameras=..., max_sweeps=...))")
        if test_mode is not None and not test_mode:
            raise ConfigError(f"{where}: test_mode=False asks for labels, but MCAP logs carry no 3D box labels; use "
                              f"test_mode=True (or leave it out) for pre-training and inference")
        recorded, want = man.get("mcap_options"), man.get("selection_sha256")
        if want is None or recorded is None:
            raise DataError(f"{where}: the manifest lists MCAP files without the dataset options their frame counts "
                            f"were taken with (no 'mcap_options' / 'selection_sha256': an older data_tools/shard.py); "
                            f"rewrite it: python data_tools/shard.py mcap FOLDER --out {self.manifest_path} --config "
                            f"TOPICS.py (or --lidar-topic TOPIC)")
        options = check_mcap_options(recorded if mcap is None else mcap,
                                     where if mcap is not None else f"{where}: its mcap_options")
        sel = mcap_selection(options)
        if selection_digest(sel) != want:
            theirs = man.get("selection") if isinstance(man.get("selection"), dict) else {}
            diff = [f"{k}: manifest {theirs.get(k, '(absent)')!r}, these options {sel.get(k, '(absent)')!r}"
                    for k in sorted(set(theirs) | set(sel)) if theirs.get(k) != sel.get(k)]
            raise DataError(f"{where}: these MCAP options select samples differently from the options the manifest's "
                            f"frame counts were taken with (selection_sha256 {selection_digest(sel)[:12]}..., the "
                            f"manifest records {str(want)[:12]}...): " + ("; ".join(diff) or "(its selection is not "
                            "recorded)") + f". Rewrite the manifest with these options (python data_tools/shard.py "
                            f"mcap FOLDER --out {self.manifest_path} --config ...) or read it with its own "
                            f"(mcap=None)")
        self.mcap_options = options
        self.scenes = [str(e.get("scene") or Path(e["path"]).stem) for e in shards]
        self._kwargs = dict(options, pipeline=pipeline, geometry=geometry, test_mode=True)
        self.test_mode = True
        self.classes = tuple(CLASSES)
        self.metainfo = mcap_metainfo(LidarConfig.parse(options["lidar"]), list(options.get("cameras") or {}))

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __repr__(self) -> str:
        return f"ShardedDataset({self.manifest_path}, {len(self.counts)} {self.kind} shards, {len(self)} frames)"

    # ------------------------------------------------------------------------------------------------- shards
    def shard(self, k: int) -> MultiModalDataset | McapDataset:
        """Shard ``k`` as a MultiModalDataset or an McapDataset (opened on first use, kept in the LRU)."""
        ds = self._open.get(k)
        if ds is not None:
            self._open.move_to_end(k)
            return ds
        if self.kind == "infos":
            ds = MultiModalDataset(self.data_root, self.shard_paths[k], **self._kwargs)
        else:
            ds = McapDataset(self.shard_paths[k], scene_tokens=[self.scenes[k]], **self._kwargs)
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
        return self._info(k, j)

    def __getitem__(self, index: int) -> dict:
        k, j = self.locate(index)
        if self.kind == "infos":
            return self.shard(k)[j]
        return self.shard(k).pipeline(self._info(k, j))

    def _info(self, k: int, j: int) -> dict:
        info = self.shard(k).get_data_info(j)
        if self.kind == "mcap":  # McapDataset's sample_idx is the index within its file
            info["sample_idx"] = int(self.offsets[k] + j)
        return info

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
