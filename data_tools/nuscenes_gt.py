#!/usr/bin/env python
"""Write the ground-truth JSON that ``python -m nsmae.evaluation.nuscenes --gt`` reads, from an info file.

    python data_tools/nuscenes_gt.py --data-root data/synthetic_study --ann-file infos_val.json --out gt.json
    python -m nsmae.evaluation.nuscenes --gt gt.json --pred work_dirs/<run>/results_nusc.json

The boxes are the ones ``NuScenesMetric`` scores during training (``MultiModalDataset.get_nusc_gt``: the ten
nuScenes classes, in the global frame, velocity null where unknown), so a submission written by ``test.py --out``
scores the same offline as in the run.
"""

from __future__ import annotations

import argparse
import sys

from tqdm import tqdm

from nsmae import register_all_modules
from nsmae.datasets import MultiModalDataset
from nsmae.errors import NsmaeError
from nsmae.fileio import atomic_write_json


def make_gt(data_root: str, ann_file: str) -> dict:
    """``{"samples": {token: {"ego_translation": [x, y, z]}}, "results": {token: [GT box dicts]}}``."""
    ds = MultiModalDataset(data_root=data_root, ann_file=ann_file, pipeline=[], test_mode=False)
    samples, results = {}, {}
    for i in tqdm(range(len(ds)), desc="ground truth", disable=not sys.stderr.isatty()):
        g = ds.get_nusc_gt(i)
        samples[g["sample_token"]] = {"ego_translation": g["ego_translation"]}
        results[g["sample_token"]] = g["gt_nusc_boxes"]
    return {"samples": samples, "results": results}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", required=True, help="the dataset root the info file's paths are relative to")
    p.add_argument("--ann-file", required=True, help="the info file (JSON), e.g. infos_val.json")
    p.add_argument("--out", required=True, help="where to write the ground-truth JSON")
    args = p.parse_args(argv)
    register_all_modules()
    try:
        gt = make_gt(args.data_root, args.ann_file)
        atomic_write_json(args.out, gt, indent=None)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = sum(len(v) for v in gt["results"].values())
    print(f"wrote {len(gt['samples'])} samples and {n} boxes to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
