"""Self-supervised pre-training wrappers around a detector's embedding network."""

from nsmae.models.pretrainers.nsmae import NSMAEPretrainer

__all__ = ["NSMAEPretrainer"]
