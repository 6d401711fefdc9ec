"""Exceptions raised for bad input: configs, registries, checkpoints, data.

Every error a user can cause by what they pass in derives from
:class:`NsmaeError`. The command-line entry points print such an error as one
paragraph (no traceback) and exit non-zero; any other exception is a bug and
keeps its traceback.

The rule for choosing: raise an :class:`NsmaeError` subclass only where the
cause is something the user supplied -- a config value or two config entries
that disagree, a data or info file, a batch key that the config's pipeline did
not make, a command-line argument -- and say in the message what to change.
A check of what calling code hands over (a tensor of the wrong shape, dtype or
device, a wrong-typed argument: an internal contract of an op or a module's
``forward``) raises ``ValueError`` (wrong value or shape) or ``TypeError``
(wrong type), so that a bug in new code shows its traceback instead of reading
like a bad dataset.
"""


class NsmaeError(Exception):
    """Base class of errors caused by the user's input (configs, files, arguments)."""


class ConfigError(NsmaeError, ValueError):
    """A config file or override is missing, malformed or inconsistent."""


class RegistryError(NsmaeError, KeyError):
    """A name is unknown to a registry, or registered twice."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class BuildError(NsmaeError, TypeError):
    """Building an object from a config dict failed; ``__cause__`` holds the original error."""


class CheckpointError(NsmaeError, RuntimeError):
    """A checkpoint cannot be read, is truncated, or does not fit the model."""


class DataError(NsmaeError, ValueError):
    """A data file, info file or sample is missing or malformed."""


class DivergenceError(NsmaeError, FloatingPointError):
    """Training diverged: a loss, gradient, parameter or buffer became non-finite, or the loss exploded."""


class NonFiniteLossError(DivergenceError):
    """A loss term became NaN or infinite (or exploded); the message names the step, terms and samples."""
