"""Every nn.Module of nsmae, one folder per role; importing this registers them all in MODELS."""

from nsmae.models import (  # noqa: F401  # noqa: F401  (composed from the parts above)
    backbones,
    embedding,
    encoders,
    fusers,
    lidar,
    losses,
    maskers,
    necks,
    pretrainers,
    renderers,
    view_transforms,
)
