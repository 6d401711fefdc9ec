"""nsmae: NS-MAE pre-training of camera + lidar 3D perception models, in PyTorch."""

import importlib

__version__ = "0.1.0"

# The sub-packages whose import registers built-in modules in the registries.
_REGISTERING_PACKAGES = (
    "nsmae.models",
    "nsmae.datasets",
    "nsmae.pipelines",
    "nsmae.evaluation",
    "nsmae.runner.hooks",
)


def register_all_modules() -> None:
    """Import every built-in module so that configs can name them (the runner calls this)."""
    for name in _REGISTERING_PACKAGES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:  # a real missing dependency inside the package: surface it
                raise
