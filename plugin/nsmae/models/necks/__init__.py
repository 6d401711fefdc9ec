"""Image necks: ``FPN`` and BEVFusion's ``GeneralizedLSSFPN`` (tuple of maps in, tuple of maps out)."""

from nsmae.models.necks.fpn import FPN, ConvModule, GeneralizedLSSFPN

__all__ = ["ConvModule", "FPN", "GeneralizedLSSFPN"]
