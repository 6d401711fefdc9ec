"""FPN-like perspective render head for embeddings without a camera frustum (VFF): image features -> rays.

The paper's appendix B ("VFF"): VFF fuses the camera features into the voxels (``VoxelImageFusion``), so
there is no LSS frustum e_I^PER to decode; its perspective rendering network is "FPN-like convolution
layers" on the camera encoder's feature maps. Here:

1. each input level l (finest first, ``(B*N, C_l, H_l, W_l)``) gets a 1x1 lateral conv to ``channels``;
   from the coarsest down, the running map is upsampled (nearest) to the next finer level and added to its
   lateral (FPN's top-down path); a 3x3 conv + ReLU stack (``num_convs``) smooths the finest map;
2. two SEPARATE 1x1 output convs give, per pixel of the finest level, D density logits (channel d = depth
   bin d of ``dbound``) and D x C_out radiance logits in bin-major order (channel ``d * C_out + c`` =
   modality c of bin d), optionally upsampled bilinearly by ``upsample``;
3. each pixel is a ray through its centre; samples sit at the depth bins of ``dbound`` (bin start, as the
   frustum head) and are composited by eq. 4 (:func:`nsmae.ops.volume_rendering.render_rays`).

The outputs are :class:`~nsmae.models.renderers.perspective.PerspectiveRenderHead`'s, so the colour, D^PER
and intensity targets, the losses and the metrics are shared. The render grid is ``image_size / stride``
of the finest level (times ``upsample``): ``MakeDepthTargets(downsample=...)`` must match it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from nsmae.errors import ConfigError, DataError
from nsmae.models.renderers.base import BaseRenderHead, _positive_int
from nsmae.models.renderers.ray_samplers import depth_bin_samples
from nsmae.registry import MODELS

__all__ = ["FPNPerspectiveRenderHead"]


@MODELS.register_module()
class FPNPerspectiveRenderHead(BaseRenderHead):
    """Render colour (and any modality) and depth per camera pixel from the camera encoder's feature maps.

    Args:
        in_channels: channels of each input feature level, finest first (VFF: ResNet-50 C3 = ``[512]``).
        channels: FPN channels.
        dbound: [d_min, d_max, step] (m) of the samples along every ray; D = len(arange(*dbound)).
        out_channels: radiance channels (3: RGB; 4: RGB + intensity).
        num_convs: 3x3 conv + ReLU layers after the top-down path.
        upsample: integer factor of the bilinear upsampling of the logits before rendering.
        sigma_activation, radiance_activation, background: see :class:`BaseRenderHead`.
        sample_position: ``'start'`` or ``'centre'`` of each depth bin.

    ``forward(feats, cams)``: ``feats`` the list of ``(B*N, C_l, H_l, W_l)`` maps (the embedding's
    ``img_feats``), ``cams`` = N. Returns the frustum head's dict with ``ray_index`` None.
    """

    #: the embedding output this head reads (the pre-trainer hands it ``emb['img_feats']`` and N)
    reads = "img_feats"

    def __init__(
        self,
        in_channels: Sequence[int],
        channels: int,
        dbound: Sequence[float],
        out_channels: int = 3,
        num_convs: int = 1,
        upsample: int = 1,
        sigma_activation: str = "relu",
        radiance_activation: str = "sigmoid",
        background: None | str | Sequence[float] = None,
        sample_position: str = "start",
    ):
        samples = depth_bin_samples(dbound, sample_position)
        super().__init__(samples, sigma_activation, radiance_activation, background)
        name = type(self).__name__
        if isinstance(in_channels, int) or not in_channels:
            raise ConfigError(f"{name}: in_channels must be a list of the input levels' channels, finest first, "
                              f"got {in_channels!r}")
        self.in_channels = [_positive_int(c, name, "in_channels") for c in in_channels]
        channels = _positive_int(channels, name, "channels")
        self.out_channels = _positive_int(out_channels, name, "out_channels")
        self.upsample = _positive_int(upsample, name, "upsample")
        self.dbound = [float(v) for v in dbound]
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in self.in_channels)
        smooth: list[nn.Module] = []
        for _ in range(_positive_int(num_convs, name, "num_convs", minimum=0)):
            smooth += [nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(inplace=True)]
        self.smooth = nn.Sequential(*smooth)
        d = self.num_samples
        self.sigma_layer = nn.Conv2d(channels, d, 1)  # channel k: the density of depth bin k
        self.radiance_layer = nn.Conv2d(channels, d * self.out_channels, 1)  # channel k * C_out + c

    def forward(self, feats: Sequence[Tensor], cams: int) -> dict[str, Tensor]:
        name = type(self).__name__
        if isinstance(feats, Tensor):
            feats = [feats]
        if len(feats) < len(self.in_channels):
            raise ValueError(f"{name}: got {len(feats)} feature levels, expected {len(self.in_channels)} "
                             f"(in_channels={self.in_channels}, finest first)")
        feats = list(feats)[: len(self.in_channels)]
        for lvl, (f, c) in enumerate(zip(feats, self.in_channels)):
            if f.dim() != 4 or f.shape[1] != c:
                raise DataError(f"{name}: feature level {lvl} is {tuple(f.shape)}, expected (B*N, {c}, H, W)")
        if feats[0].shape[0] % cams:
            raise ValueError(f"{name}: {feats[0].shape[0]} feature maps are not a whole number of {cams} cameras")
        batch = feats[0].shape[0] // cams
        x = self.lateral[-1](feats[-1])
        for lvl in range(len(feats) - 2, -1, -1):  # top-down: coarse to fine
            x = self.lateral[lvl](feats[lvl]) + F.interpolate(x, size=feats[lvl].shape[-2:], mode="nearest")
        x = self.smooth(x)
        sigma_logits, radiance_logits = self.sigma_layer(x), self.radiance_layer(x)  # (B*N, D[, x C], h, w)
        if self.upsample > 1:
            sigma_logits = F.interpolate(sigma_logits, scale_factor=self.upsample, mode="bilinear",
                                         align_corners=False)
            radiance_logits = F.interpolate(radiance_logits, scale_factor=self.upsample, mode="bilinear",
                                            align_corners=False)
        d, c_out = self.num_samples, self.out_channels
        h, w = sigma_logits.shape[-2:]
        sigma = self.activate_sigma(sigma_logits)  # (B*N, D, h, w)
        radiance = self.activate_radiance(radiance_logits).view(batch * cams, d, c_out, h, w)
        sigma_rays = sigma.flatten(2).transpose(1, 2)  # (B*N, P, D)
        values_rays = radiance.flatten(3).permute(0, 3, 1, 2)  # (B*N, P, D, C_out)
        out = self.render(sigma_rays, values_rays)
        return {
            "sigma": sigma.view(batch, cams, d, h, w),
            "radiance": radiance.view(batch, cams, d, c_out, h, w),
            "weights": out.weights.view(batch, cams, h, w, d).movedim(-1, 2),
            "transmittance": out.transmittance.view(batch, cams, h, w, d).movedim(-1, 2),
            "rendered": out.rendered.view(batch, cams, h, w, c_out).movedim(-1, 2),
            "depth": out.depth.view(batch, cams, h, w),
            "acc": out.acc.view(batch, cams, h, w),
            "ray_index": None,
            "sample_depths": self.sample_depths,
        }

    def extra_repr(self) -> str:
        return (f"in_channels={self.in_channels}, samples={self.num_samples}, out_channels={self.out_channels}, "
                f"upsample={self.upsample}, sigma_activation={self.sigma_activation!r}")
