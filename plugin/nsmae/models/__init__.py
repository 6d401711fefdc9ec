"""Every nn.Module of nsmae, one folder per role; importing this registers them all in MODELS."""

from nsmae.models import (  # noqa: F401
    backbones,
    encoders,
    fusers,
    lidar,
    losses,
    maskers,
    necks,
    renderers,
    view_transforms,
)
