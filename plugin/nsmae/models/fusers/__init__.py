"""Fusers of per-modality BEV maps (B, C_i, Y, X): ``ConvFuser`` (BEVFusion) and ``ConcatFuser``."""

from nsmae.models.fusers.conv_fuser import ConcatFuser, ConvFuser

__all__ = ["ConcatFuser", "ConvFuser"]
