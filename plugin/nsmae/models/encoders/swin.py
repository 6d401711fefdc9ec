"""Swin Transformer image encoder (Liu et al. 2021), written in-house (no timm, no mmcv).

Hierarchical vision transformer: a 4x4 patch embedding, then four stages of blocks that attend
within non-overlapping ``window_size x window_size`` windows, every second block on windows shifted
by ``window_size // 2`` (a cyclic shift plus an attention mask, so that tokens only attend to tokens
that were neighbours before the shift), with a learned relative position bias per head; a patch
merging layer (2x2 neighbourhood concat + linear) halves the resolution between stages. Stage ``i``
has stride ``4 * 2**i`` and ``embed_dims * 2**i`` channels (Swin-T: 96, 192, 384, 768).

Inputs whose feature size is not a multiple of the window are padded at the bottom / right (and
odd sizes before patch merging); with ``mask_padding=True`` (default) the padded tokens are masked
out as attention keys, so the output does not depend on the padding. mmdetection's Swin (used by
BEVFusion) lets padded zero tokens take part in attention: ``mask_padding=False`` reproduces it.

Parameter names are mmdetection's ``SwinTransformer`` (``patch_embed.projection``,
``stages.{i}.blocks.{j}.attn.w_msa.{qkv,proj,relative_position_bias_table}``,
``stages.{i}.blocks.{j}.ffn.layers.{0.0,1}``, ``stages.{i}.downsample.{norm,reduction}``,
``norm{i}``), and patch merging concatenates the 2x2 neighbourhood in ``nn.Unfold`` order (channel
major: ``c * 4 + 2 * dy + dx``) as mmdetection does, so an mmdetection / BEVFusion checkpoint loads
after stripping its prefix (``backbone.`` / ``encoders.camera.backbone.``; with ``out_indices`` ending
before the last stage, the later stages are not built: load with ``strict=False`` and check that no
key of the encoder is missing). The original Microsoft
checkpoints (``layers.{i}.blocks.{j}.attn.qkv``, ``mlp.fc1``, merging order ``[x00, x10, x01, x11]``; what
BEVFusion initialises from) load through :func:`convert_original_swin_state_dict`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from nsmae.errors import ConfigError
from nsmae.registry import MODELS

__all__ = [
    "SwinTransformer",
    "convert_original_swin_state_dict",
    "window_partition",
    "window_reverse",
    "relative_position_index",
    "shifted_window_mask",
]


# ----------------------------------------------------------------------------- window helpers
def window_partition(x: Tensor, window_size: int) -> Tensor:
    """``(B, H, W, C)`` -> ``(B * nW, ws, ws, C)`` windows, row-major over the ``(H/ws, W/ws)`` grid.
    ``H`` and ``W`` must be multiples of ``ws``."""
    b, h, w, c = x.shape
    ws = window_size
    x = x.reshape(b, h // ws, ws, w // ws, ws, c)  # (B, H/ws, ws, W/ws, ws, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, ws, ws, c)


def window_reverse(windows: Tensor, window_size: int, height: int, width: int) -> Tensor:
    """Inverse of :func:`window_partition`: ``(B * nW, ws, ws, C)`` -> ``(B, H, W, C)``."""
    ws = window_size
    c = windows.shape[-1]
    b = windows.shape[0] // ((height // ws) * (width // ws))
    x = windows.reshape(b, height // ws, width // ws, ws, ws, c)  # (B, H/ws, W/ws, ws, ws, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, height, width, c)


def relative_position_index(window_size: int) -> Tensor:
    """``(ws*ws, ws*ws)`` int64: for tokens ``i = (hi, wi)``, ``j = (hj, wj)`` of a window (row-major),
    the row of the bias table for their offset: ``(hi - hj + ws - 1) * (2 ws - 1) + (wi - wj + ws - 1)``."""
    ws = window_size
    coords = torch.stack(torch.meshgrid(torch.arange(ws), torch.arange(ws), indexing="ij")).flatten(1)  # (2, L)
    rel = coords[:, :, None] - coords[:, None, :] + (ws - 1)  # (2, L, L)
    return rel[0] * (2 * ws - 1) + rel[1]


def _regions(n: int, window_size: int, shift: int, device) -> Tensor:
    """Region label (0, 1, 2) of each row of a shifted, padded axis of length ``n``."""
    i = torch.arange(n, device=device)
    return (i >= n - window_size).long() + (i >= n - shift).long()


def shifted_window_mask(
    height: int,
    width: int,
    window_size: int,
    shift: int,
    valid_hw: tuple[int, int] | None = None,
    device=None,
) -> Tensor | None:
    """The additive attention mask of (shifted) window attention, ``(nW, ws*ws, ws*ws)`` with 0 where a
    query may attend to a key and ``-inf`` where not; None when nothing is masked.

    With ``shift > 0`` the feature map was rolled by ``(-shift, -shift)``, so the last window row and
    column hold tokens from up to three image regions that were not neighbours; a token may only
    attend to tokens of its own region. With ``valid_hw = (h, w)`` smaller than ``(height, width)``
    the rows ``>= h`` and columns ``>= w`` (before the roll) are padding: real queries do not attend
    to them (padding queries still do, so that no row of the mask is all ``-inf``; their outputs are
    cropped away).

    Args:
        height, width: the padded feature size (multiples of ``window_size``).
        window_size: the window side ``ws``.
        shift: the cyclic shift (0 for plain windows).
        valid_hw: the unpadded feature size, or None when there is no padding.
    """
    pad = valid_hw is not None and (valid_hw[0] < height or valid_hw[1] < width)
    if shift == 0 and not pad:
        return None
    ws = window_size
    label = torch.zeros(height, width, dtype=torch.long, device=device)
    if shift > 0:
        label = _regions(height, ws, shift, device)[:, None] * 3 + _regions(width, ws, shift, device)[None, :]
    label_w = window_partition(label[None, :, :, None], ws).reshape(-1, ws * ws)  # (nW, L)
    allowed = label_w[:, :, None] == label_w[:, None, :]  # (nW, L, L) query x key
    if pad:
        is_pad = torch.zeros(height, width, dtype=torch.bool, device=device)
        is_pad[valid_hw[0]:, :] = True
        is_pad[:, valid_hw[1]:] = True
        if shift > 0:
            is_pad = torch.roll(is_pad, shifts=(-shift, -shift), dims=(0, 1))
        pad_w = window_partition(is_pad[None, :, :, None], ws).reshape(-1, ws * ws)  # (nW, L)
        allowed &= ~(pad_w[:, None, :] & ~pad_w[:, :, None])
    mask = torch.zeros(allowed.shape, device=device)
    return mask.masked_fill(~allowed, float("-inf"))


class DropPath(nn.Module):
    """Stochastic depth: zero a whole residual branch per sample with probability ``p`` (train only)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        shape = (x.shape[0],) + (1,) * (x.dim() - 1)
        return x * x.new_empty(shape).bernoulli_(keep).div_(keep)


# ----------------------------------------------------------------------------- attention
class WindowMSA(nn.Module):
    """Multi-head self-attention inside windows with a relative position bias.

    Args:
        embed_dims: token channels ``C``; num_heads: heads (``C`` must divide by it);
        window_size: window side ``ws``; qkv_bias: learn a bias for q, k, v;
        attn_drop_rate, proj_drop_rate: dropout on attention weights / the output.
    """

    def __init__(self, embed_dims: int, num_heads: int, window_size: int, qkv_bias: bool = True,
                 attn_drop_rate: float = 0.0, proj_drop_rate: float = 0.0):
        super().__init__()
        if embed_dims % num_heads:
            raise ConfigError(f"WindowMSA: embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.window_size = window_size
        self.scale = (embed_dims // num_heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window_size - 1) ** 2, num_heads))
        self.register_buffer("relative_position_index", relative_position_index(window_size))
        self.qkv = nn.Linear(embed_dims, embed_dims * 3, bias=qkv_bias)
        self.attn_drop = float(attn_drop_rate)
        self.proj = nn.Linear(embed_dims, embed_dims)
        self.proj_drop = nn.Dropout(proj_drop_rate)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def relative_position_bias(self) -> Tensor:
        """``(heads, L, L)`` bias added to the attention logits (``L = ws * ws``)."""
        length = self.window_size**2
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)]  # (L*L, heads)
        return bias.view(length, length, self.num_heads).permute(2, 0, 1)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """``x`` ``(B * nW, L, C)`` window tokens; ``mask`` ``(nW, L, L)`` additive (0 / -inf) or None
        -> ``(B * nW, L, C)``."""
        bw, length, c = x.shape
        qkv = self.qkv(x).view(bw, length, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B*nW, heads, L, C/heads)
        bias = self.relative_position_bias().to(x.dtype)  # (heads, L, L)
        if mask is not None:
            nw = mask.shape[0]
            attn_mask = bias.unsqueeze(0) + mask.to(x.dtype).unsqueeze(1)  # (nW, heads, L, L)
            q, k, v = (t.reshape(bw // nw, nw, *t.shape[1:]) for t in (q, k, v))  # (B, nW, heads, L, C/h)
        else:
            attn_mask = bias
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.attn_drop if self.training else 0.0, scale=self.scale
        )
        out = out.reshape(bw, self.num_heads, length, c // self.num_heads).transpose(1, 2).reshape(bw, length, c)
        return self.proj_drop(self.proj(out))


class ShiftWindowMSA(nn.Module):
    """(Shifted) window attention over a ``(B, H * W, C)`` token map: pad to multiples of the window,
    roll by ``-shift``, attend within windows, roll back, crop."""

    def __init__(self, embed_dims: int, num_heads: int, window_size: int, shift_size: int = 0,
                 qkv_bias: bool = True, attn_drop_rate: float = 0.0, proj_drop_rate: float = 0.0,
                 drop_path_rate: float = 0.0, mask_padding: bool = True):
        super().__init__()
        if not 0 <= shift_size < window_size:
            raise ConfigError(f"ShiftWindowMSA: shift_size must be in [0, {window_size}), got {shift_size}")
        self.window_size = window_size
        self.shift_size = shift_size
        self.mask_padding = mask_padding
        self.w_msa = WindowMSA(embed_dims, num_heads, window_size, qkv_bias, attn_drop_rate, proj_drop_rate)
        self.drop = DropPath(drop_path_rate)
        self._mask_cache: dict[tuple, Tensor | None] = {}

    def _mask(self, hp: int, wp: int, h: int, w: int, device) -> Tensor | None:
        valid = (h, w) if self.mask_padding else None
        key = (hp, wp, valid, str(device))
        if key not in self._mask_cache:
            if len(self._mask_cache) > 16:
                self._mask_cache.clear()
            self._mask_cache[key] = shifted_window_mask(hp, wp, self.window_size, self.shift_size, valid, device)
        return self._mask_cache[key]

    def forward(self, x: Tensor, hw_shape: tuple[int, int]) -> Tensor:
        """``x`` ``(B, H * W, C)`` with ``hw_shape = (H, W)`` -> ``(B, H * W, C)``."""
        b, length, c = x.shape
        h, w = hw_shape
        ws, s = self.window_size, self.shift_size
        x = x.reshape(b, h, w, c)  # (B, H, W, C)
        pad_b, pad_r = (-h) % ws, (-w) % ws
        x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
        hp, wp = h + pad_b, w + pad_r
        if s > 0:
            x = torch.roll(x, shifts=(-s, -s), dims=(1, 2))
        windows = window_partition(x, ws).reshape(-1, ws * ws, c)  # (B*nW, L, C)
        windows = self.w_msa(windows, self._mask(hp, wp, h, w, x.device))
        x = window_reverse(windows.reshape(-1, ws, ws, c), ws, hp, wp)  # (B, Hp, Wp, C)
        if s > 0:
            x = torch.roll(x, shifts=(s, s), dims=(1, 2))
        x = x[:, :h, :w, :].reshape(b, h * w, c)
        return self.drop(x)


class FFN(nn.Module):
    """The block's MLP (Linear -> GELU -> Linear), named as mmcv's ``FFN`` (``layers.0.0``, ``layers.1``)."""

    def __init__(self, embed_dims: int, hidden: int, drop_rate: float = 0.0, drop_path_rate: float = 0.0):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(embed_dims, hidden), nn.GELU(), nn.Dropout(drop_rate)),
            nn.Linear(hidden, embed_dims),
            nn.Dropout(drop_rate),
        )
        self.drop = DropPath(drop_path_rate)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.drop(self.layers(x))


class SwinBlock(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm1(x))`` then ``x + ffn(norm2(x))``."""

    def __init__(self, embed_dims: int, num_heads: int, window_size: int, shift: bool, mlp_ratio: float,
                 qkv_bias: bool, drop_rate: float, attn_drop_rate: float, drop_path_rate: float,
                 mask_padding: bool, with_cp: bool = False):
        super().__init__()
        self.with_cp = with_cp
        self.norm1 = nn.LayerNorm(embed_dims)
        self.attn = ShiftWindowMSA(embed_dims, num_heads, window_size, window_size // 2 if shift else 0,
                                   qkv_bias, attn_drop_rate, drop_rate, drop_path_rate, mask_padding)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = FFN(embed_dims, int(embed_dims * mlp_ratio), drop_rate, drop_path_rate)

    def _forward(self, x: Tensor, hw_shape: tuple[int, int]) -> Tensor:
        x = x + self.attn(self.norm1(x), hw_shape)
        return self.ffn(self.norm2(x))

    def forward(self, x: Tensor, hw_shape: tuple[int, int]) -> Tensor:
        if self.with_cp and x.requires_grad:
            return checkpoint(self._forward, x, hw_shape, use_reentrant=False)
        return self._forward(x, hw_shape)


class PatchMerging(nn.Module):
    """Halve the resolution: concat each 2x2 neighbourhood (``nn.Unfold`` channel order
    ``c * 4 + 2 * dy + dx``, padding odd sizes at the bottom / right), LayerNorm, Linear 4C -> 2C."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(4 * in_channels)
        self.reduction = nn.Linear(4 * in_channels, out_channels, bias=False)

    def forward(self, x: Tensor, hw_shape: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        """``(B, H * W, C)`` -> ``(B, ceil(H/2) * ceil(W/2), C_out)`` and the new ``(H, W)``."""
        b, _, c = x.shape
        h, w = hw_shape
        x = x.reshape(b, h, w, c).permute(0, 3, 1, 2)  # (B, C, H, W)
        x = F.pad(x, (0, w % 2, 0, h % 2))
        h2, w2 = (h + 1) // 2, (w + 1) // 2
        x = x.reshape(b, c, h2, 2, w2, 2).permute(0, 2, 4, 1, 3, 5).reshape(b, h2 * w2, 4 * c)  # (B, L', 4C)
        return self.reduction(self.norm(x)), (h2, w2)


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch x patch`` conv embedding (input padded at the bottom / right) + LayerNorm."""

    def __init__(self, in_channels: int, embed_dims: int, patch_size: int, patch_norm: bool):
        super().__init__()
        self.patch_size = patch_size
        self.projection = nn.Conv2d(in_channels, embed_dims, patch_size, stride=patch_size)
        self.norm = nn.LayerNorm(embed_dims) if patch_norm else nn.Identity()

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """``(B, C_in, H, W)`` -> ``(B, H' * W', C)`` tokens and ``(H', W')``."""
        p = self.patch_size
        x = F.pad(x, (0, (-x.shape[-1]) % p, 0, (-x.shape[-2]) % p))
        x = self.projection(x)  # (B, C, H', W')
        hw = (x.shape[2], x.shape[3])
        return self.norm(x.flatten(2).transpose(1, 2)), hw


class SwinBlockSequence(nn.Module):
    """One stage: ``depth`` blocks alternating plain / shifted windows, then optional patch merging."""

    def __init__(self, embed_dims: int, num_heads: int, depth: int, window_size: int, mlp_ratio: float,
                 qkv_bias: bool, drop_rate: float, attn_drop_rate: float, drop_path_rates: Sequence[float],
                 downsample: bool, mask_padding: bool, with_cp: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(
            SwinBlock(embed_dims, num_heads, window_size, i % 2 == 1, mlp_ratio, qkv_bias, drop_rate,
                      attn_drop_rate, drop_path_rates[i], mask_padding, with_cp)
            for i in range(depth)
        )
        self.downsample = PatchMerging(embed_dims, 2 * embed_dims) if downsample else None

    def forward(self, x: Tensor, hw_shape: tuple[int, int]):
        """Returns ``(x_next, hw_next, out, hw)``: the merged tokens for the next stage and this stage's
        output before merging."""
        for block in self.blocks:
            x = block(x, hw_shape)
        if self.downsample is None:
            return x, hw_shape, x, hw_shape
        x_down, hw_down = self.downsample(x, hw_shape)
        return x_down, hw_down, x, hw_shape


# ----------------------------------------------------------------------------- the encoder
@MODELS.register_module()
class SwinTransformer(nn.Module):
    """Swin Transformer encoder returning multi-scale feature maps (defaults: Swin-T).

    Args:
        in_channels: input image channels.
        embed_dims: channels of stage 0 (doubled by each patch merging).
        patch_size: side of the patch embedding (the stride of stage 0).
        window_size: attention window side.
        mlp_ratio: hidden / embed channels of each block's MLP.
        depths: blocks per stage; num_heads: attention heads per stage.
        qkv_bias: learn a bias for q, k, v.
        drop_rate, attn_drop_rate: dropout after the embedding / MLP / projection, on attention weights.
        drop_path_rate: stochastic depth, rising linearly from 0 to this over all blocks.
        patch_norm: LayerNorm after the patch embedding.
        out_indices: stages (0..3) whose outputs are returned (each after its own LayerNorm ``norm{i}``).
        frozen_stages: freeze the patch embedding (``0``) and stages ``1..frozen_stages`` (with their
            output norms); -1 freezes nothing.
        mask_padding: mask padded tokens out of attention (see the module docstring).
        with_cp: gradient checkpointing per block (recompute activations in backward: less memory,
            about a third more time).

    Attributes:
        out_channels, out_strides: channels and strides of the returned maps.
    """

    def __init__(
        self,
        in_channels: int = 3,
        embed_dims: int = 96,
        patch_size: int = 4,
        window_size: int = 7,
        mlp_ratio: float = 4.0,
        depths: Sequence[int] = (2, 2, 6, 2),
        num_heads: Sequence[int] = (3, 6, 12, 24),
        qkv_bias: bool = True,
        drop_rate: float = 0.0,
        attn_drop_rate: float = 0.0,
        drop_path_rate: float = 0.2,
        patch_norm: bool = True,
        out_indices: Sequence[int] = (1, 2, 3),
        frozen_stages: int = -1,
        mask_padding: bool = True,
        with_cp: bool = False,
    ):
        super().__init__()
        depths, num_heads = tuple(depths), tuple(num_heads)
        if len(depths) != len(num_heads) or not depths:
            raise ConfigError(f"SwinTransformer: depths {depths} and num_heads {num_heads} must have the same length")
        num_stages = len(depths)
        out_indices = tuple(int(i) for i in out_indices)
        if not out_indices or any(i not in range(num_stages) for i in out_indices) or list(out_indices) != sorted(
            set(out_indices)
        ):
            raise ConfigError(
                f"SwinTransformer: out_indices must be increasing stage indices in 0..{num_stages - 1}, "
                f"got {out_indices!r}"
            )
        if frozen_stages not in range(-1, out_indices[-1] + 2):
            raise ConfigError(
                f"SwinTransformer: frozen_stages must be in -1..{out_indices[-1] + 1} (the stages built for "
                f"out_indices={out_indices!r}), got {frozen_stages!r}"
            )
        self.out_indices = out_indices
        self.frozen_stages = frozen_stages
        self.patch_embed = PatchEmbed(in_channels, embed_dims, patch_size, patch_norm)
        self.drop_after_pos = nn.Dropout(drop_rate)
        rates = torch.linspace(0, drop_path_rate, sum(depths)).tolist()
        self.stages = nn.ModuleList()
        channels = []
        dims = embed_dims
        # Stages after the last out index are not built (their parameters would never get a gradient,
        # which DistributedDataParallel rejects); the last built stage has no patch merging.
        built = out_indices[-1] + 1
        for i in range(built):
            start = sum(depths[:i])
            self.stages.append(
                SwinBlockSequence(dims, num_heads[i], depths[i], window_size, mlp_ratio, qkv_bias, drop_rate,
                                  attn_drop_rate, rates[start:start + depths[i]], i < built - 1, mask_padding,
                                  with_cp)
            )
            channels.append(dims)
            dims *= 2
        for i in out_indices:
            self.add_module(f"norm{i}", nn.LayerNorm(channels[i]))
        self.out_channels = [channels[i] for i in out_indices]
        self.out_strides = [patch_size * 2**i for i in out_indices]
        self.apply(self._init_weights)
        self._freeze_stages()

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def _freeze_stages(self) -> None:
        if self.frozen_stages < 0:
            return
        frozen: list[nn.Module] = [self.patch_embed]
        for i in range(self.frozen_stages):
            frozen.append(self.stages[i])
            if i in self.out_indices:
                frozen.append(getattr(self, f"norm{i}"))
        for m in frozen:
            m.eval()
            for p in m.parameters():
                p.requires_grad = False

    def train(self, mode: bool = True) -> SwinTransformer:
        """Set train mode, keeping frozen stages in eval mode (no dropout / drop path there)."""
        super().train(mode)
        self._freeze_stages()
        return self

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        """``x`` ``(B, C_in, H, W)`` -> a tuple of ``(B, C_i, ceil(H / s_i), ceil(W / s_i))`` maps, one per
        out index (256x704 with out_indices (1, 2, 3): 32x88, 16x44, 8x22)."""
        x, hw = self.patch_embed(x)
        x = self.drop_after_pos(x)
        outs = []
        for i, stage in enumerate(self.stages):
            x, hw_next, out, hw_out = stage(x, hw)
            if i in self.out_indices:
                out = getattr(self, f"norm{i}")(out)
                b, _, c = out.shape
                outs.append(out.reshape(b, *hw_out, c).permute(0, 3, 1, 2).contiguous())  # (B, C, H, W)
            hw = hw_next
        return tuple(outs)


# Original patch merging concatenates [x(0,0), x(1,0), x(0,1), x(1,1)] (offsets (dy, dx)); unfold order
# position p = 2 dy + dx, so original slot k holds unfold position _ORIG_TO_UNFOLD[k] (its own inverse).
_ORIG_TO_UNFOLD = [0, 2, 1, 3]


def convert_original_swin_state_dict(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """Map a state dict of the original Microsoft Swin Transformer (e.g. ``swin_tiny_patch4_window7_224.pth``'s
    ``model`` entry) to this module's names and patch-merging channel order.

    Renames ``layers.`` -> ``stages.``, ``attn.`` -> ``attn.w_msa.``, ``mlp.fc1`` / ``mlp.fc2`` ->
    ``ffn.layers.0.0`` / ``ffn.layers.1``, ``patch_embed.proj`` -> ``patch_embed.projection``; reorders
    the merging ``reduction`` weight's input channels and ``norm`` parameters from the original
    ``[x00, x10, x01, x11]`` concatenation to ``nn.Unfold`` order; drops the classifier (``head.*``),
    the final ``norm.*`` (this encoder has one norm per output instead) and the ``attn_mask`` buffers.
    Load the result with ``strict=False``: the output norms ``norm{i}`` stay freshly initialised.
    """
    out: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        if key.startswith(("head.", "norm.")) or key.endswith("attn_mask"):
            continue
        new_key = key
        if key.startswith("layers."):
            new_key = "stages." + key[len("layers."):]
            new_key = new_key.replace(".attn.", ".attn.w_msa.").replace(".mlp.fc1.", ".ffn.layers.0.0.")
            new_key = new_key.replace(".mlp.fc2.", ".ffn.layers.1.")
            if ".downsample.reduction." in key:  # (out, 4C): columns k * C + c -> c * 4 + p
                o, four_c = value.shape
                value = value.reshape(o, 4, four_c // 4)[:, _ORIG_TO_UNFOLD].transpose(1, 2).reshape(o, four_c)
            elif ".downsample.norm." in key:  # (4C,)
                value = value.reshape(4, -1)[_ORIG_TO_UNFOLD].transpose(0, 1).reshape(-1)
        elif key.startswith("patch_embed.proj."):
            new_key = key.replace("patch_embed.proj.", "patch_embed.projection.")
        out[new_key] = value
    return out
