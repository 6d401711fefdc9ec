"""The render-head contract: an embedding volume in, densities + radiance out, rendered maps back.

A render head is the paper's conditional rendering network f(x, w, e) = (sigma, a):
conv layers decode an embedding volume into a density volume and a radiance
volume on a fixed sample grid, and :func:`nsmae.ops.volume_rendering.render_rays`
composites them along the rays of one view. Every head returns a ``dict`` with at least

- ``'sigma'``: densities (1/m), sample axis right after the batch axes;
- ``'weights'``, ``'transmittance'``: same shape as ``'sigma'``;
- ``'depth'``: rendered depth in metres, ``'acc'``: opacity (sum of weights);
- ``'rendered'`` and ``'radiance'`` when the head renders values (colour, intensity);
- ``'sample_depths'``: (S,) distance of each sample from the ray origin (m).

Density and radiance come from SEPARATE output layers (``sigma_layer``,
``radiance_layer``) whose channel order is documented by each head and checked
by the tests: splitting one interleaved channel block was the authors' bug.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.renderers.ray_samplers import RaySamples
from nsmae.ops.volume_rendering import RenderOutput, render_rays

__all__ = ["BaseRenderHead"]

_SIGMA_ACTIVATIONS = ("relu", "softplus", "trunc_exp")
_RADIANCE_ACTIVATIONS = ("sigmoid", "none")


def _positive_int(value, owner: str, key: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{owner}: {key} must be an int >= {minimum}, got {value!r}")
    return value


class BaseRenderHead(nn.Module):
    """Base of the render heads (registered in ``MODELS``).

    Args:
        samples: the sample geometry along every ray (from :mod:`.ray_samplers`).
        sigma_activation: ``'relu'`` (the authors' choice), ``'softplus'`` (never
            zero, so no dead rays at init) or ``'trunc_exp'`` (exp of the logit clamped to 15).
        radiance_activation: ``'sigmoid'`` (values in [0, 1]) or ``'none'``.
        background: None (paper: ``1 - acc`` goes nowhere), ``'far'`` (leftover weight
            at the far plane for the depth) or a list of C background values for the
            rendered values.
    """

    def __init__(
        self,
        samples: RaySamples,
        sigma_activation: str = "relu",
        radiance_activation: str = "sigmoid",
        background: None | str | Sequence[float] = None,
    ):
        super().__init__()
        name = type(self).__name__
        if sigma_activation not in _SIGMA_ACTIVATIONS:
            raise ConfigError(f"{name}: sigma_activation must be one of {_SIGMA_ACTIVATIONS}, got {sigma_activation!r}")
        if radiance_activation not in _RADIANCE_ACTIVATIONS:
            raise ConfigError(
                f"{name}: radiance_activation must be one of {_RADIANCE_ACTIVATIONS}, got {radiance_activation!r}"
            )
        if isinstance(background, str) and background != "far":
            raise ConfigError(f"{name}: background must be None, 'far' or a list of values, got {background!r}")
        self.sigma_activation = sigma_activation
        self.radiance_activation = radiance_activation
        self.near = float(samples.near)
        # Sample geometry moves with the module (.to(device)) but is not a learnable or saved state.
        self.register_buffer("sample_t", samples.t.float(), persistent=False)
        self.register_buffer("sample_deltas", samples.deltas.float(), persistent=False)
        if background is None or isinstance(background, str):
            self.background = background
        else:
            self.background = None
            self.register_buffer("background_value", torch.tensor([float(v) for v in background]), persistent=False)

    @property
    def num_samples(self) -> int:
        return self.sample_t.numel()

    @property
    def sample_depths(self) -> Tensor:
        """(S,) distance of each sample from the ray origin (m)."""
        return self.near + self.sample_t

    def activate_sigma(self, logits: Tensor) -> Tensor:
        if self.sigma_activation == "relu":
            return F.relu(logits)
        if self.sigma_activation == "softplus":
            return F.softplus(logits)
        return torch.exp(logits.clamp(max=15.0))

    def activate_radiance(self, logits: Tensor) -> Tensor:
        return torch.sigmoid(logits) if self.radiance_activation == "sigmoid" else logits

    def render(self, sigma: Tensor, values: Tensor | None) -> RenderOutput:
        """Composite (..., S) densities and (..., S, C) values along this head's samples."""
        background = self.background
        if background is None and hasattr(self, "background_value"):
            background = self.background_value
        return render_rays(sigma, values, self.sample_deltas, near=self.near, background=background, t=self.sample_t)

    def forward(self, *args, **kwargs):  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement forward()")
