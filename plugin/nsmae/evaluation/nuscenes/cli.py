"""``python -m nsmae.evaluation.nuscenes``: score a submission JSON against a ground-truth JSON::

    python -m nsmae.evaluation.nuscenes --gt gt.json --pred pred.json [--out metrics.json] [--config cfg.json]

``data_tools/nuscenes_gt.py`` writes the ground truth from an info file. Prints
:func:`~nsmae.evaluation.nuscenes.format.format_table` and writes the metrics JSON (NaN as null). Both files
are validated as the devkit does (:func:`~nsmae.evaluation.nuscenes.format.parse_evaluation_input`; the
submission needs its ``meta`` block and a result, maybe empty, for every sample of the ground truth), and
every problem is reported at once: bad input is one line on stderr (or, for several problems, a head line and
one line per problem, the first 20 listed) and exit status 2, as argparse exits for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from nsmae.errors import DataError, NsmaeError
from nsmae.evaluation.nuscenes.format import format_table
from nsmae.evaluation.nuscenes.metric import evaluate_nuscenes
from nsmae.evaluation.validate import cli_error_text
from nsmae.fileio import atomic_write_json

__all__ = ["main"]


def _write_json_atomic(path: str, obj: Any) -> None:
    """Write the metrics JSON atomically; an unwritable path is a DataError."""
    try:
        atomic_write_json(path, obj, indent=2)
    except OSError as e:
        raise DataError(f"cannot write the metrics file {path!r}: {e.strerror or e}") from e


def _load_json(path: str, what: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise DataError(f"{what} file {path!r} cannot be read: {e.strerror or e}") from e
    except json.JSONDecodeError as e:
        raise DataError(f"{what} file {path!r} is not valid JSON: {e}") from e


def main(argv: list[str] | None = None) -> int:
    """Command line: score a submission JSON against a ground-truth JSON; exit 2 on bad input."""
    parser = argparse.ArgumentParser(
        prog="python -m nsmae.evaluation.nuscenes",
        description="nuScenes detection metrics (mAP, TP errors, NDS), detection_cvpr_2019 semantics.")
    parser.add_argument("--gt", required=True, help="ground truth JSON: {'samples': ..., 'results': ...}, as "
                                                    "data_tools/nuscenes_gt.py writes it from an info file")
    parser.add_argument("--pred", required=True, help="submission JSON: {'meta': ..., 'results': ...}")
    parser.add_argument("--out", help="write the metrics JSON here (NaN as null)")
    parser.add_argument("--config", help="JSON file of detection_cvpr_2019 keys to override")
    args = parser.parse_args(argv)
    try:
        config = _load_json(args.config, "config") if args.config else None
        metrics = evaluate_nuscenes(_load_json(args.gt, "ground truth"), _load_json(args.pred, "predictions"), config,
                                    gt_source=args.gt, pred_source=args.pred, require_meta=True)
        print(format_table(metrics))
        if args.out:
            _write_json_atomic(args.out, metrics)
    except NsmaeError as e:
        print(cli_error_text(e), file=sys.stderr)
        return 2
    return 0
