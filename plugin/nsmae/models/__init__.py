"""Every nn.Module of nsmae, one folder per role; importing this registers them all in MODELS."""

from nsmae.models import (  # noqa: F401
    backbones,
    detectors,
    embedding,
    encoders,
    fusers,
    heads,
    lidar,
    losses,
    maskers,
    necks,
    pretrainers,
    renderers,
    view_transforms,
)
