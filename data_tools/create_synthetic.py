"""Generate the procedural multi-camera + lidar driving dataset (nsmae's embedded default).

    python data_tools/create_synthetic.py --out data/synthetic --scenes 20 --frames-per-scene 20 \\
        --cameras 6 --image-size 128 352 --seed 0 --workers 2

Writes ``infos_train.json`` / ``infos_val.json`` (docs/dataset_format.md), camera PNGs, lidar
``.bin`` sweeps and BEV map rasters. The same seed and settings give byte-identical files whatever
``--workers`` is. Re-running into the same folder replaces the dataset (files of the earlier run
that the new one does not produce are removed).
"""

from __future__ import annotations

import os

# One BLAS thread per process: the generator is vectorised NumPy run in several processes.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from nsmae.errors import NsmaeError  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="data/synthetic", help="dataset root to write")
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--frames-per-scene", type=int, default=20, help="keyframes per scene")
    p.add_argument("--cameras", type=int, default=6, help="cameras of the nuScenes rig (1-6)")
    p.add_argument("--image-size", type=int, nargs=2, default=(128, 352), metavar=("H", "W"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="processes (frames are spread over them)")
    p.add_argument("--val-scenes", type=int, default=None,
                   help="scenes in infos_val.json (the last ones); default 20 %% of the scenes")
    p.add_argument("--lidar-beams", type=int, default=32)
    p.add_argument("--azimuth-res", type=float, default=0.4, help="lidar azimuth step, degrees")
    p.add_argument("--max-range", type=float, default=70.0, help="lidar range, metres")
    p.add_argument("--sweeps", type=int, default=9, help="previous lidar sweeps listed per keyframe")
    p.add_argument("--lidar-hz", type=float, default=20.0, help="lidar sweep rate")
    p.add_argument("--keyframe-hz", type=float, default=2.0, help="keyframe rate (lidar-hz / keyframe-hz integer)")
    p.add_argument("--map-resolution", type=float, default=0.5, help="BEV map raster cell, metres")
    p.add_argument("--map-range", type=float, default=50.0, help="BEV rasters cover [-r, r]^2 metres")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="photometric / range / intensity noise and lidar dropout")
    p.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=True, help="sun shadows in images")
    p.add_argument("--label-range", type=float, default=80.0, help="label boxes within this BEV distance")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset

    try:
        config = SyntheticConfig(
            scenes=args.scenes, frames_per_scene=args.frames_per_scene, cameras=args.cameras,
            image_size=tuple(args.image_size), seed=args.seed, val_scenes=args.val_scenes,
            lidar_beams=args.lidar_beams, azimuth_res=args.azimuth_res, max_range=args.max_range,
            sweeps=args.sweeps, lidar_hz=args.lidar_hz, keyframe_hz=args.keyframe_hz,
            map_resolution=args.map_resolution, map_range=args.map_range, noise=args.noise,
            shadows=args.shadows, label_range=args.label_range,
        )
        if args.workers < 0:
            raise NsmaeError(f"--workers must be 0 or more, got {args.workers}")
        start = time.perf_counter()
        summary = generate_dataset(args.out, config, workers=args.workers, progress=not args.no_progress)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    frames = summary["frames"]
    total = sum(frames.values())
    print(f"wrote {total} frames ({frames['train']} train, {frames['val']} val) to {summary['root']} "
          f"in {elapsed:.1f} s ({total / max(elapsed, 1e-9):.2f} frames/s)")
    print(f"  infos: {summary['root']}/infos_train.json, {summary['root']}/infos_val.json")
    print("  boxes per class: " + ", ".join(f"{k} {v}" for k, v in summary["boxes"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
