"""Render heads (conditional rendering networks), their ray samplers and the render targets."""

from nsmae.models.renderers.base import BaseRenderHead
from nsmae.models.renderers.bev import BEVRenderHead
from nsmae.models.renderers.fpn_perspective import FPNPerspectiveRenderHead
from nsmae.models.renderers.perspective import PerspectiveRenderHead
from nsmae.models.renderers.ray_samplers import (
    RaySamples,
    depth_bin_samples,
    gather_rays,
    height_bin_samples,
    sample_ray_index,
)
from nsmae.models.renderers.targets import (
    DEFAULT_TARGETS,
    ColorTarget,
    DepthTarget,
    IntensityTarget,
    RenderTarget,
    make_color_target,
)

__all__ = [
    "BaseRenderHead",
    "PerspectiveRenderHead",
    "FPNPerspectiveRenderHead",
    "BEVRenderHead",
    "RaySamples",
    "depth_bin_samples",
    "height_bin_samples",
    "sample_ray_index",
    "gather_rays",
    "make_color_target",
    "RenderTarget",
    "ColorTarget",
    "DepthTarget",
    "IntensityTarget",
    "DEFAULT_TARGETS",
]
