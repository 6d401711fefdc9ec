"""BEV backbones and their neck: ``SECOND`` and ``SECONDFPN`` (BEV maps (B, C, Y, X)), and ``FreezeMixin``."""

from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.models.backbones.second import SECOND
from nsmae.models.backbones.second_fpn import SECONDFPN

__all__ = ["FreezeMixin", "SECOND", "SECONDFPN"]
