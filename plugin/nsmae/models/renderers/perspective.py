"""Perspective-view (PER) render head: the LSS frustum volume -> per-camera colour and depth."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.renderers.base import BaseRenderHead, _positive_int
from nsmae.models.renderers.ray_samplers import depth_bin_samples, sample_ray_index
from nsmae.registry import MODELS

__all__ = ["PerspectiveRenderHead"]


@MODELS.register_module()
class PerspectiveRenderHead(BaseRenderHead):
    """Decode the camera frustum embedding e_I^PER into density and radiance and render every pixel ray.

    Architecture (our choice): ONE conv stack shared by all depth bins. Each layer
    is a ``Conv3d`` with kernel ``(1, k, k)`` over ``(D, H', W')``: it mixes the C
    channels (and, for k = 3, the neighbouring pixels) of ONE depth bin, never
    across bins. So the density and radiance of sample d are a function of bin d's
    features only, by construction: no reshape can hand bin 88's features to bin
    0 (the authors' ``.view(B*N, 4*D, H, W)`` split did exactly that). Sharing
    weights across bins matches what the LSS frustum holds (context features
    scaled by each bin's depth probability), and it works directly on the
    (B, N, C, D, H', W') layout without a copy. With ``kernel_size=1`` and a
    channels-last frustum (what ``LSSTransform`` returns: a permuted view of a
    contiguous (B, N, D, H', W', C) tensor) the same weights are applied as
    linear maps over the innermost dim, again without copying the volume. The
    authors used a single 1x1 conv (``num_layers=0, kernel_size=1``).

    Rays are the pixels of the H' x W' feature grid (times ``upsample``),
    samples the depth bins of ``dbound``; sample d lies at ``d_min + d * step``
    (bin start, the paper's eq. 4 and where LSS places the bin's features;
    ``sample_position='centre'`` adds step / 2), ``delta = step``; depth is in metres.

    Args:
        in_channels: C of the frustum embedding.
        hidden_channels: channels of the hidden conv layers.
        num_layers: hidden conv + ReLU layers before the two output layers (0: output
            layers act on the embedding directly).
        dbound: the view transform's [d_min, d_max, step] (m); D = len(arange(*dbound)).
        out_channels: radiance channels (3: RGB; any modality).
        upsample: integer factor; density and radiance logits are bilinearly
            upsampled over (H', W') before rendering, so the maps are (u H', u W').
        ray_subsample: in training, render only this many random rays per camera
            (UniPAD-style; bounds memory); None = all. With ``kernel_size=1`` and
            ``upsample=1`` the rays are picked BEFORE the conv layers (identical
            result, far less memory).
        kernel_size: k of the (1, k, k) convs (odd).
        sigma_activation, radiance_activation, background: see :class:`BaseRenderHead`.
        sample_position: ``'start'`` or ``'centre'`` of each depth bin.
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        num_layers: int,
        dbound: Sequence[float],
        out_channels: int = 3,
        upsample: int = 1,
        ray_subsample: int | None = None,
        kernel_size: int = 1,
        sigma_activation: str = "relu",
        radiance_activation: str = "sigmoid",
        background: None | str | Sequence[float] = None,
        sample_position: str = "start",
    ):
        samples = depth_bin_samples(dbound, sample_position)
        super().__init__(samples, sigma_activation, radiance_activation, background)
        name = type(self).__name__
        self.in_channels = _positive_int(in_channels, name, "in_channels")
        self.out_channels = _positive_int(out_channels, name, "out_channels")
        num_layers = _positive_int(num_layers, name, "num_layers", minimum=0)
        self.upsample = _positive_int(upsample, name, "upsample")
        self.kernel_size = _positive_int(kernel_size, name, "kernel_size")
        if kernel_size % 2 == 0:
            raise ConfigError(f"{name}: kernel_size must be odd (same-size output), got {kernel_size}")
        if ray_subsample is not None:
            ray_subsample = _positive_int(ray_subsample, name, "ray_subsample")
        self.ray_subsample = ray_subsample
        self.dbound = [float(v) for v in dbound]

        kernel, pad = (1, kernel_size, kernel_size), (0, kernel_size // 2, kernel_size // 2)
        layers: list[nn.Module] = []
        channels = in_channels
        for _ in range(num_layers):
            hidden = _positive_int(hidden_channels, name, "hidden_channels")
            layers += [nn.Conv3d(channels, hidden, kernel, padding=pad), nn.ReLU(inplace=True)]
            channels = hidden
        self.layers = nn.Sequential(*layers)
        # Separate output layers: channel 0 of sigma_layer is THE density of the bin it is applied to.
        self.sigma_layer = nn.Conv3d(channels, 1, kernel, padding=pad)
        self.radiance_layer = nn.Conv3d(channels, out_channels, kernel, padding=pad)

    def forward(
        self,
        embedding: Tensor,
        generator: torch.Generator | None = None,
        ray_index: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Render colour (radiance) and depth for every camera.

        Args:
            embedding: (B, N, C, D, H', W') the frustum volume e_I^PER.
            generator: optional torch.Generator for the ray subset.
            ray_index: optional (B, N, R) int64 pixel indices (row-major in the rendered
                (u H', u W') grid) to render instead of a random subset.

        Returns:
            dict (with rays subsampled, (H, W) below is replaced by (R,)):
            ``'sigma'`` (B, N, D, H, W), ``'radiance'`` (B, N, D, C_out, H, W),
            ``'weights'`` / ``'transmittance'`` (B, N, D, H, W), ``'rendered'``
            (B, N, C_out, H, W), ``'depth'`` (B, N, H, W) metres from the camera,
            ``'acc'`` (B, N, H, W), ``'ray_index'`` (B, N, R) or None,
            ``'sample_depths'`` (D,) metres; H = u H', W = u W'.
        """
        name = type(self).__name__
        if not isinstance(embedding, Tensor):
            raise TypeError(
                f"{name}: embedding must be the frustum volume (B, N, C, D, H', W'), got {type(embedding).__name__}"
            )
        if embedding.dim() != 6:
            raise ValueError(
                f"{name}: embedding must be the frustum volume (B, N, C, D, H', W'), got {tuple(embedding.shape)}"
            )
        batch, cams, chans, bins, height, width = embedding.shape
        if chans != self.in_channels or bins != self.num_samples:
            raise DataError(
                f"{name}: embedding (B, N, C, D, H', W') = {tuple(embedding.shape)} does not match in_channels="
                f"{self.in_channels} and D={self.num_samples} depth bins of dbound={self.dbound}"
            )
        out_h, out_w = height * self.upsample, width * self.upsample
        num_pixels = out_h * out_w
        if ray_index is None and self.training and self.ray_subsample is not None and self.ray_subsample < num_pixels:
            ray_index = sample_ray_index((batch, cams), num_pixels, self.ray_subsample, embedding.device, generator)
        if ray_index is not None:
            if ray_index.shape[:2] != (batch, cams) or ray_index.dim() != 3:
                raise ValueError(
                    f"{name}: ray_index must be (B, N, R) = ({batch}, {cams}, R), got {tuple(ray_index.shape)}"
                )
            flat_index = ray_index.reshape(batch * cams, 1, 1, -1)  # (B*N, 1, 1, R)

        pick_early = ray_index is not None and self.kernel_size == 1 and self.upsample == 1
        if self.kernel_size == 1 and embedding.stride(2) == 1:
            # Channels-last frustum (the LSS layout, a permuted view of (B, N, D, H', W', C)): the 1x1
            # convs are linear maps over the innermost dim, applied without copying the volume.
            x = embedding.permute(0, 1, 3, 4, 5, 2).reshape(batch * cams, bins, height * width, chans)
            if pick_early:  # pointwise layers commute with picking pixels: pick first
                # index_select keeps only the indices for backward; gather would keep the whole
                # frustum volume alive (about 0.64 GB at the paper's size).
                rows = torch.arange(batch * cams * bins, device=x.device).view(batch * cams, bins, 1) * (
                    height * width) + ray_index.reshape(batch * cams, 1, -1)  # (B*N, D, R)
                x = x.reshape(-1, chans).index_select(0, rows.reshape(-1)).view(batch * cams, bins, -1, chans)
            for layer in self.layers:
                x = F.linear(x, layer.weight.flatten(1), layer.bias) if isinstance(layer, nn.Conv3d) else layer(x)
            sigma_logits = F.linear(x, self.sigma_layer.weight.flatten(1), self.sigma_layer.bias)  # (B*N, D, P, 1)
            radiance_logits = F.linear(x, self.radiance_layer.weight.flatten(1), self.radiance_layer.bias)
            spatial_in = (x.shape[2], 1) if pick_early else (height, width)
            sigma_logits = sigma_logits.permute(0, 3, 1, 2).reshape(batch * cams, 1, bins, *spatial_in)
            radiance_logits = radiance_logits.permute(0, 3, 1, 2).reshape(
                batch * cams, self.out_channels, bins, *spatial_in
            )  # (B*N, C_out, D, h, w)
        else:
            x = embedding.reshape(batch * cams, chans, bins, height, width)  # (B*N, C, D, H', W')
            if pick_early:  # pointwise convs commute with picking pixels: pick first
                x = x.reshape(batch * cams, chans, bins, num_pixels)
                x = x.gather(-1, flat_index.expand(-1, chans, bins, -1)).unsqueeze(-1)  # (B*N, C, D, R, 1)
            feats = self.layers(x)
            sigma_logits = self.sigma_layer(feats)  # (B*N, 1, D, h, w)
            radiance_logits = self.radiance_layer(feats)  # (B*N, C_out, D, h, w)
        if self.upsample > 1:
            sigma_logits = self._upsample(sigma_logits)
            radiance_logits = self._upsample(radiance_logits)
        rays = -1
        if ray_index is not None:
            rays = ray_index.shape[-1]
            if not pick_early:
                sigma_logits = self._pick(sigma_logits, flat_index)
                radiance_logits = self._pick(radiance_logits, flat_index)
        sigma = self.activate_sigma(sigma_logits).reshape(batch * cams, bins, -1)  # (B*N, D, P)
        radiance = self.activate_radiance(radiance_logits).reshape(batch * cams, self.out_channels, bins, -1)

        # Rays first, samples last; radiance laid out (rays, C, D) so render_rays reads it without a copy.
        sigma_rays = sigma.transpose(1, 2)  # (B*N, P, D)
        values_rays = radiance.permute(0, 3, 1, 2).contiguous().transpose(-1, -2)  # (B*N, P, D, C_out)
        out = self.render(sigma_rays, values_rays)

        spatial = (out_h, out_w) if rays == -1 else (rays,)
        c_out = self.out_channels
        return {
            "sigma": sigma.view(batch, cams, bins, *spatial),
            "radiance": radiance.view(batch, cams, c_out, bins, *spatial).transpose(2, 3),  # (B, N, D, C_out, ...)
            # Views of the ray-major outputs (no copies): (B*N, P, S) -> (B, N, S, *spatial).
            "weights": out.weights.view(batch, cams, *spatial, bins).movedim(-1, 2),
            "transmittance": out.transmittance.view(batch, cams, *spatial, bins).movedim(-1, 2),
            "rendered": out.rendered.view(batch, cams, *spatial, c_out).movedim(-1, 2),
            "depth": out.depth.view(batch, cams, *spatial),
            "acc": out.acc.view(batch, cams, *spatial),
            "ray_index": ray_index,
            "sample_depths": self.sample_depths,
        }

    def _upsample(self, logits: Tensor) -> Tensor:
        """(B*N, C, D, h, w) -> (B*N, C, D, u h, u w), bilinear per (channel, bin): bins never mix."""
        n, c, d, h, w = logits.shape
        up = F.interpolate(
            logits.reshape(n, c * d, h, w), scale_factor=self.upsample, mode="bilinear", align_corners=False
        )
        return up.view(n, c, d, h * self.upsample, w * self.upsample)

    @staticmethod
    def _pick(logits: Tensor, flat_index: Tensor) -> Tensor:
        """(B*N, C, D, h, w) x (B*N, 1, 1, R) -> (B*N, C, D, R)."""
        n, c, d = logits.shape[:3]
        return logits.reshape(n, c, d, -1).gather(-1, flat_index.expand(-1, c, d, -1))

    def extra_repr(self) -> str:
        return (
            f"dbound={self.dbound}, samples={self.num_samples}, upsample={self.upsample}, "
            f"ray_subsample={self.ray_subsample}, sigma_activation={self.sigma_activation!r}"
        )
