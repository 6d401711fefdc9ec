"""Run logs: a text log, JSON lines of every logged scalar, console lines and TensorBoard.

Only rank 0 writes files. ``<work_dir>/<timestamp>.log`` holds the text log and
``<work_dir>/<timestamp>.log.json`` one JSON object per line (``mode`` is
``train`` or ``val``, with ``epoch``, ``iter`` and the scalars), the layout
mmdetection3d users plot their curves from. TensorBoard scalars go to
``<work_dir>/tf_logs`` when the ``tensorboard`` package is installed.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from nsmae.runner.dist import is_main_process


class _TqdmHandler(logging.Handler):
    """Console handler that prints above an active progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # logging must never kill training
            self.handleError(record)


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


class RunLogger:
    """Console + file logging for one run (a no-op writer on ranks other than 0)."""

    def __init__(self, work_dir: str | os.PathLike | None, name: str = "nsmae"):
        self.main = is_main_process()
        self.logger = logging.getLogger(f"{name}.{id(self)}")
        self.logger.setLevel(logging.INFO)
        self.logger.propagate = False
        fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%Y-%m-%d %H:%M:%S")
        self._json = None
        self._tb = None
        if self.main:
            console = _TqdmHandler()
            console.setFormatter(fmt)
            self.logger.addHandler(console)
        if self.main and work_dir is not None:
            stamp = time.strftime("%Y%m%d_%H%M%S")
            work_dir = Path(work_dir)
            self.log_file = work_dir / f"{stamp}.log"
            self.json_file = work_dir / f"{stamp}.log.json"
            fh = logging.FileHandler(self.log_file, delay=True)  # created by the first line: no empty logs
            fh.setFormatter(fmt)
            self.logger.addHandler(fh)
            self._json_pending = True  # opened by the first scalars() call, for the same reason
            self._tb_dir = work_dir / "tf_logs"

    def info(self, msg: str) -> None:
        self.logger.info(msg)

    def warning(self, msg: str) -> None:
        self.logger.warning(msg)

    def error(self, msg: str) -> None:
        self.logger.error(msg)

    def scalars(self, mode: str, step: int, values: dict, **context) -> None:
        """One JSON line (and TensorBoard points) for ``values`` at global ``step``."""
        if not self.main:
            return
        if getattr(self, "_json_pending", False):
            self._json_pending = False
            self._json = open(self.json_file, "a", buffering=1)
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self._tb_dir))
            except Exception:  # tensorboard is optional
                self._tb = None
        if self._json is not None:
            rec = {"mode": mode, **context, "step": step, **{k: _json_safe(v) for k, v in values.items()}}
            self._json.write(json.dumps(rec) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                if isinstance(v, int | float):
                    self._tb.add_scalar(f"{mode}/{k}", v, step)

    def close(self) -> None:
        self._json_pending = False
        for h in list(self.logger.handlers):
            h.close()
            self.logger.removeHandler(h)
        if self._json is not None:
            self._json.close()
            self._json = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
