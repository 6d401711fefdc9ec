"""McapDataset throughput: lidar + camera samples per second, against the ``mcap`` library's raw message iteration.

Workload (default): the procedural synthetic dataset (1 scene, ``--frames`` keyframes, 6 cameras at 128 x 352
PNG, ~25k-point 32-beam sweeps) exported as a ROS 2 MCAP (zstd chunks) with ``data_tools/export_mcap.py``'s
exporter; or any file with ``--file F --config topics.py`` (a Python config defining ``mcap_topics``).

Timed (median of ``--repeats``):
- raw: ``mcap.reader.make_reader(f).iter_messages(topics=[lidar, cameras])`` over the whole file: reading and
  decompressing every chunk and yielding the undecoded messages (the floor for any reader of this file);
- dataset: ``McapDataset.get_data_info(i)`` for every sample in order (index lookup, chunk decompression, CDR
  decoding, PointCloud2 -> (P, F) float32, PNG/JPEG decoding to RGB, CameraInfo, TF lookups), and in a shuffled
  order (random access, each sample decompressing the chunks it needs).

``ratio = dataset time / raw time`` is the decoding overhead: what turning messages into the arrays a
pipeline needs costs on top of getting the bytes. Dataset construction (indexing, the one pass reading header
stamps and TF) is reported apart. Run: ``python benchmarks/bench_mcap.py [--frames 20] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _machine() -> str:
    import mcap

    try:
        from importlib.metadata import version

        mv = version("mcap")
    except Exception:  # importlib metadata absent for a vendored copy
        mv = getattr(mcap, "__version__", "?")
    from _common import cpu_name

    cpu = cpu_name()
    return (f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, numpy {np.__version__}, "
            f"mcap {mv}")


def _make_file(tmp: Path, frames: int, cameras: int) -> tuple[Path, dict]:
    from nsmae.datasets.infos import load_infos
    from nsmae.datasets.mcap import export_infos_to_mcap
    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset

    root = tmp / "synthetic"
    generate_dataset(root, SyntheticConfig(scenes=1, frames_per_scene=frames, cameras=cameras, seed=0, val_scenes=0,
                                           sweeps=0), workers=1, progress=False)
    out = tmp / "bench.mcap"
    export_infos_to_mcap(root / "infos_train.json", out)
    meta = load_infos(root / "infos_train.json")["metainfo"]
    topics = dict(lidar=dict(topic="/LIDAR_TOP/points", features=meta["point_features"], drop_invalid=False),
                  cameras={c: dict(image_topic=f"/{c}/image/compressed", info_topic=f"/{c}/camera_info")
                           for c in meta["cameras"]},
                  ego_frame="base_link", global_frame="map")
    return out, topics


def _raw(path: Path, topics: list[str]) -> tuple[float, int, int]:
    from mcap.reader import make_reader

    t = time.perf_counter()
    n = nbytes = 0
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=topics):
            n += 1
            nbytes += len(msg.data)
    return time.perf_counter() - t, n, nbytes


def _dataset(ds, order) -> float:
    for fi in ds._files:
        fi.index.close()  # cold chunk cache
    t = time.perf_counter()
    for i in order:
        ds.get_data_info(int(i))
    return time.perf_counter() - t


def _image_decode(ds) -> float:
    """Seconds to decode every sample's compressed images alone (cv2.imdecode), the part no reader avoids."""
    import cv2

    blobs = []
    for i in range(len(ds)):
        f = ds._files[int(ds._s_file[i])]
        for p in ds._s_cam[i]:
            msg = f.decoder(int(p)).image(f.index.read(int(p)))
            if msg.compressed:
                blobs.append(np.frombuffer(msg.data, np.uint8))
    t = time.perf_counter()
    for b in blobs:
        cv2.imdecode(b, cv2.IMREAD_COLOR)
    return time.perf_counter() - t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--file", default=None, help="an MCAP file (default: a synthetic one is generated)")
    p.add_argument("--config", default=None, help="with --file: Python config defining mcap_topics")
    p.add_argument("--frames", type=int, default=20, help="synthetic keyframes")
    p.add_argument("--cameras", type=int, default=6, help="synthetic cameras")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from nsmae.datasets.mcap import McapDataset

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.file:
            if not args.config:
                p.error("--file needs --config (a Python config defining mcap_topics)")
            from nsmae.config import Config

            path, topics = Path(args.file), dict(Config.fromfile(args.config).to_dict()["mcap_topics"])
        else:
            path, topics = _make_file(tmp, args.frames, args.cameras)
        t = time.perf_counter()
        ds = McapDataset(path, **topics, index_cache=tmp / "index")
        t_build = time.perf_counter() - t
        want = [ds.lidar.topic] + [c.image_topic for c in ds.cameras]
        raws = [_raw(path, want) for _ in range(args.repeats)]
        t_raw = statistics.median(r[0] for r in raws)
        n_msgs, n_bytes = raws[0][1], raws[0][2]
        rng = np.random.default_rng(0)
        seq = [_dataset(ds, range(len(ds))) for _ in range(args.repeats)]
        rnd = [_dataset(ds, rng.permutation(len(ds))) for _ in range(args.repeats)]
        t_seq, t_rnd = statistics.median(seq), statistics.median(rnd)
        n = len(ds)
        r0 = ds.get_data_info(0)
        t_img = statistics.median(_image_decode(ds) for _ in range(args.repeats))
        print(f"machine: {_machine()}")
        print(f"file: {path.name if args.file else 'synthetic export'}, {path.stat().st_size / 2 ** 20:.1f} MiB, "
              f"{len(ds._files[0].index.chunk_start)} chunks; {n} samples of 1 lidar + {len(ds.cameras)} cameras "
              f"({r0['points'].shape[0]} points, images {r0['img_shape'][0].tolist() if len(ds.cameras) else '-'})")
        print(f"dataset construction (index + header stamps + TF, once): {t_build * 1e3:.0f} ms")
        print(f"raw mcap iter_messages: {n_msgs} messages ({n_bytes / 2 ** 20:.1f} MiB) in {t_raw * 1e3:.1f} ms = "
              f"{n / t_raw:.1f} samples/s equivalent")
        print(f"McapDataset sequential: {n / t_seq:.1f} samples/s ({t_seq / n * 1e3:.1f} ms/sample), "
              f"ratio to raw {t_seq / t_raw:.2f}x")
        print(f"McapDataset random order: {n / t_rnd:.1f} samples/s ({t_rnd / n * 1e3:.1f} ms/sample), "
              f"ratio to raw {t_rnd / t_raw:.2f}x")
        print(f"  of which image decoding alone (cv2.imdecode of the same bytes, what LoadMultiViewImages pays for "
              f"files too): {t_img / n * 1e3:.1f} ms/sample")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
