#!/usr/bin/env python
"""Split a dataset into shards with a manifest, and check a manifest against its shards.

    python data_tools/shard.py infos data/nusc/infos_train.json --out data/nusc/shards/train --frames-per-shard 2000
    python data_tools/shard.py mcap logs/ --out logs/manifest.json --config topics.py [--key mcap_topics]
    python data_tools/shard.py mcap logs/ --out logs/manifest.json [--lidar-topic /points]
    python data_tools/shard.py validate data/nusc/shards/train/manifest.json

``infos``: an info file (a nuScenes / KITTI conversion, the synthetic generator's, ``convert_mcap``'s) becomes
shards of whole scenes of about ``--frames-per-shard`` frames each (a scene is never split: its sweeps and frame
order stay together), each a valid info file with the same ``metainfo`` and the same relative sensor paths, so
it loads with the source's data root (``MultiModalDataset(data_root, shard)``). ``mcap``: every ``.mcap`` file
under a folder is a shard as it is (logs are already split by time); its frames are the samples
:class:`~nsmae.datasets.mcap.McapDataset` gives for the file with the dataset's options, counted here once by
building it (a camera image farther than ``tolerance`` skips a sweep, ``load_interval`` thins them,
``bad_frames='skip'`` drops bad calibration), so that ``ShardedDataset`` knows every file's length without
opening it. The options are a config's ``mcap_topics`` (``--config``, as ``convert_mcap.py``; ``--key`` picks
another dict, e.g. ``train_dataloader.dataset`` of a training config whose dataset is a ``ShardedDataset``: its
``mcap``), or, with ``--lidar-topic`` alone (default: each file's busiest point-cloud topic, which must then be
the same in every file), a lidar-only dataset with McapDataset's defaults.

``manifest.json`` beside the shards: ``version``, ``kind`` (``infos`` / ``mcap``), ``source``, ``data_root``
(infos: relative to the manifest), ``metainfo`` (infos), ``mcap_options`` (mcap: the McapDataset arguments the
counts were taken with), ``selection`` and ``selection_sha256`` (mcap: the part of those options that decides the
count, :func:`nsmae.datasets.sharded.mcap_selection`, and its digest, which ``ShardedDataset`` checks its own
options against), ``frames`` and, per shard, ``path`` (relative to the manifest), ``frames``, ``scenes``,
``sensors`` (infos: lidar and cameras; mcap: message count per sensor topic), ``time_span`` ([first, last]
timestamp in seconds), ``bytes`` and ``sha256`` of the file; mcap also ``scene`` (its scene token: the stem, or
the path within the folder where stems repeat), ``lidar_topic``, ``lidar_messages`` and ``skipped`` (of the
sweeps ``load_interval`` keeps, those McapDataset skipped: no camera image within ``tolerance``, or bad
calibration with ``bad_frames='skip'``). ``validate`` re-reads every shard and reports every
disagreement (missing file, size, checksum, frame count: mcap files are counted again with the manifest's
``mcap_options``), exit status 2 if any.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.fileio import atomic_write_json

MANIFEST_VERSION = 1
#: MCAP message schemas counted as sensor topics
_SENSOR_SCHEMAS = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2", "foxglove.PointCloud",
                   "sensor_msgs/msg/Image", "sensor_msgs/Image", "sensor_msgs/msg/CompressedImage",
                   "sensor_msgs/CompressedImage", "foxglove.CompressedImage", "foxglove.RawImage")
_CLOUD_SCHEMAS = _SENSOR_SCHEMAS[:3]


def sha256_file(path: Path, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _rel(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


# ------------------------------------------------------------------------------------------------ info files
def _infos_entry(path: Path, manifest_dir: Path, data: list[dict], meta: dict) -> dict:
    stamps = [float(s["timestamp"]) for s in data]
    return {"path": _rel(path, manifest_dir), "frames": len(data), "scenes": len({s["scene_token"] for s in data}),
            "sensors": {"lidar": True, "cameras": list(meta.get("cameras") or [])},
            "time_span": [min(stamps), max(stamps)] if stamps else None,
            "bytes": path.stat().st_size, "sha256": sha256_file(path)}


def shard_infos(infos_path: str | Path, out: str | Path, frames_per_shard: int, data_root: str | Path | None = None,
                progress: bool = True) -> dict:
    """Write the shards of an info file and their manifest into ``out``; returns the manifest."""
    from tqdm import tqdm

    from nsmae.datasets.infos import load_infos, write_infos

    if frames_per_shard < 1:
        raise NsmaeError(f"--frames-per-shard must be >= 1, got {frames_per_shard}")
    infos_path, out = Path(infos_path), Path(out)
    infos = load_infos(infos_path)
    data, meta = infos["data_list"], infos["metainfo"]
    if not data:
        raise DataError(f"{infos_path} has no samples to shard")
    # Whole scenes in the file's order, cut once a shard reaches frames_per_shard.
    groups: list[list[dict]] = []
    current: list[dict] = []
    last_scene = None
    for s in data:
        if s["scene_token"] != last_scene and len(current) >= frames_per_shard:
            groups.append(current)
            current = []
        current.append(s)
        last_scene = s["scene_token"]
    groups.append(current)
    out.mkdir(parents=True, exist_ok=True)
    stem = infos_path.stem
    entries = []
    for i, group in enumerate(tqdm(groups, desc="shards", disable=not progress or not sys.stderr.isatty())):
        path = out / f"{stem}-{i:05d}-of-{len(groups):05d}.json"
        write_infos(path, {"metainfo": meta, "data_list": group})
        entries.append(_infos_entry(path, out, group, meta))
    root = Path(data_root) if data_root is not None else infos_path.parent
    manifest = {"version": MANIFEST_VERSION, "kind": "infos", "created": time.strftime("%Y-%m-%d %H:%M:%S"),
                "source": str(infos_path), "data_root": _rel(root, out), "metainfo": meta,
                "frames": sum(e["frames"] for e in entries), "shards": entries}
    atomic_write_json(out / "manifest.json", manifest)
    return manifest


# ------------------------------------------------------------------------------------------------------ MCAP
def _mcap_entry(path: Path, manifest_dir: Path, lidar_topic: str | None) -> dict:
    """The listing of one MCAP file (topics, span, size, checksum); ``frames`` is its lidar message count until
    :func:`_mcap_count` replaces it."""
    from nsmae.datasets.mcap import McapIndex

    index = McapIndex(path)
    try:
        topics = index.topic_summary()
    finally:
        index.close()
    sensors = {t["topic"]: t["count"] for t in topics if t["schema"] in _SENSOR_SCHEMAS}
    clouds = [t for t in topics if (t["topic"] == lidar_topic if lidar_topic else t["schema"] in _CLOUD_SCHEMAS)]
    if not clouds:
        raise DataError(f"{path}: no lidar topic" + (f" {lidar_topic!r}" if lidar_topic else " (no PointCloud2)")
                        + f"; its topics are {[t['topic'] for t in topics]}; name the lidar with --lidar-topic or the "
                        f"config's lidar.topic")
    lidar = max(clouds, key=lambda t: t["count"])
    firsts = [t["first"] for t in topics if t["first"] is not None]
    lasts = [t["last"] for t in topics if t["last"] is not None]
    entry = {"path": _rel(path, manifest_dir), "frames": int(lidar["count"]), "scenes": 1, "lidar_topic":
             lidar["topic"], "lidar_messages": int(lidar["count"]), "sensors": sensors,
             "time_span": [min(firsts) * 1e-9, max(lasts) * 1e-9] if firsts else None,
             "bytes": path.stat().st_size, "sha256": sha256_file(path)}
    damage = [str(r) for r in (index.truncation, index.damage) if r is not None]
    if damage:
        entry["damage"] = damage
    return entry


def _mcap_count(path: Path, options: dict) -> tuple[int, int]:
    """``(samples, sweeps skipped)`` of McapDataset over ``path`` alone with ``options``."""
    from nsmae.datasets.mcap import McapDataset

    ds = McapDataset(path, **options)
    return len(ds), ds.num_sweeps_total - len(ds)


def dataset_options(config: str | Path, key: str = "mcap_topics") -> dict:
    """The McapDataset arguments at ``key`` (dotted) of a Python config: an ``mcap_topics`` dict, or a
    ``ShardedDataset`` dataset dict (its ``mcap``)."""
    from nsmae.config import Config
    from nsmae.datasets.sharded import check_mcap_options

    node = Config.fromfile(str(config)).to_dict()
    for i, part in enumerate(key.split(".")):
        if not isinstance(node, Mapping) or part not in node:
            have = sorted(node) if isinstance(node, Mapping) else type(node).__name__
            raise ConfigError(f"{config} has no {key!r}: no {part!r} in {'.'.join(key.split('.')[:i]) or 'the config'}"
                              f" (it has {have}); --key names the dict of McapDataset arguments, e.g. mcap_topics")
        node = node[part]
    if isinstance(node, Mapping) and node.get("type") == "ShardedDataset":
        if node.get("mcap") is None:
            raise ConfigError(f"{config}: {key} is a ShardedDataset without mcap=dict(...) (the McapDataset "
                              f"arguments its files are read with)")
        node = node["mcap"]
    return check_mcap_options(node, f"{config}: {key}")


def shard_mcap(folder: str | Path, out: str | Path, lidar_topic: str | None = None, options: Mapping | None = None,
               progress: bool = True) -> dict:
    """The manifest of every ``.mcap`` under ``folder`` (each file a shard), written to ``out``: each file's frames
    are the samples McapDataset gives with ``options`` (McapDataset arguments; default: ``lidar=lidar_topic``, or
    the files' common busiest point-cloud topic)."""
    from tqdm import tqdm

    from nsmae.datasets.sharded import check_mcap_options, mcap_selection, selection_digest

    folder, out = Path(folder), Path(out)
    if not folder.is_dir():
        raise NsmaeError(f"{folder} is not a folder of MCAP files")
    files = sorted(folder.rglob("*.mcap"))
    if not files:
        raise NsmaeError(f"{folder} holds no .mcap file")
    if options is not None:
        if lidar_topic is not None:
            raise NsmaeError("give the lidar topic either in the options (lidar=dict(topic=...)) or as --lidar-topic, "
                             "not both")
        options = check_mcap_options(options, "shard_mcap")
        selection = mcap_selection(options)
        lidar_topic = selection["lidar_topic"]
    bar = dict(disable=not progress or not sys.stderr.isatty())
    entries = [_mcap_entry(p, out.parent, lidar_topic) for p in tqdm(files, desc="mcap files", **bar)]
    if options is None:
        topics = {e["lidar_topic"] for e in entries}
        if len(topics) > 1:
            by = {t: [e["path"] for e in entries if e["lidar_topic"] == t][:3] for t in sorted(topics)}
            raise NsmaeError(f"the files' busiest point-cloud topics differ ({by}); name the lidar with --lidar-topic "
                             f"or --config")
        options = {"lidar": topics.pop()}
        selection = mcap_selection(options)
    stems = [p.stem for p in files]
    for e, p in zip(entries, tqdm(files, desc="counting samples", **bar)):
        e["scene"] = p.stem if stems.count(p.stem) == 1 else p.relative_to(folder).with_suffix("").as_posix().replace(
            "/", "-")
        e["frames"], e["skipped"] = _mcap_count(p, options)
    manifest = {"version": MANIFEST_VERSION, "kind": "mcap", "created": time.strftime("%Y-%m-%d %H:%M:%S"),
                "source": str(folder), "mcap_options": options, "selection": selection,
                "selection_sha256": selection_digest(selection), "frames": sum(e["frames"] for e in entries),
                "shards": entries}
    atomic_write_json(out, manifest)
    return manifest


# -------------------------------------------------------------------------------------------------- validate
def validate_manifest(manifest_path: str | Path) -> list[str]:
    """Every disagreement between a manifest and its shards (an empty list when they agree)."""
    from nsmae.datasets.infos import load_infos

    manifest_path = Path(manifest_path)
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError as e:
        raise NsmaeError(f"manifest {manifest_path} does not exist") from e
    except (OSError, ValueError) as e:
        raise NsmaeError(f"manifest {manifest_path} cannot be read as JSON: {e}") from e
    if not isinstance(manifest, dict) or manifest.get("version") != MANIFEST_VERSION or \
            manifest.get("kind") not in ("infos", "mcap") or not isinstance(manifest.get("shards"), list):
        keys = sorted(manifest) if isinstance(manifest, dict) else type(manifest).__name__
        raise NsmaeError(f"manifest {manifest_path}: expected {{'version': {MANIFEST_VERSION}, 'kind': 'infos' | "
                         f"'mcap', 'shards': [...]}}, got {keys}")
    problems = []
    base = manifest_path.parent
    if manifest["kind"] == "mcap" and "mcap_options" in manifest:
        from nsmae.datasets.sharded import mcap_selection, selection_digest

        try:
            digest = selection_digest(mcap_selection(manifest["mcap_options"]))
        except NsmaeError as err:
            raise NsmaeError(f"manifest {manifest_path}: its mcap_options are not McapDataset options: {err}") from err
        if digest != manifest.get("selection_sha256"):
            problems.append(f"selection_sha256 {str(manifest.get('selection_sha256'))[:16]}... is not the digest of "
                            f"the manifest's mcap_options ({digest[:16]}...)")
    total = 0
    for k, e in enumerate(manifest["shards"]):
        where = f"shards[{k}] ({e.get('path')})" if isinstance(e, dict) else f"shards[{k}] ({e!r})"
        if not isinstance(e, dict) or not all(x in e for x in ("path", "frames", "bytes", "sha256")):
            problems.append(f"{where}: expected path, frames, bytes and sha256")
            continue
        total += int(e["frames"])
        path = base / e["path"]
        if not path.is_file():
            problems.append(f"{where}: {path} does not exist")
            continue
        size = path.stat().st_size
        if size != e["bytes"]:
            problems.append(f"{where}: {size} bytes, the manifest records {e['bytes']}")
        digest = sha256_file(path)
        if digest != e["sha256"]:
            problems.append(f"{where}: SHA-256 {digest[:16]}..., the manifest records {str(e['sha256'])[:16]}...")
            continue
        try:
            if manifest["kind"] == "infos":
                frames = len(load_infos(path)["data_list"])
            elif isinstance(manifest.get("mcap_options"), dict):
                frames = _mcap_count(path, manifest["mcap_options"])[0]
            else:  # a listing of an older shard.py: the lidar messages
                frames = _mcap_entry(path, base, e.get("lidar_topic"))["frames"]
        except NsmaeError as err:
            problems.append(f"{where}: {err}")
            continue
        if frames != e["frames"]:
            problems.append(f"{where}: {frames} frames, the manifest records {e['frames']}")
    if total != manifest.get("frames"):
        problems.append(f"the shards' frames sum to {total}, the manifest's total is {manifest.get('frames')}")
    return problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("infos", help="split an info file into shards of whole scenes")
    a.add_argument("infos")
    a.add_argument("--out", required=True, help="folder for the shards and manifest.json")
    a.add_argument("--frames-per-shard", type=int, default=2000)
    a.add_argument("--data-root", help="the data root of the info's paths (default: the info file's folder)")
    m = sub.add_parser("mcap", help="a manifest of every .mcap file under a folder")
    m.add_argument("folder")
    m.add_argument("--out", required=True, help="the manifest to write (e.g. logs/manifest.json)")
    m.add_argument("--config", help="Python config holding the McapDataset arguments the files are read with")
    m.add_argument("--key", default="mcap_topics", help="the dotted name of those arguments in --config (default: "
                   "mcap_topics; a ShardedDataset dataset dict gives its mcap)")
    m.add_argument("--lidar-topic", help="without --config: the lidar topic of a lidar-only dataset with McapDataset's "
                   "defaults (default: the busiest point cloud)")
    v = sub.add_parser("validate", help="check a manifest against its shards")
    v.add_argument("manifest")
    args = p.parse_args(argv)
    try:
        if args.cmd == "infos":
            man = shard_infos(args.infos, args.out, args.frames_per_shard, args.data_root)
            print(f"wrote {len(man['shards'])} shards ({man['frames']} frames) and {Path(args.out) / 'manifest.json'}")
        elif args.cmd == "mcap":
            options = dataset_options(args.config, args.key) if args.config else None
            man = shard_mcap(args.folder, args.out, args.lidar_topic, options)
            damaged = [e["path"] for e in man["shards"] if "damage" in e]
            skipped = sum(e["skipped"] for e in man["shards"])
            print(f"wrote {args.out}: {len(man['shards'])} MCAP files, {man['frames']} frames"
                  + (f" ({skipped} sweeps skipped)" if skipped else "")
                  + (f"; damaged (see their 'damage'): {damaged}" if damaged else ""))
        else:
            problems = validate_manifest(args.manifest)
            if problems:
                print(f"error: {len(problems)} problem(s) in {args.manifest}:\n" + "\n".join(f"  - {x}" for x in
                                                                                             problems), file=sys.stderr)
                return 2
            print(f"{args.manifest}: every shard matches (size, SHA-256, frames)")
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
