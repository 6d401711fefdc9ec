"""Memory per process of a dataset over many shards: ShardedDataset (lazy shards, an LRU) against one
MultiModalDataset over the same frames in one info file (every frame indexed up front, what each rank and
dataloader worker holds today).

The frames are copies of the study dataset's first scene (``data/synthetic_study``: new tokens, the same sensor
files), written as 10, 100 and 1000 shards of ``--frames-per-shard`` frames by ``data_tools/shard.py``. Measured
with ``tracemalloc`` (the Python heap, where the parsed infos live): after building the dataset, and the peak
while reading every frame's info once in the epoch's order (``epoch_order``: shard by shard). Nothing is timed.

Run: ``.venv/bin/python benchmarks/bench_shards.py [--frames-per-shard 10] [--counts 10 100 1000]``.
"""

from __future__ import annotations

import argparse
import copy
import gc
import importlib.util
import json
import sys
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _shard_tool():
    spec = importlib.util.spec_from_file_location("shard", REPO / "data_tools" / "shard.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(data_root: Path, out: Path, n_shards: int, per_shard: int) -> tuple[Path, Path]:
    from nsmae.datasets.infos import load_infos

    src = load_infos(data_root / "infos_train.json")
    scene = src["data_list"][0]["scene_token"]
    frames = [s for s in src["data_list"] if s["scene_token"] == scene][:per_shard]
    data = []
    for c in range(n_shards):
        for s in frames:
            s = copy.deepcopy(s)
            s["sample_idx"], s["token"], s["scene_token"] = len(data), f"{s['token']}_c{c}", f"{scene}_c{c}"
            data.append(s)
    out.mkdir(parents=True, exist_ok=True)
    whole = out / "infos_all.json"
    whole.write_text(json.dumps({"metainfo": src["metainfo"], "data_list": data}))
    _shard_tool().shard_infos(whole, out / "shards", len(frames), data_root=data_root, progress=False)
    return whole, out / "shards" / "manifest.json"


def _measure(build, order) -> tuple[float, float]:
    gc.collect()
    tracemalloc.start()
    ds = build()
    after = tracemalloc.get_traced_memory()[0]
    for i in order(ds):
        ds.get_data_info(int(i))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    del ds
    return after / 2**20, peak / 2**20


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/synthetic_study")
    p.add_argument("--frames-per-shard", type=int, default=10)
    p.add_argument("--counts", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--work-dir", default="work_dirs/bench_shards")
    args = p.parse_args()
    from nsmae.datasets import MultiModalDataset, ShardedDataset

    data = Path(args.data)
    if not (data / "infos_train.json").is_file():
        sys.exit(f"bench_shards: {data}/infos_train.json not found; generate it with data_tools/create_synthetic.py "
                 f"--out {data} --scenes 36 --val-scenes 12 --frames-per-scene 10 --sweeps 0 --seed 1")
    print("| shards | frames | ShardedDataset built (MiB) | peak over an epoch (MiB) | one info file built (MiB) | "
          "peak (MiB) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in args.counts:
        whole, manifest = _write(data.resolve(), Path(args.work_dir).resolve() / f"n{n}", n, args.frames_per_shard)
        sb, sp = _measure(lambda m=manifest: ShardedDataset(m, test_mode=True, max_open_shards=4),
                          lambda ds: ds.epoch_order(0, 0))
        wb, wp = _measure(lambda w=whole: MultiModalDataset(data.resolve(), w, test_mode=True),
                          lambda ds: range(len(ds)))
        frames = json.loads(manifest.read_text())["frames"]
        print(f"| {n} | {frames} | {sb:.2f} | {sp:.2f} | {wb:.1f} | {wp:.1f} |", flush=True)


if __name__ == "__main__":
    main()
