"""Camera (image) encoders: ``ResNet``, ``SwinTransformer`` and ``TinyConvEncoder``.

Every encoder maps ``(B, C_in, H, W)`` images to a tuple of multi-scale feature maps and exposes
``out_channels`` and ``out_strides``; any registered module with that contract can be swapped in by
config (``img_backbone=dict(type=...)``).
"""

from nsmae.models.encoders.resnet import ResNet
from nsmae.models.encoders.swin import SwinTransformer
from nsmae.models.encoders.tiny_conv import TinyConvEncoder

__all__ = ["ResNet", "SwinTransformer", "TinyConvEncoder"]
