"""``FreezeMixin``: a module that can be frozen for fine-tuning or pre-training schedules.

Freezing sets ``requires_grad = False`` on every parameter (with the method
call ``requires_grad_``: assigning a misspelled attribute such as
``param.require_grad = False`` silently freezes nothing) and keeps every
normalisation layer in eval mode, so that running statistics stop moving too.
A frozen module's parameters and buffers are unchanged by a training step.
"""

from __future__ import annotations

from torch import nn

__all__ = ["FreezeMixin"]

_NORMS = (nn.modules.batchnorm._BatchNorm, nn.GroupNorm, nn.LayerNorm, nn.modules.instancenorm._InstanceNorm)


class FreezeMixin:
    """Mix into an ``nn.Module`` (before ``nn.Module`` in the bases); call ``freeze()`` or pass ``frozen=True``."""

    frozen: bool = False

    def freeze(self) -> None:
        """Stop gradients into every parameter and keep normalisation layers in eval mode."""
        self.frozen = True
        for p in self.parameters():
            p.requires_grad_(False)
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            for m in self.modules():
                if isinstance(m, _NORMS):
                    m.eval()
        return self
