"""``python -m nsmae.evaluation.kitti``: score a folder of prediction label files against a label folder::

    python -m nsmae.evaluation.kitti --gt-dir label_2 --pred-dir pred_2 [--split val.txt] [--out m.json]

writes ``{"Car": {"bbox": [easy, moderate, hard], "bev": [...], "3d": [...]}, ...}`` (AP_R40 in percent).

Which frames: every label file of ``--gt-dir``, or the frames ``--split`` lists (each needs a label file). A
frame without a prediction file has no detections. A prediction file for a frame without a label file is an
error -- a misnamed file would otherwise be dropped without a word -- unless ``--split`` says which frames
are evaluated; then prediction files of other frames are left out, and the summary line counts them.

Every file is validated before anything is scored (:func:`~nsmae.evaluation.kitti.metric.check_kitti_annos`:
columns, numbers, known object types, box sizes > 0), and every problem of every file is reported at once:
bad input is one line on stderr (or, for several problems, a head line and one line per problem naming the
file and line, the first 20 listed) and exit status 2, as argparse exits for bad arguments.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nsmae.errors import DataError, NsmaeError
from nsmae.evaluation.kitti.format import format_table
from nsmae.evaluation.kitti.metric import check_kitti_annos, evaluate_kitti
from nsmae.evaluation.validate import InputProblems, cli_error_text
from nsmae.fileio import atomic_write_json
from nsmae.structures import empty_kitti_anno, read_kitti_label

__all__ = ["main"]

# The columns of a label line (read_kitti_label's order), for the messages of the syntax check.
_COLUMNS = ("type", "truncated", "occluded", "alpha", "bbox_left", "bbox_top", "bbox_right", "bbox_bottom",
            "height", "width", "length", "x", "y", "z", "rotation_y", "score")


def _frame_ids(gt_dir: Path, split: Path | None, problems: InputProblems) -> list[str]:
    """The frames to evaluate: ``split``'s lines (each must have a label file) or every label file."""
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
            problems.add(f"{split}:{lineno}: frame {frame!r} has no label file {gt_dir / (frame + '.txt')}")
            continue
        ids.append(frame)
    if not ids and not problems:
        raise DataError(f"{split}: no frame ids")
    return ids


def _label_lines(path: Path) -> list[int]:
    """The line numbers of the non-blank lines of a label file (row i of its annotation is on line [i])."""
    return [n for n, line in enumerate(path.read_text().splitlines(), start=1) if line.split()]


def _syntax_problems(path: Path, with_score: bool) -> list[str]:
    """Every column-count and number problem of a label file (``read_kitti_label`` stops at the first)."""
    try:
        text = path.read_text()
    except OSError as e:
        return [f"{path}: cannot read KITTI label file: {e.strerror or e}"]
    out, ncols, first = [], None, None
    allowed = (16,) if with_score else (15, 16)
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in allowed or (ncols is not None and len(fields) != ncols):
            want = (f"{ncols}, like line {first}" if ncols is not None and len(fields) in allowed
                    else "16 (with score)" if with_score else "15 (or 16 with a score)")
            out.append(f"{path}:{lineno}: expected {want} columns, got {len(fields)}")
            continue
        ncols, first = (ncols, first) if ncols is not None else (len(fields), lineno)
        for c in range(1, len(fields)):
            where = f"{path}:{lineno}: field '{_COLUMNS[c]}' (column {c + 1})"
            try:
                v = float(fields[c])
            except ValueError:
                out.append(f"{where} is not a number: {fields[c]!r}; expected a number")
                continue
            if not math.isfinite(v):
                out.append(f"{where} is {fields[c]!r}; expected a finite number")
            elif c == 2 and v != int(v):
                out.append(f"{where} must be an integer: {fields[c]!r}; expected an occlusion level 0-3 (-1: DontCare)")
    return out


def _read(path: Path, with_score: bool, problems: InputProblems) -> dict[str, np.ndarray] | None:
    """A label file, or None after noting all of its syntax problems."""
    try:
        return read_kitti_label(path, with_score=with_score)
    except DataError as e:
        found = _syntax_problems(path, with_score) or [str(e)]
        for p in found:
            problems.add(p)
        return None


def _load(args: argparse.Namespace) -> tuple[list[dict], list[dict], int, int]:
    """The validated labels and predictions of the evaluated frames, the number of frames without a
    prediction file and the number of prediction files left out by ``--split``; one error for all problems."""
    problems = InputProblems(f"{args.gt_dir} and {args.pred_dir}")
    ids = _frame_ids(args.gt_dir, args.split, problems)
    pred_files = {p.stem: p for p in args.pred_dir.glob("*.txt")}
    evaluated = set(ids)
    outside = sorted(set(pred_files) - evaluated)
    if args.split is None:
        for frame in outside:
            problems.add(f"{pred_files[frame]}: a prediction for frame {frame!r}, which has no label file "
                         f"{args.gt_dir / (frame + '.txt')}; expected predictions of labelled frames only (or pass "
                         f"--split FILE to evaluate just the frames it lists)")
    gt_paths = [args.gt_dir / f"{i}.txt" for i in ids]
    dt_paths = [pred_files.get(i) for i in ids]
    gts = [_read(p, False, problems) for p in gt_paths]
    dts = [_read(p, True, problems) if p is not None else empty_kitti_anno(with_score=True) for p in dt_paths]
    lines: dict[Path, list[int]] = {}

    def locate(paths: list[Path | None], keep: list[int]):
        def at(k: int, row: int) -> str:
            path = paths[keep[k]]
            if path not in lines:  # read again only for a file with a problem
                lines[path] = _label_lines(path)
            return f"{path}:{lines[path][row]}"
        return at

    for annos, paths, prediction in ((gts, gt_paths, False), (dts, dt_paths, True)):
        keep = [k for k, a in enumerate(annos) if a is not None]
        check_kitti_annos([annos[k] for k in keep], prediction, lambda k, p=paths, kp=keep: str(p[kp[k]]),
                          locate(paths, keep), problems)
    problems.raise_if_any()
    missing = sum(p is None for p in dt_paths)
    return gts, dts, missing, len(outside) if args.split is not None else 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nsmae.evaluation.kitti``: score a prediction folder against a label folder; exit 2 on bad input."""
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
    parser.add_argument("--split", type=Path, help="file of frame ids, one a line (default: every gt file); "
                                                   "prediction files of other frames are then left out")
    parser.add_argument("--out", type=Path, help="write the metrics JSON here (atomically)")
    args = parser.parse_args(argv)
    try:
        for label, d in (("--gt-dir", args.gt_dir), ("--pred-dir", args.pred_dir)):
            if not d.is_dir():
                raise DataError(f"{label} {d} is not a folder")
        gt_annos, dt_annos, missing, outside = _load(args)
        result = evaluate_kitti(gt_annos, dt_annos)
        note = f", {outside} prediction files of frames outside --split left out" if outside else ""
        print(f"KITTI AP_R40 (%) on {len(gt_annos)} frames ({missing} without a prediction file{note})")
        print(format_table(result))
        if args.out is not None:
            try:
                atomic_write_json(args.out, result, indent=2)
            except OSError as e:
                raise DataError(f"cannot write the metrics file {str(args.out)!r}: {e.strerror or e}") from e
            print(f"wrote {args.out}")
    except NsmaeError as e:
        print(cli_error_text(e), file=sys.stderr)
        return 2
    return 0
