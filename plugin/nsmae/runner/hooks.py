"""Hooks: code that runs at fixed points of the training loop without touching it.

Subclass :class:`Hook`, override the methods you need, register it in
``HOOKS`` and list it in the config::

    custom_hooks = [dict(type='MyVisualisationHook', interval=100)]

Every method receives the :class:`~nsmae.runner.Runner`; hooks are called in
ascending ``priority`` (lower runs first; default 50).
"""

from __future__ import annotations

from typing import Any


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
