"""Losses (registered in MODELS): the masked-reconstruction terms of NS-MAE."""

from nsmae.models.losses.reconstruction import ReconstructionLoss

__all__ = ["ReconstructionLoss"]
