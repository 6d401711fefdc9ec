"""What the metric readers share for checking hand-written input: a problem collector and JSON value checks.

Why a collector: a submission or label folder is usually written by someone else's code, and a reader that
stops at the first bad box makes its user rerun once per mistake. The readers of
:mod:`nsmae.evaluation.nuscenes` and :mod:`nsmae.evaluation.kitti` therefore note every problem in an
:class:`InputProblems` and raise them together, as one :class:`InputDataError` (a
:class:`~nsmae.errors.DataError`, so the command lines print it without a traceback and exit 2). Each problem is
one self-contained line: the file (or the argument) it is in, where in it (sample token / frame, box, field),
the bad value and what was expected.

Why the type checks: NumPy converts ``"1"`` and ``true`` to 1.0 without a word (``np.array(["1"], float)``), so
a JSON file whose numbers are strings or booleans would be scored as if it were right. :func:`number_type_ok`
says whether a Python value's type is a real number (int, float or a NumPy number, never a bool); the readers
check the set of types of all values at once and look at single values only when that set holds a bad one.
"""

from __future__ import annotations

import json
import numbers
from typing import Any

import numpy as np

from nsmae.errors import DataError, NsmaeError

__all__ = ["MAX_LISTED", "InputDataError", "InputProblems", "cli_error_text", "describe", "number_type_ok"]

#: How many problems an error lists; the rest are counted.
MAX_LISTED = 20

_TYPE_OK: dict[type, bool] = {}


class InputDataError(DataError):
    """Several problems of the user's input at once: ``problems`` (the listed ones) and their ``total``."""

    def __init__(self, message: str, problems: list[str], total: int):
        super().__init__(message)
        self.problems = problems
        self.total = total


class InputProblems:
    """Collects the problems of one input (up to ``limit`` listed, all counted) and raises them as one error.

    Args:
        what: the input as the error's first line names it ("gt.json and pred.json").
        limit: how many problems the error lists.
    """

    def __init__(self, what: str, limit: int = MAX_LISTED):
        self.what = what
        self.limit = limit
        self.listed: list[str] = []
        self.total = 0

    def add(self, problem: str) -> None:
        """Note one problem (a line naming the file, the place, the value and what was expected)."""
        self.total += 1
        if len(self.listed) < self.limit:
            self.listed.append(" ".join(problem.split()))

    def __len__(self) -> int:
        return self.total

    def __bool__(self) -> bool:
        return self.total > 0

    def error(self) -> InputDataError:
        """The error of the problems noted so far: the problem itself when there is one, else a list."""
        if self.total == 1:
            return InputDataError(self.listed[0], list(self.listed), 1)
        head = f"{self.total} problems in {self.what}"
        head += f" (the first {len(self.listed)} are listed):" if self.total > len(self.listed) else ":"
        lines = [head] + [f"  - {p}" for p in self.listed]
        if self.total > len(self.listed):
            lines.append(f"  ... and {self.total - len(self.listed)} more")
        return InputDataError("\n".join(lines), list(self.listed), self.total)

    def raise_if_any(self) -> None:
        """Raise :meth:`error` when a problem was noted."""
        if self.total:
            raise self.error()


def number_type_ok(t: type) -> bool:
    """Whether values of type ``t`` are real numbers: int, float, NumPy numbers; not bool (JSON ``true``), str."""
    ok = _TYPE_OK.get(t)
    if ok is None:
        ok = issubclass(t, (numbers.Real, np.integer, np.floating)) and not issubclass(t, (bool, np.bool_))
        _TYPE_OK[t] = ok
    return ok


def describe(value: Any, kind: bool = False, limit: int = 80) -> str:
    """A value as its JSON text (``"1"``, ``true``, ``null``, ``[1, 2]``), at most ``limit`` characters.

    With ``kind``, where a number was expected, a string, boolean or object says so too (``"1" (a string)``):
    ``"1"`` and ``1`` look alike in a message.
    """
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    name = None
    if kind:
        name = "a boolean" if isinstance(value, (bool, np.bool_)) else {str: "a string", dict: "an object",
                                                                         list: "a list"}.get(type(value))
    return f"{text} ({name})" if name else text


def cli_error_text(e: NsmaeError) -> str:
    """What a command line prints for a bad-input error: one line, or a head line and one line per problem."""
    if isinstance(e, InputDataError) and e.total > 1:
        return "error: " + str(e)
    return f"error: {' '.join(str(e).split())}"
