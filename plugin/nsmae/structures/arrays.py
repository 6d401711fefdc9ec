"""Tensor / array conversion shared by every layer."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["to_numpy"]

_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def to_numpy(x: Any, dtype: Any = np.float64) -> np.ndarray:
    """A NumPy array of a tensor, array or nested list, cast to ``dtype`` (None keeps the dtype).

    Tensors are detached and moved to the CPU first; bfloat16 (no NumPy type) goes through float32, which
    holds it exactly. No copy is made where none is needed.
    """
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        if x.dtype.is_floating_point and x.dtype not in _NUMPY_FLOATS:
            x = x.float()
        x = x.numpy()
    arr = np.asarray(x)
    return arr if dtype is None else arr.astype(dtype, copy=False)
