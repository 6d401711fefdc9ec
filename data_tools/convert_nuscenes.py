"""Convert a nuScenes release (its JSON tables, no devkit needed) into nsmae info files.

    python data_tools/convert_nuscenes.py --root DATA --version v1.0-trainval --out infos/ [--max-sweeps 9]

Writes ``infos_train.json`` / ``infos_val.json`` (``infos_test.json`` for
``v1.0-test``) in ``--out``, split by the official scene lists; paths inside are
relative to ``--root`` (the ``data_root`` of the dataset config). With the map
expansion (``DATA/maps/expansion/<location>.json``) the BEV map layers are
rasterised into ``DATA/<--map-dir>/<token>.npz``; without it the converter says
so and the samples carry no map. Everything is in nsmae's lidar frame (x forward,
y left); the point files stay as they are (see docs/dataset_format.md). A bad
input prints one ``error:`` line and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from nsmae.errors import NsmaeError


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--root", required=True, help="nuScenes root (samples/, sweeps/, maps/, <version>/)")
    p.add_argument("--version", default="v1.0-trainval",
                   help="release folder: v1.0-trainval, v1.0-mini, v1.0-test (or another nuScenes-format folder "
                        "with --val-scenes)")
    p.add_argument("--out", required=True, help="folder for the info files")
    p.add_argument("--max-sweeps", type=int, default=9, help="previous lidar sweeps listed per keyframe")
    p.add_argument("--val-scenes", default=None,
                   help="text file of validation scene names (one a line; every other scene is train) for a "
                        "release without an official split")
    p.add_argument("--no-check-files", action="store_true",
                   help="do not check that every lidar, sweep and image file exists")
    p.add_argument("--no-maps", action="store_true", help="do not rasterise the map layers")
    p.add_argument("--map-dir", default="maps/nsmae", help="folder under --root for the BEV map rasters")
    p.add_argument("--map-range", type=float, default=50.0, help="rasters cover [-r, r]^2 metres around the lidar")
    p.add_argument("--map-resolution", type=float, default=0.5, help="raster cell, metres")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def _read_scene_list(path: str) -> list[str]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise NsmaeError(f"--val-scenes {path} cannot be read: {e}") from e
    names = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if not names:
        raise NsmaeError(f"--val-scenes {path} lists no scene names")
    return names


def main(argv=None) -> int:
    args = parse_args(argv)
    from nsmae.datasets.converters.nuscenes import convert_nuscenes, load_tables

    try:
        if args.max_sweeps < 0:
            raise NsmaeError(f"--max-sweeps must be 0 or more, got {args.max_sweeps}")
        if args.map_range <= 0 or args.map_resolution <= 0:
            raise NsmaeError(f"--map-range and --map-resolution must be positive, got {args.map_range} and "
                             f"{args.map_resolution}")
        if not Path(args.root).is_dir():
            raise NsmaeError(f"--root {args.root} is not a directory")
        splits = None
        if args.val_scenes is not None:
            val = set(_read_scene_list(args.val_scenes))
            names = [sc["name"] for sc in load_tables(args.root, args.version, tables=("scene",)).rows("scene")]
            unknown = sorted(val - set(names))
            if unknown:
                raise NsmaeError(f"--val-scenes {args.val_scenes}: scenes {unknown[:5]} are not in "
                                 f"{Path(args.root) / args.version / 'scene.json'}")
            splits = {"train": [n for n in names if n not in val], "val": sorted(val)}
        progress = None
        if not args.no_progress:
            from tqdm import tqdm

            def progress(it, total, desc):
                return tqdm(it, total=total, desc=desc, unit="sample", dynamic_ncols=True)

        r = args.map_range
        start = time.perf_counter()
        summary = convert_nuscenes(args.root, args.version, args.out, max_sweeps=args.max_sweeps, splits=splits,
                                   check_files=not args.no_check_files, with_maps=not args.no_maps,
                                   map_dir=args.map_dir, map_range=(-r, -r, r, r),
                                   map_resolution=args.map_resolution, progress=progress)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    counts = ", ".join(f"{n} {k}" for k, n in summary["samples"].items())
    print(f"converted {args.version} ({counts} samples) in {elapsed:.1f} s")
    for split, path in summary["files"].items():
        print(f"  {split}: {path}")
    print("  boxes per class: " + ", ".join(f"{k} {v}" for k, v in summary["boxes"].items()))
    maps = summary["maps"]
    print("  map layers: " + (", ".join(f"{loc} {'yes' if ok else 'absent'}" for loc, ok in maps.items()) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
