"""``python -m nsmae.evaluation.kitti``: score a folder of prediction label files against a label folder::

    python -m nsmae.evaluation.kitti --gt-dir label_2 --pred-dir pred_2 [--split val.txt] [--out m.json]

writes ``{"Car": {"bbox": [easy, moderate, hard], "bev": [...], "3d": [...]}, ...}`` (AP_R40 in percent); a
frame without a prediction file has no detections. Bad input is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from nsmae.errors import DataError, NsmaeError
from nsmae.evaluation.kitti.format import format_table
from nsmae.evaluation.kitti.metric import evaluate_kitti
from nsmae.fileio import atomic_write_json
from nsmae.structures import empty_kitti_anno, read_kitti_label

__all__ = ["main"]


def _frame_ids(gt_dir: Path, split: Path | None) -> list[str]:
    if split is None:
        ids = sorted(p.stem for p in gt_dir.glob("*.txt"))
        if not ids:
            raise DataError(f"{gt_dir}: no .txt label files")
        return ids
    try:
        lines = split.read_text().splitlines()
    except OSError as e:
        raise DataError(f"{split}: cannot read split file: {e.strerror or e}") from e
    ids = []
    for lineno, line in enumerate(lines, start=1):
        frame = line.strip()
        if not frame:
            continue
        if not (gt_dir / f"{frame}.txt").is_file():
            raise DataError(
                f"{split}:{lineno}: frame {frame!r} has no label file {gt_dir / (frame + '.txt')}"
            )
        ids.append(frame)
    if not ids:
        raise DataError(f"{split}: no frame ids")
    return ids


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nsmae.evaluation.kitti``: score a prediction folder against a label folder."""
    parser = argparse.ArgumentParser(
        prog="python -m nsmae.evaluation.kitti",
        description="KITTI object benchmark AP_R40 (percent) for bbox, bev and 3d, as the official devkit.",
    )
    parser.add_argument(
        "--gt-dir", required=True, type=Path, help="folder of label_2 .txt files (15 columns)"
    )
    parser.add_argument(
        "--pred-dir", required=True, type=Path, help="folder of prediction .txt files (16 columns)"
    )
    parser.add_argument("--split", type=Path, help="file of frame ids, one a line (default: every gt file)")
    parser.add_argument("--out", type=Path, help="write the metrics JSON here (atomically)")
    args = parser.parse_args(argv)
    try:
        for label, d in (("--gt-dir", args.gt_dir), ("--pred-dir", args.pred_dir)):
            if not d.is_dir():
                raise DataError(f"{label} {d} is not a folder")
        ids = _frame_ids(args.gt_dir, args.split)
        gt_annos = [read_kitti_label(args.gt_dir / f"{i}.txt") for i in ids]
        dt_annos = []
        missing = 0
        for i in ids:
            pred = args.pred_dir / f"{i}.txt"
            if pred.is_file():
                dt_annos.append(read_kitti_label(pred, with_score=True))
            else:  # no prediction file: no detections in this frame
                dt_annos.append(empty_kitti_anno(with_score=True))
                missing += 1
        result = evaluate_kitti(gt_annos, dt_annos)
        print(f"KITTI AP_R40 (%) on {len(ids)} frames ({missing} without a prediction file)")
        print(format_table(result))
        if args.out is not None:
            atomic_write_json(args.out, result, indent=2)
            print(f"wrote {args.out}")
    except NsmaeError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0
