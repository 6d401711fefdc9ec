"""Hooks: code that runs at fixed points of the training loop without touching it.

Subclass :class:`Hook`, override the methods you need, register it in
``HOOKS`` and list it in the config::

    custom_hooks = [dict(type='MyVisualisationHook', interval=100)]

Every method receives the :class:`~nsmae.runner.Runner`; hooks are called in
ascending ``priority`` (lower runs first; default 50). The built-in
:class:`LearningCurveHook` draws ``learning_curves.png`` with
:func:`nsmae.visualization.curves.plot_learning_curves`.
"""

from __future__ import annotations

import time
from typing import Any

from nsmae.errors import DataError
from nsmae.registry import HOOKS
from nsmae.runner.dist import is_main_process
from nsmae.visualization.curves import plot_learning_curves


class Hook:
    """Base class of training-loop hooks; every method is a no-op by default."""

    priority = 50

    def before_run(self, runner) -> None: ...

    def after_run(self, runner) -> None: ...

    def before_train_epoch(self, runner) -> None: ...

    def after_train_epoch(self, runner) -> None: ...

    def before_train_iter(self, runner, batch_idx: int, batch: dict) -> None: ...

    def after_train_iter(self, runner, batch_idx: int, batch: dict, outputs: dict[str, Any]) -> None:
        """``outputs`` holds the loss terms as floats and ``loss``, their sum."""

    def before_val(self, runner) -> None: ...

    def after_val(self, runner, metrics: dict[str, float]) -> None: ...

    def before_save_checkpoint(self, runner, checkpoint: dict) -> None:
        """May add JSON-able or tensor entries to ``checkpoint`` (e.g. EMA weights)."""

    def after_load_checkpoint(self, runner, checkpoint: dict) -> None: ...


@HOOKS.register_module()
class LearningCurveHook(Hook):
    """Writes ``learning_curves.png`` in the work dir after every ``interval`` epochs, at most once per
    ``min_interval_s`` seconds, and at the end.

    The time bound matters for short epochs: a fine-tune on 1 % of the labels has one batch per epoch, and
    re-plotting the whole log after every iteration made an iteration 3.5 s instead of 1.4 s.
    """

    priority = 90

    def __init__(self, interval: int = 1, min_interval_s: float = 60.0):
        self.interval = interval
        self.min_interval_s = float(min_interval_s)
        self._last = None

    def _plot(self, runner) -> None:
        if is_main_process():
            try:
                plot_learning_curves(runner.work_dir)
            except DataError:
                pass  # nothing logged yet

    def after_train_epoch(self, runner) -> None:
        now = time.monotonic()
        if runner.epoch % self.interval == 0 and (self._last is None or now - self._last >= self.min_interval_s):
            self._last = now
            self._plot(runner)

    def after_run(self, runner) -> None:
        self._plot(runner)
