"""Exceptions raised for bad input: configs, registries, checkpoints, data.

Every error a user can cause by what they pass in derives from
:class:`NsmaeError`. The command-line entry points print such an error as one
paragraph (no traceback) and exit non-zero; any other exception is a bug and
keeps its traceback.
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


class NonFiniteLossError(NsmaeError, FloatingPointError):
    """A loss term became NaN or infinite; the message names the step, terms and samples."""
