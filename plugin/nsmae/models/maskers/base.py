"""The masker contract and the exact-count random selection every masker shares.

A masker hides part of an input from the encoder (MAE-style). Its contract:

- ``forward(...)`` returns a NamedTuple whose tensors are NEW tensors: the input
  is never modified in place and no output shares storage with it, so that a
  reconstruction target made from the same input (before or after masking)
  cannot be corrupted through an alias (the authors' code zeroed its depth
  target together with the masked depth input because the target was
  ``d.detach()`` of it).
- Mask values: 1 (True) = masked out / hidden from the encoder, everywhere.
- Exact counts: ``round(ratio * n)`` elements of each group are masked
  (Python's ``round``: half to even), never a Bernoulli draw.
- Randomness comes from the ``generator`` passed to ``forward`` or else from
  the global RNG of the input's device, so that a resumed run draws the same masks.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nsmae.errors import ConfigError

__all__ = ["BaseMasker", "check_ratio", "draw_uniform", "exact_count_mask", "num_to_mask"]


def check_ratio(ratio, owner: str, key: str = "ratio") -> float:
    """``ratio`` as a float in [0, 1], or a ConfigError naming the owner and key."""
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 <= float(ratio) <= 1.0:
        raise ConfigError(f"{owner}: {key} must be a number in [0, 1] (the fraction masked out), got {ratio!r}")
    return float(ratio)


def draw_uniform(shape: tuple[int, ...], device: torch.device, generator: torch.Generator | None) -> Tensor:
    """U[0, 1) float32 noise of ``shape`` on ``device``, from ``generator`` (on its own device) or the global RNG."""
    if generator is None:
        return torch.rand(shape, device=device)
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def num_to_mask(counts: Tensor, ratio: float | Tensor) -> Tensor:
    """(G,) int64 ``round(ratio * counts)`` per group, rounded as Python's ``round`` (half to even)."""
    return torch.round(counts.double() * torch.as_tensor(ratio, dtype=torch.float64, device=counts.device)).long()


def exact_count_mask(group: Tensor, num_masked: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """(V,) bool mask with exactly ``num_masked[g]`` random True entries among the elements of group g.

    Args:
        group: (V,) int64 group index of each element, in [0, G).
        num_masked: (G,) int64 how many elements of each group to mask (<= the group's size).
        generator: optional torch.Generator.

    Vectorised: a random permutation, stably sorted by group, gives each element
    a random rank within its group; the lowest ``num_masked[g]`` ranks are masked.
    """
    num_el = group.numel()
    if num_el == 0:
        return torch.zeros(0, dtype=torch.bool, device=group.device)
    order = torch.argsort(draw_uniform((num_el,), group.device, generator))  # random permutation
    order = order[torch.argsort(group[order], stable=True)]  # grouped; random order within each group
    group_sorted = group[order]
    counts = torch.bincount(group, minlength=num_masked.numel())
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(num_el, device=group.device) - starts[group_sorted]
    mask = torch.empty(num_el, dtype=torch.bool, device=group.device)
    mask[order] = rank < num_masked[group_sorted]
    return mask


class BaseMasker(nn.Module):
    """Base of every masker (registered in ``MODELS``); see the module docstring for the contract.

    Args:
        ratio: the fraction of elements masked out, in [0, 1].
    """

    def __init__(self, ratio: float):
        super().__init__()
        self.ratio = check_ratio(ratio, type(self).__name__)

    def _ratio(self, ratio: float | None) -> float:
        """The per-call ratio override (e.g. evaluating robustness at other mask ratios), else the configured one."""
        return self.ratio if ratio is None else check_ratio(ratio, type(self).__name__)

    def forward(self, *args, **kwargs):  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement forward()")

    def extra_repr(self) -> str:
        return f"ratio={self.ratio}"

