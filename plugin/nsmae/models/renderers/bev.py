"""Bird's-eye-view (BEV) render head: the fused BEV map -> depth seen from above (+ extra modalities)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.renderers.base import BaseRenderHead, _positive_int
from nsmae.models.renderers.ray_samplers import height_bin_samples
from nsmae.registry import MODELS
from nsmae.structures import Geometry

__all__ = ["BEVRenderHead"]


@MODELS.register_module()
class BEVRenderHead(BaseRenderHead):
    """Decode a BEV embedding into a column of D' height-bin densities per cell and render straight down.

    Input: the fused BEV map (B, C, Y, X): rows along y, columns along x, cell (0, 0)
    at (x_min, y_min) (docs/conventions.md, "Grids"). Conv layers (``Conv2d``, kernel k, same size)
    produce, per cell,

    - ``sigma_layer``: D' channels; channel k is the density of height sample k
      COUNTED FROM THE TOP: it covers z in (z_max - (k + 1) dz, z_max - k dz],
      ``dz = (z_max - z_min) / D'``;
    - ``radiance_layer`` (only when ``out_channels > 0``): D' x C_out channels in
      bin-major order, channel ``k * C_out + c`` = modality c of sample k.

    Each cell is a ray going straight down from z_max; the rendered depth is the
    distance below z_max in metres (sample k at ``k dz``, the paper's eq. 4, or
    ``(k + 1/2) dz`` with ``sample_position='centre'``). The authors used one 3x3
    conv (``num_layers=0, kernel_size=3``) on the 80 + 256 fused channels -> 41 bins.

    Args:
        in_channels: C of the BEV embedding.
        hidden_channels: channels of the hidden conv layers.
        num_layers: hidden conv + ReLU layers before the output layers.
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the pre-trainer): rays go
            down from ``z_max`` of its point-cloud range.
        num_height_bins: D', samples per vertical ray (default: one per voxel layer, ``geometry.height_bins``).
        out_channels: extra modalities rendered along the rays (e.g. 1 for intensity).
        kernel_size: k of every conv (odd).
        sigma_activation, radiance_activation, background: see :class:`BaseRenderHead`.
        sample_position: ``'start'`` or ``'centre'`` of each height bin.
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        num_layers: int,
        geometry: Geometry | Mapping | None = None,
        num_height_bins: int | None = None,
        out_channels: int = 0,
        kernel_size: int = 3,
        sigma_activation: str = "relu",
        radiance_activation: str = "sigmoid",
        background: None | str | Sequence[float] = None,
        sample_position: str = "start",
    ):
        geometry = Geometry.build(geometry, type(self).__name__)
        point_cloud_range = geometry.point_cloud_range
        num_height_bins = geometry.height_bins if num_height_bins is None else num_height_bins
        samples = height_bin_samples(point_cloud_range, num_height_bins, sample_position)
        super().__init__(samples, sigma_activation, radiance_activation, background)
        name = type(self).__name__
        self.in_channels = _positive_int(in_channels, name, "in_channels")
        self.out_channels = _positive_int(out_channels, name, "out_channels", minimum=0)
        num_layers = _positive_int(num_layers, name, "num_layers", minimum=0)
        self.kernel_size = _positive_int(kernel_size, name, "kernel_size")
        if kernel_size % 2 == 0:
            raise ConfigError(f"{name}: kernel_size must be odd (same-size output), got {kernel_size}")
        if background is not None and not isinstance(background, str) and self.out_channels == 0:
            raise ConfigError(f"{name}: a background value needs out_channels > 0 (there is nothing to render)")
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        pad = kernel_size // 2
        layers: list[nn.Module] = []
        channels = in_channels
        for _ in range(num_layers):
            hidden = _positive_int(hidden_channels, name, "hidden_channels")
            layers += [nn.Conv2d(channels, hidden, kernel_size, padding=pad), nn.ReLU(inplace=True)]
            channels = hidden
        self.layers = nn.Sequential(*layers)
        self.sigma_layer = nn.Conv2d(channels, num_height_bins, kernel_size, padding=pad)
        self.radiance_layer = (
            nn.Conv2d(channels, num_height_bins * out_channels, kernel_size, padding=pad) if out_channels else None
        )

    @property
    def sample_heights(self) -> Tensor:
        """(D',) z (m) of each sample position, top first."""
        return self.point_cloud_range[5] - self.sample_t

    def forward(self, embedding: Tensor) -> dict[str, Tensor]:
        """Render BEV depth (and extra modalities) for every cell.

        Args:
            embedding: (B, C, Y, X) BEV map, rows along y, columns along x.

        Returns:
            dict: ``'sigma'``, ``'weights'``, ``'transmittance'`` (B, D', Y, X) (sample k = k-th
            from the top), ``'depth'`` (B, Y, X) metres below z_max, ``'acc'`` (B, Y, X),
            ``'sample_depths'`` (D',); with ``out_channels > 0`` also ``'radiance'``
            (B, D', C_out, Y, X) and ``'rendered'`` (B, C_out, Y, X).
        """
        name = type(self).__name__
        if not isinstance(embedding, Tensor):
            raise TypeError(
                f"{name}: embedding must be a BEV map (B, C={self.in_channels}, Y, X), got {type(embedding).__name__}"
            )
        if embedding.dim() != 4 or embedding.shape[1] != self.in_channels:
            raise ValueError(
                f"{name}: embedding must be a BEV map (B, C={self.in_channels}, Y, X), got {tuple(embedding.shape)}"
            )
        batch, _, rows, cols = embedding.shape
        bins, c_out = self.num_samples, self.out_channels
        feats = self.layers(embedding)
        sigma = self.activate_sigma(self.sigma_layer(feats))  # (B, D', Y, X)
        sigma_rays = sigma.permute(0, 2, 3, 1)  # (B, Y, X, D')
        radiance = values_rays = None
        if self.radiance_layer is not None:
            radiance = self.activate_radiance(self.radiance_layer(feats)).view(batch, bins, c_out, rows, cols)
            values_rays = radiance.permute(0, 3, 4, 2, 1).contiguous().transpose(-1, -2)  # (B, Y, X, D', C_out)
        out = self.render(sigma_rays, values_rays)
        result = {
            "sigma": sigma,
            "weights": out.weights.permute(0, 3, 1, 2),  # (B, D', Y, X)
            "transmittance": out.transmittance.permute(0, 3, 1, 2),
            "depth": out.depth,  # (B, Y, X)
            "acc": out.acc,
            "sample_depths": self.sample_depths,
        }
        if radiance is not None:
            result["radiance"] = radiance  # (B, D', C_out, Y, X)
            result["rendered"] = out.rendered.permute(0, 3, 1, 2)  # (B, C_out, Y, X)
        return result

    def extra_repr(self) -> str:
        return (
            f"point_cloud_range={self.point_cloud_range}, samples={self.num_samples}, "
            f"out_channels={self.out_channels}, sigma_activation={self.sigma_activation!r}"
        )
