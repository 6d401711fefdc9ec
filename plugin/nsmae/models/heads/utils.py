"""Helpers the detection heads share."""

from __future__ import annotations

from collections.abc import Mapping

from nsmae.errors import ConfigError

__all__ = ["merge_cfg"]


def merge_cfg(defaults: Mapping, given: Mapping | None, what: str, who: str) -> dict:
    """``defaults`` updated by the user's ``given`` (``train_cfg``, ``test_cfg``, a loss dict), one nested level deep.

    A key whose default is a dict is merged key by key (``given`` may set part of it); any other value is
    replaced. Keys not in ``defaults`` are a :class:`ConfigError` naming ``who`` (the head) and ``what`` (the
    argument), so a typo does not silently fall back to a default. ``defaults`` is not modified.
    """
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in defaults.items()}
    if given is None:
        return out
    if not isinstance(given, Mapping):
        raise ConfigError(f"{who}: {what} must be a dict, got {type(given).__name__}")
    unknown = set(given) - set(defaults)
    if unknown:
        raise ConfigError(f"{who}: unknown {what} keys {sorted(unknown)}; accepted: {sorted(defaults)}")
    for key, value in given.items():
        if isinstance(defaults[key], Mapping):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{who}: {what}.{key} must be a dict, got {value!r}")
            unknown = set(value) - set(defaults[key])
            if unknown:
                raise ConfigError(f"{who}: unknown {what}.{key} keys {sorted(unknown)}; accepted: "
                                  f"{sorted(defaults[key])}")
            out[key].update(value)
        else:
            out[key] = value
    return out
