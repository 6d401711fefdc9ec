"""Convert the KITTI object benchmark into nsmae info files (docs/dataset_format.md, section "KITTI").

    python data_tools/convert_kitti.py --root data/kitti --out data/kitti/infos [--reduced] [--split train]

Reads ``ROOT/training/{image_2,velodyne,calib,label_2}`` (and ``testing/``), uses the official
``ROOT/ImageSets/{train,val,test}.txt`` split files when present (else every frame of
``training/`` goes into the one split named by ``--split``), and writes ``OUT/infos_<split>.json``
with paths relative to ROOT. ``--reduced`` also writes ``velodyne_reduced/`` (the points inside
image_2's field of view) and points the infos to it. Errors are one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time

from nsmae.errors import NsmaeError
from nsmae.structures import KITTI_CLASSES


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--root", required=True, help="KITTI root (with training/ [testing/ ImageSets/]); the data root")
    p.add_argument("--out", required=True, help="folder for infos_<split>.json")
    p.add_argument("--split", default="train", help="split name of all frames when there are no ImageSets files")
    p.add_argument("--reduced", action="store_true",
                   help="write velodyne_reduced/ (points inside image_2, depth > 0) and use it in the infos")
    p.add_argument("--classes", nargs="+", default=list(KITTI_CLASSES),
                   help="KITTI names that become boxes (annos.gt_*) and metainfo.classes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from nsmae.datasets.converters.kitti import convert_kitti

    start = time.perf_counter()
    try:
        summary = convert_kitti(args.root, args.out, split=args.split, reduced=args.reduced,
                                classes=args.classes, progress=not args.no_progress)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    for note in summary["notes"]:
        print(f"note: {note}")
    for name, s in summary["splits"].items():
        boxes = ", ".join(f"{k} {v}" for k, v in s["boxes"].items())
        print(f"{name}: {s['frames']} frames, {s['points']} points, boxes: {boxes} -> {s['file']}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
