"""The metric contract the runner evaluates with.

A metric is registered in ``METRICS`` and built from ``val_evaluator`` /
``test_evaluator`` in the config. During evaluation the runner calls
``process(batch, predictions)`` once per batch, on every rank, where
``predictions`` is the list ``model.predict(batch)`` returned (one entry per
sample). ``process`` appends whatever ``compute_metrics`` needs to
``self.results`` (plain Python / NumPy objects: they are gathered across DDP
ranks). The runner then gathers ``results`` from all ranks, calls
``compute_metrics(results)`` on every rank and uses the returned flat
``dict[str, float]`` for logging, best-checkpoint selection and early stopping.
With ``test.py --out``, ``format_results(results, out)`` then writes the benchmark's own files
(a nuScenes submission, KITTI label files) from the same gathered results.
"""

from __future__ import annotations

import os
from typing import Any


class BaseMetric:
    """Accumulates per-sample results and reduces them to named scalars.

    Args:
        prefix: optional prefix added to every returned metric name ("val/").
    """

    def __init__(self, prefix: str | None = None):
        self.prefix = prefix
        self.results: list[Any] = []

    def reset(self) -> None:
        self.results = []

    def process(self, batch: dict, predictions: list) -> None:
        """Store what ``compute_metrics`` needs from one batch."""
        raise NotImplementedError

    def compute_metrics(self, results: list) -> dict[str, float]:
        """Reduce the gathered results of all ranks to named scalars."""
        raise NotImplementedError

    def format_results(self, results: list, out: str | os.PathLike) -> str | None:
        """Write the benchmark's own files of the gathered ``results`` beside ``out`` (``test.py --out``).

        Called on the main rank after the evaluation run; returns a line saying what was written, or None
        (the default: a metric without an official submission format writes nothing).
        """
        return None

    def evaluate(self, results: list | None = None) -> dict[str, float]:
        """``compute_metrics`` on ``results`` (default: this rank's own), with the prefix applied."""
        metrics = self.compute_metrics(self.results if results is None else results)
        if self.prefix:
            metrics = {f"{self.prefix}{k}": v for k, v in metrics.items()}
        return metrics
