"""Image necks: ``FPN`` and BEVFusion's ``GeneralizedLSSFPN`` (tuple of maps in, tuple of maps out)."""

from nsmae.models.necks.fpn import FPN, GeneralizedLSSFPN

__all__ = ["FPN", "GeneralizedLSSFPN"]
