"""Python config files: ``_base_`` inheritance, ``_delete_``, overrides, custom imports.

A config is a ``.py`` file whose top-level names are its keys::

    _base_ = ['../_base_/models/bevfusion.py', '../_base_/default_runtime.py']
    voxel_size = [0.075, 0.075, 0.2]          # shared geometry, set once
    model = dict(img_backbone=dict(type='SwinTransformer', depth=4), voxel_size=voxel_size)
    custom_imports = dict(imports=['my_encoders'], allow_failed_imports=False)

The names are mmengine's (:class:`Config`, :class:`ConfigDict`, ``fromfile``,
``merge_from_dict``, ``dump``) so that its users feel at home; the behaviour
is stricter where mmengine is silent:

- Loading. The file is compiled with its real filename, so tracebacks point
  into it, and run in a fresh namespace. Names starting with ``_`` (except
  ``_base_``) and modules, functions and classes bound at the top level are
  not keys. Every failure (missing file, syntax error, exception while
  running) is a :class:`~nsmae.errors.ConfigError` that names the file and
  line; the original exception is kept as ``__cause__``.
- ``_base_`` (a str or list of str, relative to the file's directory) is read
  from the source with ``ast`` before the file runs, so that the bases can be
  loaded first and their top-level values injected (as deep copies) into the
  child's namespace: a child may write ``model = dict(voxel_size=voxel_size)``.
  Names the child leaves bound to the injected object are not its own; an
  injected value that the child changed in place (``train_pipeline.append(...)``)
  replaces the base's value. The child's own keys are merged into the bases:
  dicts key by key, everything else (lists included) replaced, and a dict
  with ``_delete_=True`` replaces the base's dict whole. Two sibling bases
  defining the same key, and a cyclic ``_base_``, are errors.
- ``custom_imports = dict(imports=[...], allow_failed_imports=False)`` imports
  the user's plugin modules on :meth:`Config.fromfile`, after putting the
  config's directory and the working directory on ``sys.path``.
- Overrides (``--cfg-options a.b=1``, :meth:`Config.merge_from_dict`) reject
  unknown keys and mismatched types instead of silently creating a key.
  :func:`parse_cfg_options` returns :class:`CliValue` objects that keep the
  raw text next to the parsed literal, so that ``name=123`` stays the string
  ``'123'`` where the config holds a str, and is the int 123 elsewhere.
- :meth:`Config.dump` writes a loadable ``.py`` file (atomically), so that the
  merged config of every run can be stored beside its checkpoints.

Every :class:`ConfigDict` knows its dotted path in the config
(``model.render_heads[0].loss``) as the attribute ``_cfg_path``;
:mod:`nsmae.registry` puts it into its error messages.
"""

from __future__ import annotations

import ast
import copy
import difflib
import importlib
import inspect
import keyword
import math
import os
import pprint
import re
import sys
import traceback
import types
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nsmae.errors import ConfigError
from nsmae.fileio import atomic_write_text

__all__ = ["Config", "ConfigDict", "CliValue", "parse_cfg_options"]

_DELETE = "_delete_"
_BASE = "_base_"
_LINE_WIDTH = 100
_INDENT = "    "


# ---------------------------------------------------------------------------- ConfigDict
def _child_path(parent: str, key: Any) -> str:
    """The config path of ``parent[key]``: ``model.img_backbone``, ``model[3]``."""
    if isinstance(key, str):
        return f"{parent}.{key}" if parent else key
    return f"{parent}[{key!r}]"


def _convert(value: Any, path: str) -> Any:
    """Copy the containers of ``value``, turning every dict into a ConfigDict that knows its path.

    Lists and tuples are copied too (dicts inside them get ``path[i]``);
    anything else is returned as it is.
    """
    if isinstance(value, dict):
        return ConfigDict._at(path, value)
    if isinstance(value, list):
        return [_convert(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if type(value) is tuple:
        return tuple(_convert(v, f"{path}[{i}]") for i, v in enumerate(value))
    return value


def _to_plain(value: Any) -> Any:
    """``value`` with every dict (ConfigDicts included) made a plain dict, recursively."""
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_plain(v) for v in value]
    if type(value) is tuple:
        return tuple(_to_plain(v) for v in value)
    return value


def _did_you_mean(name: Any, candidates: Iterable[Any]) -> str:
    close = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=3, cutoff=0.6)
    return f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""


def _key_list(keys: Iterable[Any]) -> str:
    return ", ".join(repr(k) for k in keys) or "none"


def _restore_config_dict(path: str, items: dict) -> ConfigDict:
    """Unpickle a ConfigDict: its items are already ConfigDicts with their own paths."""
    new = ConfigDict.__new__(ConfigDict)
    object.__setattr__(new, "_cfg_path", path)
    dict.update(new, items)
    return new


class ConfigDict(dict):
    """A dict with attribute access whose nested dicts know their config path.

    ``cfg.model.type`` and ``cfg['model']['type']`` are the same item, and
    ``cfg.a = 1`` sets one. Every dict stored in a ConfigDict, also inside
    lists and tuples, is converted into a ConfigDict when it is stored (so the
    stored object is a copy). Each carries its dotted path as the instance
    attribute ``_cfg_path`` (``''`` for a root, ``model.render_heads[0]``
    below), which is not an item: it takes no part in equality, ``repr`` or
    dumps. A dict appended to a stored list in place is not converted.

    Keys that are also dict methods (``items``, ``keys``, ``get``, ``copy``,
    ``update``, ``pop``...) must be read with ``cfg['items']``.
    """

    _cfg_path: str

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__()
        object.__setattr__(self, "_cfg_path", "")
        for key, value in dict(*args, **kwargs).items():
            self[key] = value

    @classmethod
    def _at(cls, path: str, mapping: Mapping) -> ConfigDict:
        """A ConfigDict at config path ``path`` holding (converted copies of) ``mapping``'s items."""
        new = cls.__new__(cls)
        object.__setattr__(new, "_cfg_path", path)
        for key, value in mapping.items():
            new[key] = value
        return new

    def _missing_key(self, name: Any) -> str:
        path = self.__dict__.get("_cfg_path", "")
        return (
            f"the config has no key {_child_path(path, name)!r}.{_did_you_mean(name, self)} "
            f"Keys at {path or 'the top level'}: {_key_list(self)}."
        )

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, _convert(value, _child_path(self._cfg_path, key)))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):  # protocol look-ups (copy, pickle, numpy) are not keys
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError:
            raise AttributeError(self._missing_key(name)) from None

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value

    def __delattr__(self, name: str) -> None:
        try:
            del self[name]
        except KeyError:
            raise AttributeError(self._missing_key(name)) from None

    def update(self, *args: Any, **kwargs: Any) -> None:  # dict.update would skip the conversion
        for key, value in dict(*args, **kwargs).items():
            self[key] = value

    def __ior__(self, other: Mapping) -> ConfigDict:
        self.update(other)
        return self

    def setdefault(self, key: Any, default: Any = None) -> Any:
        if key not in self:
            self[key] = default
        return self[key]

    def copy(self) -> ConfigDict:
        """A shallow copy at the same config path."""
        new = type(self).__new__(type(self))
        object.__setattr__(new, "_cfg_path", self._cfg_path)
        dict.update(new, self)
        return new

    __copy__ = copy

    def __deepcopy__(self, memo: dict) -> ConfigDict:
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        object.__setattr__(new, "_cfg_path", self._cfg_path)
        for key, value in self.items():
            dict.__setitem__(new, copy.deepcopy(key, memo), copy.deepcopy(value, memo))
        return new

    def __reduce__(self):
        return _restore_config_dict, (self._cfg_path, dict(self))

    def to_dict(self) -> dict:
        """A plain dict (plain dicts, lists and tuples all the way down)."""
        return _to_plain(self)


# ------------------------------------------------------------------------------- loading
def _read_source(path: Path, referenced_by: Path | None) -> str:
    where = f" (a _base_ of {referenced_by})" if referenced_by else ""
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist{where}")
    if path.suffix != ".py":
        raise ConfigError(f"config file {path} is not a Python file (.py){where}; only .py configs are supported")
    if not path.is_file():
        raise ConfigError(f"config path {path} is not a file{where}")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file {path}: {e}") from e


def _syntax_error(e: SyntaxError, path: Path) -> ConfigError:
    line = (e.text or "").rstrip("\n")
    shown = ""
    if line.strip():
        caret = " " * (len(line) - len(line.lstrip()) if not e.offset else e.offset - 1) + "^"
        shown = f"\n    {line}\n    {caret}"
    return ConfigError(f"syntax error in config {path}, line {e.lineno}: {e.msg}{shown}")


def _parse(text: str, path: Path) -> ast.Module:
    try:
        return ast.parse(text, filename=str(path))
    except SyntaxError as e:
        raise _syntax_error(e, path) from e
    except ValueError as e:  # e.g. null bytes in the source
        raise ConfigError(f"cannot parse config {path}: {e}") from e


def _base_files(tree: ast.Module, path: Path) -> list[str]:
    """The ``_base_`` entries of a parsed config, which must be literals (they are read before it runs)."""
    value: Any = None
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == _BASE for t in node.targets):
            try:
                value = ast.literal_eval(node.value)
            except (ValueError, TypeError) as e:
                raise ConfigError(
                    f"config {path}, line {node.lineno}: _base_ must be a literal str or list of str "
                    f"(it is read before the file runs)"
                ) from e
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ConfigError(f"config {path}: _base_ must be a str or a list of str, got {value!r}")


def _is_config_value(name: str, value: Any) -> bool:
    """Whether a top-level name of a config file is one of its keys."""
    return not (
        name.startswith("_") or isinstance(value, (types.ModuleType, type)) or inspect.isroutine(value)
    )


def _equal(a: Any, b: Any) -> bool:
    try:
        return bool(a == b)
    except Exception:  # e.g. arrays, whose == is not a bool; treat as changed
        return False


def _run(tree: ast.Module, path: Path, base: dict) -> tuple[dict, dict]:
    """Run a parsed config with ``base``'s values injected; return its own and its in-place-changed values."""
    injected = copy.deepcopy(base)
    namespace: dict[str, Any] = {"__file__": str(path), "__name__": "__nsmae_config__", **injected}
    try:
        code = compile(tree, str(path), "exec")
    except SyntaxError as e:  # errors found after parsing, e.g. 'return' outside a function
        raise _syntax_error(e, path) from e
    try:
        exec(code, namespace)
    except Exception as e:
        frames = [f for f in traceback.extract_tb(e.__traceback__) if f.filename == str(path)]
        where = f", line {frames[-1].lineno}" if frames else ""
        shown = f"\n    {frames[-1].line}" if frames and frames[-1].line else ""
        raise ConfigError(f"error while running config {path}{where}: {type(e).__name__}: {e}{shown}") from e
    own, changed = {}, {}
    for name, value in namespace.items():
        if not _is_config_value(name, value):
            continue
        if name in injected and value is injected[name]:
            if not _equal(value, base[name]):
                changed[name] = value
            continue
        own[name] = value
    return own, changed


def _strip_delete(value: Any) -> Any:
    """``value`` with every ``_delete_`` key removed (they mean nothing where there is no base)."""
    if isinstance(value, dict):
        return {k: _strip_delete(v) for k, v in value.items() if k != _DELETE}
    if isinstance(value, list):
        return [_strip_delete(v) for v in value]
    if type(value) is tuple:
        return tuple(_strip_delete(v) for v in value)
    return value


def _merge(base: Mapping, override: Mapping) -> dict:
    """``override`` merged into ``base``: dicts key by key, others replaced, ``_delete_=True`` replaces."""
    merged = dict(base)
    for key, value in override.items():
        old = merged.get(key)
        if isinstance(value, dict) and isinstance(old, dict) and not value.get(_DELETE, False):
            merged[key] = _merge(old, {k: v for k, v in value.items() if k != _DELETE})
        else:
            merged[key] = _strip_delete(value)
    return merged


def _load(path: Path, chain: tuple[Path, ...]) -> tuple[dict, list[tuple[Path, str]]]:
    """Load a config and its bases; return its keys and the (file, source) of every file read.

    ``chain`` is the files whose ``_base_`` led here, to detect cycles.
    """
    text = _read_source(path, chain[-1] if chain else None)
    resolved = [p.resolve() for p in chain]
    if path.resolve() in resolved:
        cycle = " -> ".join(str(p) for p in (*chain[resolved.index(path.resolve()):], path))
        raise ConfigError(f"cyclic _base_ in configs: {cycle}")
    tree = _parse(text, path)

    base: dict[str, Any] = {}
    owner: dict[str, Path] = {}
    sources: list[tuple[Path, str]] = []
    for entry in _base_files(tree, path):
        base_path = path.parent / entry
        values, base_sources = _load(base_path, (*chain, path))
        for key, value in values.items():
            if key in owner and base[key] != value:  # the same value twice: one base reached by two paths
                raise ConfigError(
                    f"config {path}: the key {key!r} is defined differently by two of its bases, {owner[key]} and "
                    f"{base_path}; define it in one of them only (or in {path.name} itself)"
                )
            owner[key] = base_path
            base[key] = value
        sources += base_sources

    own, changed = _run(tree, path, base)
    merged = _merge(base, own)
    merged.update({k: _strip_delete(v) for k, v in changed.items()})
    sources.append((path, text))
    return {k: _convert(v, k) for k, v in merged.items()}, sources


def _import_custom_modules(spec: Any, config_file: Path) -> None:
    """Import the modules named by a config's ``custom_imports`` (see the module docstring)."""
    usage = "custom_imports = dict(imports=['my_module', 'pkg.module'], allow_failed_imports=False)"
    if not isinstance(spec, Mapping) or "imports" not in spec:
        raise ConfigError(f"config {config_file}: custom_imports must be a dict like {usage}, got {spec!r}")
    unknown = set(spec) - {"imports", "allow_failed_imports"}
    if unknown:
        raise ConfigError(
            f"config {config_file}: custom_imports has unknown keys {sorted(unknown)}; "
            f"it takes 'imports' and 'allow_failed_imports'"
        )
    imports = spec["imports"]
    if isinstance(imports, str):
        imports = [imports]
    if not isinstance(imports, (list, tuple)) or not all(isinstance(m, str) and m for m in imports):
        raise ConfigError(
            f"config {config_file}: custom_imports['imports'] must be a module name or a list of them, "
            f"got {spec['imports']!r}"
        )
    allow_failed = spec.get("allow_failed_imports", False)
    if not isinstance(allow_failed, bool):
        raise ConfigError(
            f"config {config_file}: custom_imports['allow_failed_imports'] must be True or False, got {allow_failed!r}"
        )

    config_dir, cwd = str(config_file.resolve().parent), os.getcwd()
    for folder in (config_dir, cwd):
        if folder not in sys.path:
            sys.path.append(folder)
    importlib.invalidate_caches()  # a module written since the last import would otherwise be missed
    for name in imports:
        try:
            importlib.import_module(name)
        except ImportError as e:
            message = (
                f"config {config_file}: custom_imports cannot import {name!r} ({type(e).__name__}: {e}). "
                f"Python looked on sys.path, which includes the config's directory ({config_dir}), the "
                f"working directory ({cwd}), PYTHONPATH and the installed packages; put the module in one "
                f"of them or fix its name"
            )
            if not allow_failed:
                raise ConfigError(message) from e
            warnings.warn(message + " (skipped: allow_failed_imports=True)", stacklevel=3)
        except Exception as e:
            # The module exists but is broken (a SyntaxError, or its code raised): allow_failed_imports covers
            # modules that are absent, not ones that fail, so this is an error either way.
            where = ""
            if isinstance(e, SyntaxError):
                where = f" at {e.filename}:{e.lineno}"
            else:
                tb = traceback.extract_tb(e.__traceback__)
                if tb:
                    where = f" at {tb[-1].filename}:{tb[-1].lineno}"
            raise ConfigError(
                f"config {config_file}: custom_imports module {name!r} failed while importing{where} "
                f"({type(e).__name__}: {e}); fix the module (allow_failed_imports only skips modules that are "
                f"not found)"
            ) from e


# ----------------------------------------------------------------------------- overrides
@dataclass(frozen=True)
class CliValue:
    """A command-line override value: the text as typed and its parsed literal.

    :meth:`Config.merge_from_dict` uses ``raw`` where the config holds a str
    (so ``name=123`` or ``mode=true`` stay text) and ``parsed`` elsewhere;
    the one exception is ``None``/``none``, which sets None even in a str slot.
    """

    raw: str
    parsed: Any


_WORDS = {"true": True, "false": False, "none": None}


def _parse_literal(raw: str) -> Any:
    lowered = raw.lower()
    if lowered in _WORDS:
        return _WORDS[lowered]
    try:
        return ast.literal_eval(raw)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return raw


def parse_cfg_options(pairs: Iterable[str]) -> dict[str, CliValue]:
    """Parse command-line ``key=value`` overrides into a dict for :meth:`Config.merge_from_dict`.

    A value is a Python literal where ``ast.literal_eval`` reads it
    (``[1, 2]``, ``(1,2)``, ``1e-4``, ``'x'``), ``true``/``false``/``none`` in
    any case, and otherwise the text itself (``hello``, ``a,b``). Keys and
    values are stripped of surrounding spaces; a later pair for the same key wins.

    Args:
        pairs: strings like ``'model.backbone.depth=50'``.
    """
    options: dict[str, CliValue] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not key:
            raise ConfigError(f"a config override must look like key=value (e.g. train_cfg.max_epochs=3), got {pair!r}")
        options[key] = CliValue(raw, _parse_literal(raw))
    return options


def _split_key(key: str) -> list[str]:
    """``'model.heads[0].loss'`` (or ``'model.heads.0.loss'``) -> ``['model', 'heads', '0', 'loss']``."""
    parts = re.sub(r"\[(\d+)\]", r".\1", key).split(".")
    if any(not p or "[" in p or "]" in p for p in parts):
        raise ConfigError(
            f"malformed config key {key!r}: use dotted names with list indices as .0 or [0], "
            f"e.g. 'model.render_heads[0].loss.weight'"
        )
    return parts


def _unknown_key(full_key: str, where: str, part: str, available: Iterable[Any]) -> ConfigError:
    available = list(available)
    return ConfigError(
        f"cannot override {full_key!r}: {where or 'the top level'} has no key {part!r}."
        f"{_did_you_mean(part, available)} "
        f"Keys there: {_key_list(available)}. (New keys are refused so that a typo cannot pass silently; "
        f"pass --allow-new-keys (allow_new_keys=True in code) to add one.)"
    )


def _coerce(old: Any, new: Any, where: str, allow_new: bool) -> Any:
    """The value to store where the config holds ``old``, or a ConfigError if ``new`` does not fit."""
    if isinstance(new, CliValue):
        new = new.raw if isinstance(old, str) and new.parsed is not None else new.parsed
    if old is None or new is None:
        return new
    if isinstance(old, dict) and isinstance(new, dict):
        if new.get(_DELETE, False):
            return _strip_delete(new)
        for key, value in new.items():
            if key == _DELETE:
                continue
            here = _child_path(where, key)
            if key in old:
                old[key] = _coerce(old[key], value, here, allow_new)
            elif allow_new:
                old[key] = value
            else:
                raise _unknown_key(here, where, key, old)
        return old
    if isinstance(old, bool) or isinstance(new, bool):
        if isinstance(old, bool) and isinstance(new, bool):
            return new
    elif isinstance(old, float) and isinstance(new, int):
        return float(new)
    elif isinstance(old, (list, tuple)) and isinstance(new, (list, tuple)):
        return list(new) if isinstance(old, list) else tuple(new)
    elif where.rsplit(".", 1)[-1] == "type" and all(isinstance(v, str) or callable(v) for v in (old, new)):
        return new  # a registered name and a class are both valid `type`s
    elif isinstance(new, type(old)):
        return new
    raise ConfigError(
        f"cannot override {where!r}: the config has {type(old).__name__} {old!r} there and the override "
        f"gives {type(new).__name__} {new!r}. An override keeps the type (an int may go into a float, "
        f"a list into a tuple and back, None anywhere; a bool is not an int)."
    )


#: Keys the runner documents as optional (nsmae.runner): an override may add them without --allow-new-keys, since
#: they are not typos (``--cfg-options train_cfg.max_iters=50`` for a short run, ``load_cfg.check_inputs=False``).
OPTIONAL_KEYS = {
    "": {"load_cfg", "load_from", "resume_from", "early_stopping", "divergence_guard"},
    "divergence_guard": {"loss_factor", "window", "min_history", "check_interval"},
    "train_cfg": {"by_epoch", "max_epochs", "max_iters", "val_interval", "val_begin"},
    "load_cfg": {"prefix_map", "strict", "check_inputs", "min_loaded"},
    "checkpoint": {"interval", "by_epoch", "max_keep_ckpts", "save_best", "rule", "save_last"},
}


def _override(node: Any, parts: list[str], value: Any, full_key: str, where: str, allow_new: bool) -> Any:
    """Set ``value`` at ``parts`` below ``node`` (at config path ``where``); return the updated node.

    Dicts and lists are changed in place; a tuple is rebuilt, which is why
    every caller stores the returned node back into its parent.
    """
    part, rest = parts[0], parts[1:]
    if isinstance(node, dict):
        here = _child_path(where, part)
        if part not in node:
            optional = part in OPTIONAL_KEYS.get(where, ()) and (not rest or here in OPTIONAL_KEYS)
            if not (allow_new or optional):
                raise _unknown_key(full_key, where, part, node)
            node[part] = _override(ConfigDict(), rest, value, full_key, here, allow_new or optional) if rest else (
                value.parsed if isinstance(value, CliValue) else value
            )
            return node
        node[part] = (
            _override(node[part], rest, value, full_key, here, allow_new)
            if rest else _coerce(node[part], value, here, allow_new)
        )
        return node
    if isinstance(node, (list, tuple)):
        kind = type(node).__name__
        if not part.isdigit():
            raise ConfigError(
                f"cannot override {full_key!r}: {where} is a {kind} of {len(node)} items; "
                f"index it with a number (.0 or [0]), not {part!r}"
            )
        index = int(part)
        if index >= len(node):
            raise ConfigError(
                f"cannot override {full_key!r}: index {index} is out of range for {where}, "
                f"a {kind} of {len(node)} items"
            )
        here = f"{where}[{index}]"
        item = (
            _override(node[index], rest, value, full_key, here, allow_new)
            if rest else _coerce(node[index], value, here, allow_new)
        )
        if isinstance(node, list):
            node[index] = item
            return node
        return (*node[:index], item, *node[index + 1:])
    raise ConfigError(
        f"cannot override {full_key!r}: {where} is a {type(node).__name__} ({node!r}), not a dict or list"
    )


# -------------------------------------------------------------------------------- dumping
class _Writer:
    """Formats config values as Python source and collects the imports their classes need."""

    _BUILTINS_USED = {"dict", "float"}  # names the dumped file calls; a key may not shadow them

    def __init__(self, top_level_keys: Iterable[str]):
        self.imports: dict[str, str] = {}  # name bound in the file -> its import statement
        self._bound: dict[str, Any] = {}  # name bound in the file -> the object
        self._taken = set(top_level_keys) | self._BUILTINS_USED

    def reference(self, obj: Any, where: str) -> str:
        """An expression for a class or function, adding the import that makes it resolvable."""
        module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", "")
        problem = None
        if not module or not qualname or "<" in qualname:
            problem = "it is not defined at the top level of a module (a lambda or a local class?)"
        elif module == "__main__":
            problem = "it is defined in __main__, which a later run cannot import"
        else:
            try:
                found: Any = importlib.import_module(module)
                for attr in qualname.split("."):
                    found = getattr(found, attr)
            except (ImportError, AttributeError):
                found = None
            if found is not obj:
                problem = f"{module}.{qualname} does not import as this object"
        if problem:
            raise ConfigError(f"cannot dump config key {where!r}: {obj!r} cannot be written as an import: {problem}")
        top = qualname.split(".")[0]
        top_obj = getattr(importlib.import_module(module), top)
        alias, n = top, 1
        while alias in self._taken or (alias in self._bound and self._bound[alias] is not top_obj):
            n += 1
            alias = f"{top}_{n}"
        if alias not in self._bound:
            self._bound[alias] = top_obj
            self.imports[alias] = f"from {module} import {top}" + (f" as {alias}" if alias != top else "")
        return alias + qualname[len(top):]

    def format(self, value: Any, where: str, level: int) -> str:
        """Python source for ``value``, indented for nesting depth ``level``."""
        if value is None or type(value) in (bool, int, str, bytes):
            return repr(value)
        if isinstance(value, float):
            if math.isnan(value):
                return "float('nan')"
            if math.isinf(value):
                return "float('inf')" if value > 0 else "float('-inf')"
            return repr(float(value))
        if isinstance(value, dict):
            if all(isinstance(k, str) and k.isidentifier() and not keyword.iskeyword(k) for k in value):
                items = [f"{k}={self.format(v, _child_path(where, k), level + 1)}" for k, v in value.items()]
                return self._wrap("dict(", items, ")", level)
            items = [
                f"{self.format(k, where, level + 1)}: {self.format(v, _child_path(where, k), level + 1)}"
                for k, v in value.items()
            ]
            return self._wrap("{", items, "}", level)
        if isinstance(value, list) or type(value) is tuple:
            items = [self.format(v, f"{where}[{i}]", level + 1) for i, v in enumerate(value)]
            pack = not any(isinstance(v, (dict, list, tuple)) for v in value)
            if isinstance(value, list):
                return self._wrap("[", items, "]", level, pack=pack)
            return self._wrap("(", items, ")", level, trailing_comma=len(items) == 1, pack=pack)
        if isinstance(value, type) or inspect.isroutine(value):
            return self.reference(value, where)
        raise ConfigError(
            f"cannot dump config key {where!r}: a {type(value).__name__} ({value!r:.80}) has no source form; "
            f"use numbers, str, bool, None, lists, tuples, dicts and importable classes or functions"
        )

    @staticmethod
    def _wrap(
        open_: str, items: list[str], close: str, level: int, trailing_comma: bool = False, pack: bool = False
    ) -> str:
        """``items`` on one line if they fit, else one per line (``pack``: as many per line as fit)."""
        one_line = open_ + ", ".join(items) + ("," if trailing_comma else "") + close
        if not items or ("\n" not in one_line and len(_INDENT) * level + len(one_line) <= _LINE_WIDTH):
            return one_line
        inner = _INDENT * (level + 1)
        lines = [[]] if pack else []
        for item in items:
            if not pack:
                lines.append([item])
            elif lines[-1] and len(inner) + len(", ".join([*lines[-1], item])) + 1 > _LINE_WIDTH:
                lines.append([item])
            else:
                lines[-1].append(item)
        return open_ + "\n" + "".join(f"{inner}{', '.join(line)},\n" for line in lines) + _INDENT * level + close


# --------------------------------------------------------------------------------- Config
class Config:
    """A loaded config: a top-level :class:`ConfigDict` plus the file it came from.

    Item and attribute access go to the top-level dict (``cfg.model``,
    ``cfg['model']``, ``'model' in cfg``, ``cfg.work_dir = ...``); the
    properties ``filename``, ``text`` and ``pretty_text`` shadow keys of the
    same names, which are then read with ``cfg['text']``.

    Args:
        cfg_dict: the keys and values (a mapping; copied into ConfigDicts).
        filename: the file the config was loaded from, if any.
        text: the source text, for logging (see :meth:`fromfile`).
    """

    _cfg_dict: ConfigDict
    _filename: str | None
    _text: str | None

    def __init__(
        self,
        cfg_dict: Mapping | None = None,
        filename: str | os.PathLike | None = None,
        text: str | None = None,
    ):
        if cfg_dict is None:
            cfg_dict = {}
        if not isinstance(cfg_dict, Mapping):
            raise ConfigError(f"Config(cfg_dict) needs a dict, got {type(cfg_dict).__name__} {cfg_dict!r}")
        object.__setattr__(self, "_cfg_dict", ConfigDict(cfg_dict))
        object.__setattr__(self, "_filename", None if filename is None else os.fspath(filename))
        object.__setattr__(self, "_text", text)

    @classmethod
    def fromfile(cls, filename: str | os.PathLike, import_custom_modules: bool = True) -> Config:
        """Load a ``.py`` config file with its ``_base_`` files (see the module docstring).

        Args:
            filename: the config file.
            import_custom_modules: import the modules listed in the config's
                ``custom_imports``, so that the classes they register can be built.

        ``text`` holds the source of every file read, bases first, each after
        a ``# ---- <file> ----`` line.
        """
        path = Path(filename)
        values, sources = _load(path, ())
        text = "\n".join(f"# ---- {file} ----\n{source}" for file, source in sources)
        cfg = cls(values, filename=filename, text=text)
        if import_custom_modules and "custom_imports" in cfg:
            _import_custom_modules(cfg["custom_imports"], path)
        return cfg

    # ------------------------------------------------------------ dict access
    @property
    def filename(self) -> str | None:
        return self._filename

    @property
    def text(self) -> str | None:
        return self._text

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_cfg_dict", "_filename", "_text"):
            raise AttributeError(name)  # protocol look-ups, or attributes not set yet (unpickling)
        return getattr(self._cfg_dict, name)

    def __setattr__(self, name: str, value: Any) -> None:
        self._cfg_dict[name] = value

    def __delattr__(self, name: str) -> None:
        delattr(self._cfg_dict, name)

    def __getitem__(self, key: str) -> Any:
        return self._cfg_dict[key]

    def __setitem__(self, key: str, value: Any) -> None:
        self._cfg_dict[key] = value

    def __delitem__(self, key: str) -> None:
        del self._cfg_dict[key]

    def __contains__(self, key: object) -> bool:
        return key in self._cfg_dict

    def __iter__(self) -> Iterator[str]:
        return iter(self._cfg_dict)

    def __len__(self) -> int:
        return len(self._cfg_dict)

    def get(self, key: str, default: Any = None) -> Any:
        return self._cfg_dict.get(key, default)

    def keys(self):
        return self._cfg_dict.keys()

    def values(self):
        return self._cfg_dict.values()

    def items(self):
        return self._cfg_dict.items()

    def to_dict(self) -> dict:
        """The config as plain dicts, lists and tuples."""
        return self._cfg_dict.to_dict()

    def __reduce__(self):  # copy, deepcopy and pickle
        return type(self), (self._cfg_dict, self._filename, self._text)

    def __repr__(self) -> str:
        return f"Config(filename={self._filename!r}):\n{pprint.pformat(self.to_dict(), sort_dicts=False)}"

    # -------------------------------------------------------------- overrides
    def merge_from_dict(self, options: Mapping[str, Any], allow_new_keys: bool = False) -> None:
        """Apply overrides given as dotted keys, all or none.

        ``{'model.backbone.depth': 50, 'model.heads[0].loss.weight': 2.0}``
        (``heads.0`` works too). The rules:

        - A key must exist; with ``allow_new_keys=True`` missing keys (and
          missing dicts on the way) are created.
        - A value keeps the type of the one it replaces: an int may go into
          a float slot (stored as float), a list into a tuple slot and back
          (converted to the slot's type), None anywhere and anything into a
          None slot; a bool is not an int; a ``type`` key takes a name or a class.
        - A dict merges into the dict it replaces, key by key under the same
          rules, unless it has ``_delete_=True``, which replaces it whole.
        - A :class:`CliValue` (from :func:`parse_cfg_options`) gives its raw
          text to a str slot and its parsed value to any other.

        The overrides are applied to a copy that replaces the config's
        top-level dict only when all of them fit, so dicts taken from the
        config before the call do not see the change.
        """
        if not isinstance(options, Mapping):
            raise ConfigError(f"merge_from_dict needs a dict of dotted keys to values, got {options!r}")
        root = copy.deepcopy(self._cfg_dict)
        for key, value in options.items():
            if not isinstance(key, str):
                raise ConfigError(f"a config override key must be a str like 'model.backbone.depth', got {key!r}")
            _override(root, _split_key(key), value, key, "", allow_new_keys)
        object.__setattr__(self, "_cfg_dict", root)

    # ---------------------------------------------------------------- dumping
    @property
    def pretty_text(self) -> str:
        """The config as the source of a ``.py`` file that loads back to an equal config."""
        writer = _Writer(k for k in self._cfg_dict if isinstance(k, str))
        lines = []
        for key, value in self._cfg_dict.items():
            if not (isinstance(key, str) and key.isidentifier()) or keyword.iskeyword(key) or key.startswith("_"):
                raise ConfigError(
                    f"cannot dump top-level config key {key!r}: a key must be a Python name not starting with '_'"
                )
            if key in _Writer._BUILTINS_USED:
                raise ConfigError(f"cannot dump top-level config key {key!r}: it would hide the builtin {key}()")
            if not _is_config_value(key, value):
                raise ConfigError(
                    f"cannot dump top-level config key {key!r}: a module, class or function at the top level "
                    f"is not read back as a key; put it inside a dict (e.g. type={getattr(value, '__name__', key)})"
                )
            lines.append(f"{key} = {writer.format(value, key, 0)}")
        header = [f"# Written by nsmae.config.Config.dump from {self._filename or 'a Config built in code'}."]
        imports = sorted(writer.imports.values())
        return "\n".join(header + imports + ([""] if imports else []) + lines) + "\n"

    def dump(self, path: str | os.PathLike) -> None:
        """Write the config to ``path`` (a ``.py`` file) atomically; :meth:`fromfile` reads it back."""
        path = Path(path)
        if path.suffix != ".py":
            raise ConfigError(f"Config.dump writes a Python file; {path} must end in .py")
        atomic_write_text(path, self.pretty_text)
