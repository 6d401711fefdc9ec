"""Every registry of nsmae, defined here and only here.

A registry maps a name (by default the class name) to a class or function, and
builds objects from config dicts::

    @MODELS.register_module()
    class MyEncoder(nn.Module):
        def __init__(self, channels=64): ...

    encoder = MODELS.build(dict(type='MyEncoder', channels=32))

The registries:

- ``MODELS``: every ``nn.Module`` (maskers, encoders, view transforms, fusers,
  renderers, losses, heads, detectors, pre-trainers). The folder a module lives
  in tells its role; abstract bases state the contract.
- ``DATASETS``, ``TRANSFORMS`` (data pipeline steps), ``METRICS``, ``HOOKS``.
- ``FUNCTIONS``: plain callables chosen by config, e.g. the batch ``collate_fn``.

Optimizers and learning-rate schedulers are not registered: the runner builds
them from ``torch.optim`` by name.

Errors are meant to be read by a person: an unknown ``type`` names the
registry, the config path of the failing dict, the closest registered names and
how to make a plugin visible; a wrong keyword names the class, the bad key and
the accepted keys; an exception raised by a constructor is re-raised as a
:class:`BuildError` that adds the config path, with the original kept as
``__cause__``.
"""

from __future__ import annotations

import contextvars
import difflib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from nsmae.errors import BuildError, RegistryError

__all__ = ["Registry", "MODELS", "DATASETS", "TRANSFORMS", "METRICS", "HOOKS", "FUNCTIONS", "build_from_cfg"]

# The config path of the dict being built, so that a build nested inside a
# constructor (``MODELS.build(img_backbone)`` inside a detector's __init__)
# can say "model.img_backbone" even when it was handed a plain dict.
_BUILD_STACK: contextvars.ContextVar[tuple[str, ...]] = contextvars.ContextVar("_BUILD_STACK", default=())

_CUSTOM_IMPORTS_HINT = (
    "If it is defined in your own module, make the module visible from the config with "
    "custom_imports = dict(imports=['your_module'], allow_failed_imports=False) "
    "(the module must be importable: on PYTHONPATH, in the working directory or beside the config)."
)


def _cfg_path(cfg: Any, key: str | None = None) -> str:
    """The dotted config path of ``cfg`` (set by nsmae.config) or the build stack's guess."""
    path = getattr(cfg, "_cfg_path", None)
    if path:
        return path
    stack = _BUILD_STACK.get()
    parent = stack[-1] if stack else ""
    if key:
        return f"{parent}.{key}" if parent else key
    return f"{parent}.<dict>" if parent else "<root>"


def _type_name(obj: Any) -> str:
    return getattr(obj, "__name__", None) or type(obj).__name__


class Registry:
    """A name -> class (or function) table that builds objects from config dicts.

    Args:
        name: the registry's name, used in error messages ("MODELS").
    """

    def __init__(self, name: str):
        self.name = name
        self._module_dict: dict[str, Callable] = {}

    # ------------------------------------------------------------------ lookup
    def __len__(self) -> int:
        return len(self._module_dict)

    def __contains__(self, name: str) -> bool:
        return name in self._module_dict

    def __repr__(self) -> str:
        return f"Registry(name={self.name!r}, items={sorted(self._module_dict)})"

    @property
    def module_dict(self) -> Mapping[str, Callable]:
        return dict(self._module_dict)

    def get(self, name: str) -> Callable | None:
        """The object registered as ``name``, or None."""
        return self._module_dict.get(name)

    # ---------------------------------------------------------------- register
    def _register(self, module: Callable, name: str | list[str] | None, force: bool) -> None:
        if not callable(module):
            raise RegistryError(f"{self.name}: only classes and functions can be registered, got {module!r}")
        names = [module.__name__] if name is None else ([name] if isinstance(name, str) else list(name))
        for n in names:
            if not isinstance(n, str) or not n:
                raise RegistryError(f"{self.name}: a registered name must be a non-empty str, got {n!r}")
            existing = self._module_dict.get(n)
            if existing is not None and existing is not module and not force:
                raise RegistryError(
                    f"{self.name}: the name {n!r} is already registered by "
                    f"{existing.__module__}.{_type_name(existing)}; cannot register "
                    f"{module.__module__}.{_type_name(module)} under it too. Pick another name, "
                    f"or pass force=True to replace the first."
                )
            self._module_dict[n] = module

    def register_module(self, name: str | list[str] | None = None, force: bool = False, module: Callable | None = None):
        """Register a class or function, as a decorator or as a call.

        ``@REG.register_module()``, ``@REG.register_module('Alias')`` or
        ``REG.register_module(module=cls)``. Registering a different object
        under a taken name is an error unless ``force=True``.
        """
        if not isinstance(force, bool):
            raise RegistryError(f"{self.name}.register_module: force must be a bool, got {force!r}")
        if module is not None:
            self._register(module, name, force)
            return module
        if callable(name) and not isinstance(name, str):
            raise RegistryError(
                f"{self.name}.register_module must be called: write @{self.name}.register_module() "
                f"(with parentheses) above {_type_name(name)}"
            )

        def _decorator(obj: Callable) -> Callable:
            self._register(obj, name, force)
            return obj

        return _decorator

    # ------------------------------------------------------------------- build
    def _resolve(self, obj_type: Any, path: str) -> Callable:
        if isinstance(obj_type, str):
            obj = self._module_dict.get(obj_type)
            if obj is not None:
                return obj
            close = difflib.get_close_matches(obj_type, list(self._module_dict), n=3, cutoff=0.6)
            hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            raise RegistryError(
                f"{self.name}: no type {obj_type!r} is registered (config path: {path}).{hint} "
                f"{_CUSTOM_IMPORTS_HINT}"
            )
        if callable(obj_type):
            return obj_type
        raise RegistryError(
            f"{self.name}: 'type' must be a registered name or a class, got {obj_type!r} (config path: {path})"
        )

    def build(self, cfg: Mapping | None, default_args: Mapping | None = None, *, path: str | None = None,
              context: Mapping | None = None):
        """Build an object from ``cfg`` (a dict with ``type``).

        Args:
            cfg: a mapping with the key ``type`` (a registered name or a class)
                and the constructor's keyword arguments. None builds None.
            default_args: keyword arguments used where ``cfg`` does not set them.
            path: the config path for error messages; taken from the config
                dict itself (``nsmae.config.ConfigDict``) when not given.
            context: what a parent hands down to the parts it builds (``geometry``,
                ``classes``): each entry is passed only where the constructor has a
                parameter of that name and ``cfg`` does not set it, so one call can
                build any part, whether it needs the geometry or not.
        """
        if cfg is None:
            return None
        path = path or _cfg_path(cfg)
        if not isinstance(cfg, Mapping):
            raise BuildError(f"{self.name}: config at {path} must be a dict with a 'type' key, got {cfg!r}")
        args = dict(cfg)
        if default_args:
            for k, v in default_args.items():
                args.setdefault(k, v)
        if "type" not in args:
            raise BuildError(
                f"{self.name}: config at {path} has no 'type' key; it has {sorted(args)}. "
                f"Add type='<registered name>'."
            )
        obj_cls = self._resolve(args.pop("type"), path)
        if context:
            takes = _parameter_names(obj_cls)
            for k, v in context.items():
                if k in takes:
                    args.setdefault(k, v)
        self._check_kwargs(obj_cls, args, path)
        token = _BUILD_STACK.set(_BUILD_STACK.get() + (path,))
        try:
            return obj_cls(**args)
        except (BuildError, RegistryError):
            raise  # a nested build failed; it already names the deepest path
        except Exception as e:
            raise BuildError(
                f"{self.name}: building {_type_name(obj_cls)} at config path {path} failed: "
                f"{type(e).__name__}: {e}"
            ) from e
        finally:
            _BUILD_STACK.reset(token)

    def _check_kwargs(self, obj_cls: Callable, args: Mapping, path: str) -> None:
        """Reject keyword arguments the constructor does not take, naming the accepted ones."""
        try:
            sig = inspect.signature(obj_cls)
        except (TypeError, ValueError):  # builtins without a signature: let the call decide
            return
        params = sig.parameters
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            return
        accepted = _keyword_names(params)
        bad = [k for k in args if k not in accepted]
        if bad:
            hints = []
            for k in bad:
                close = difflib.get_close_matches(k, accepted, n=1, cutoff=0.6)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise BuildError(
                f"{self.name}: {_type_name(obj_cls)} at config path {path} got unexpected "
                f"argument{'s' if len(bad) > 1 else ''} {', '.join(hints)}; it accepts: "
                f"{', '.join(accepted) or 'nothing'}."
            )
        missing = [
            n for n, p in params.items()
            if p.default is inspect.Parameter.empty
            and p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
            and n not in args
        ]
        if missing:
            raise BuildError(
                f"{self.name}: {_type_name(obj_cls)} at config path {path} is missing required "
                f"argument{'s' if len(missing) > 1 else ''} {', '.join(repr(m) for m in missing)}."
            )


def _keyword_names(params: Mapping[str, inspect.Parameter]) -> list[str]:
    """The parameters a config dict can set by name, in signature order."""
    return [n for n, p in params.items()
            if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)]


def _parameter_names(obj_cls: Callable) -> set[str]:
    try:
        return set(_keyword_names(inspect.signature(obj_cls).parameters))
    except (TypeError, ValueError):  # builtins without a signature take no context
        return set()


def build_from_cfg(cfg: Mapping | None, registry: Registry, default_args: Mapping | None = None):
    """Functional form of :meth:`Registry.build`."""
    return registry.build(cfg, default_args)


MODELS = Registry("MODELS")
DATASETS = Registry("DATASETS")
TRANSFORMS = Registry("TRANSFORMS")
METRICS = Registry("METRICS")
HOOKS = Registry("HOOKS")
FUNCTIONS = Registry("FUNCTIONS")
