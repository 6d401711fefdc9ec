"""Swin Transformer: window helpers, the shifted-window mask, the relative position index, a dense
multi-head attention reference (float64), output shapes at 256x704 and the Swin-T parameter count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nsmae.errors import ConfigError
from nsmae.models.encoders import SwinTransformer
from nsmae.models.encoders.swin import (
    DropPath,
    PatchMerging,
    ShiftWindowMSA,
    convert_original_swin_state_dict,
    relative_position_index,
    shifted_window_mask,
    window_partition,
    window_reverse,
)


def test_window_partition_reverse_roundtrip_and_content():
    x = torch.randn(2, 14, 21, 5)
    win = window_partition(x, 7)
    assert win.shape == (2 * 2 * 3, 7, 7, 5)
    # window k of sample b is grid cell (k // 3, k % 3), row-major
    assert torch.equal(win[3], x[0, 7:14, 0:7])
    assert torch.equal(win[4], x[0, 7:14, 7:14])
    assert torch.equal(win[6 + 2], x[1, 0:7, 14:21])
    assert torch.equal(window_reverse(win, 7, 14, 21), x)


def test_relative_position_index_hand_worked_window_2():
    # tokens (0,0), (0,1), (1,0), (1,1); index = (dh + 1) * 3 + (dw + 1)
    expected = torch.tensor([[4, 3, 1, 0], [5, 4, 2, 1], [7, 6, 4, 3], [8, 7, 5, 4]])
    assert torch.equal(relative_position_index(2), expected)


def test_relative_position_index_against_numpy_offsets():
    ws = 7
    idx = relative_position_index(ws).numpy()
    hi, wi = np.divmod(np.arange(ws * ws), ws)
    # the pair's offset (dh, dw) in [-(ws-1), ws-1]^2 read back from the index must be the true offset
    dh, dw = np.divmod(idx, 2 * ws - 1)
    assert np.array_equal(dh - (ws - 1), hi[:, None] - hi[None, :])
    assert np.array_equal(dw - (ws - 1), wi[:, None] - wi[None, :])
    assert idx.min() == 0 and idx.max() == (2 * ws - 1) ** 2 - 1


def test_shifted_window_mask_hand_check():
    # 4x4 map, window 2, shift 1. In the rolled map the row regions are {0, 1} | {2} | {3}, same for
    # columns; region label = 3 * row_region + col_region.
    mask = shifted_window_mask(4, 4, 2, 1)
    assert mask.shape == (4, 4, 4)
    allowed = mask == 0
    # window 0 (rows 0-1, cols 0-1): one region, no masking
    assert allowed[0].all()
    # window 1 (rows 0-1, cols 2-3): tokens (0,2), (0,3), (1,2), (1,3) have labels 1, 2, 1, 2
    assert torch.equal(allowed[1], torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1]]).bool())
    # window 2 (rows 2-3, cols 0-1): labels 3, 3, 6, 6
    assert torch.equal(allowed[2], torch.tensor([[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1]]).bool())
    # window 3: four different regions, each token only sees itself
    assert torch.equal(allowed[3], torch.eye(4, dtype=torch.bool))
    assert torch.isneginf(mask[~allowed]).all()
    assert shifted_window_mask(4, 4, 2, 0) is None


def test_shifted_attention_blocks_wraparound_neighbours():
    torch.manual_seed(0)
    attn = ShiftWindowMSA(8, 2, window_size=2, shift_size=1).double().eval()
    x = torch.randn(1, 16, 8, dtype=torch.float64)
    base = attn(x, (4, 4)).view(4, 4, 8)
    far = x.clone().view(1, 4, 4, 8)
    far[0, 3, 3] += 10.0  # the cyclic roll puts (3, 3) in the same window as (0, 0)
    out_far = attn(far.view(1, 16, 8), (4, 4)).view(4, 4, 8)
    assert torch.equal(out_far[0, 0], base[0, 0])  # not an image neighbour: masked out exactly
    near = x.clone().view(1, 4, 4, 8)
    near[0, 2, 2] += 10.0  # shares the shifted window of (1, 1), same region
    out_near = attn(near.view(1, 16, 8), (4, 4)).view(4, 4, 8)
    assert not torch.allclose(out_near[1, 1], base[1, 1])


def _dense_mha_with_bias(x, attn_module, hw):
    """Plain multi-head attention over all tokens of the map, with the relative position bias read from
    the table at each pair's (dh, dw) offset; float64, written without the module's window code."""
    w_msa = attn_module.w_msa
    ws, heads = w_msa.window_size, w_msa.num_heads
    b, n, c = x.shape
    hd = c // heads
    qkv = x @ w_msa.qkv.weight.T + w_msa.qkv.bias  # (B, n, 3C)
    q, k, v = qkv.split(c, dim=-1)
    q, k, v = (t.view(b, n, heads, hd).transpose(1, 2) for t in (q, k, v))  # (B, heads, n, hd)
    rows, cols = torch.div(torch.arange(n), hw[1], rounding_mode="floor"), torch.arange(n) % hw[1]
    dh = rows[:, None] - rows[None, :] + ws - 1
    dw = cols[:, None] - cols[None, :] + ws - 1
    bias = w_msa.relative_position_bias_table[dh * (2 * ws - 1) + dw].permute(2, 0, 1)  # (heads, n, n)
    logits = q @ k.transpose(-1, -2) / hd**0.5 + bias
    out = (logits.softmax(-1) @ v).transpose(1, 2).reshape(b, n, c)
    return out @ w_msa.proj.weight.T + w_msa.proj.bias


@pytest.mark.parametrize("hw", [(7, 7), (5, 6)])
def test_window_attention_equals_dense_attention_when_window_covers_the_map(hw):
    torch.manual_seed(1)
    attn = ShiftWindowMSA(12, 3, window_size=7, shift_size=0, mask_padding=True).double().eval()
    torch.nn.init.normal_(attn.w_msa.relative_position_bias_table, std=1.0)  # a bias that matters
    x = torch.randn(2, hw[0] * hw[1], 12, dtype=torch.float64)
    torch.testing.assert_close(attn(x, hw), _dense_mha_with_bias(x, attn, hw), rtol=1e-10, atol=1e-10)
    if hw != (7, 7):  # mmdetection's behaviour: zero padding tokens take part in attention
        attn.mask_padding = False
        attn._mask_cache.clear()
        assert not torch.allclose(attn(x, hw), _dense_mha_with_bias(x, attn, hw))


def test_padding_mask_hides_padding_from_real_queries_under_a_shift():
    torch.manual_seed(2)
    attn = ShiftWindowMSA(8, 2, window_size=7, shift_size=3).double().eval()
    out = attn(torch.randn(1, 9 * 10, 8, dtype=torch.float64), (9, 10))  # padded to 14x14
    assert torch.isfinite(out).all() and out.shape == (1, 90, 8)
    mask = shifted_window_mask(14, 14, 7, 3, valid_hw=(9, 10))
    is_pad = torch.zeros(14, 14, dtype=torch.bool)
    is_pad[9:, :] = True
    is_pad[:, 10:] = True
    pad_w = window_partition(torch.roll(is_pad, (-3, -3), (0, 1))[None, :, :, None], 7).reshape(-1, 49)
    real_q_pad_k = ~pad_w[:, :, None] & pad_w[:, None, :]
    assert torch.isneginf(mask[real_q_pad_k]).all()
    assert (mask == 0).any(-1).all()  # no query row is fully masked (no NaN)


def test_patch_merging_uses_unfold_channel_order():
    merge = PatchMerging(2, 3).double()
    x = torch.arange(2 * 2 * 2, dtype=torch.float64).view(1, 2, 2, 2)  # (B, H, W, C): x[0, i, j, c]
    captured = {}
    merge.norm.register_forward_hook(lambda m, i, o: captured.setdefault("in", i[0]))
    merge(x.view(1, 4, 2), (2, 2))
    # nn.Unfold order: channel-major, then (dy, dx) row-major
    unfold = torch.nn.functional.unfold(x.permute(0, 3, 1, 2), 2, stride=2)  # (1, C*4, 1)
    assert torch.equal(captured["in"].view(-1), unfold.view(-1))


def test_swin_t_output_shapes_at_256x704_and_parameter_count():
    model = SwinTransformer().eval()
    assert model.out_channels == [192, 384, 768] and model.out_strides == [8, 16, 32]
    # timm's swin_tiny_patch4_window7_224 has 28,288,354 parameters; minus its classifier (768 * 1000 + 1000)
    # and final norm (2 * 768), plus the three output norms (2 * (192 + 384 + 768)) of out_indices (1, 2, 3)
    assert sum(p.numel() for p in model.parameters()) == 28_288_354 - 769_000 - 1_536 + 2_688
    with torch.no_grad():
        outs = model(torch.randn(1, 3, 256, 704))
    assert [tuple(o.shape) for o in outs] == [(1, 192, 32, 88), (1, 384, 16, 44), (1, 768, 8, 22)]
    assert all(torch.isfinite(o).all() for o in outs)


def test_mmdet_parameter_names():
    keys = set(SwinTransformer().state_dict())
    for key in [
        "patch_embed.projection.weight", "patch_embed.norm.weight",
        "stages.0.blocks.1.attn.w_msa.relative_position_bias_table",
        "stages.0.blocks.1.attn.w_msa.relative_position_index",
        "stages.2.blocks.5.attn.w_msa.qkv.weight", "stages.2.blocks.5.attn.w_msa.proj.bias",
        "stages.1.blocks.0.ffn.layers.0.0.weight", "stages.1.blocks.0.ffn.layers.1.weight",
        "stages.2.downsample.reduction.weight", "stages.2.downsample.norm.weight",
        "norm1.weight", "norm3.bias",
    ]:
        assert key in keys, key
    assert "norm0.weight" not in keys and "stages.3.downsample.norm.weight" not in keys


def test_small_swin_forward_backward_odd_size_and_frozen_stages():
    torch.manual_seed(3)
    model = SwinTransformer(embed_dims=16, depths=(2, 2, 2), num_heads=(1, 2, 4), window_size=3,
                            out_indices=(0, 1, 2), frozen_stages=1, drop_path_rate=0.1)
    model.train()
    for name, p in model.named_parameters():
        assert p.requires_grad == (not name.startswith(("patch_embed.", "stages.0.", "norm0."))), name
    outs = model(torch.randn(2, 3, 30, 45))  # 30x45 -> patches 8x12 (padded) -> 4x6 -> 2x3
    assert [tuple(o.shape) for o in outs] == [(2, 16, 8, 12), (2, 32, 4, 6), (2, 64, 2, 3)]
    sum(o.square().mean() for o in outs).backward()
    for name, p in model.named_parameters():
        assert (p.grad is not None) == p.requires_grad, name
    assert not model.stages[0].training and model.stages[1].training


def test_drop_path():
    dp = DropPath(0.5).train()
    torch.manual_seed(0)
    out = dp(torch.ones(1000, 3))
    vals = set(out.unique().tolist())
    assert vals == {0.0, 2.0}
    assert abs(out.mean().item() - 1.0) < 0.15
    assert torch.equal(dp.eval()(torch.ones(4, 3)), torch.ones(4, 3))


def test_errors():
    with pytest.raises(ConfigError, match=r"depths \(2, 2\) and num_heads \(3,\) must have the same length"):
        SwinTransformer(depths=(2, 2), num_heads=(3,))
    with pytest.raises(ConfigError, match=r"out_indices must be increasing stage indices in 0..3, got \(4,\)"):
        SwinTransformer(out_indices=(4,))
    with pytest.raises(ConfigError, match=r"embed_dims 10 is not divisible by num_heads 3"):
        SwinTransformer(embed_dims=10, depths=(1,), num_heads=(3,), out_indices=(0,))


def test_gradient_checkpointing_gives_the_same_gradients():
    torch.manual_seed(4)
    kw = dict(embed_dims=8, depths=(2, 2), num_heads=(1, 2), window_size=3, out_indices=(0, 1), drop_path_rate=0.0)
    plain, ckpt = SwinTransformer(**kw).double(), SwinTransformer(**kw, with_cp=True).double()
    ckpt.load_state_dict(plain.state_dict())
    x = torch.randn(1, 3, 24, 36, dtype=torch.float64)
    for model in (plain, ckpt):
        sum(o.square().sum() for o in model(x)).backward()
    for (name, a), b in zip(plain.named_parameters(), ckpt.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12, msg=name)


def test_original_swin_checkpoint_conversion():
    """An original-layout (Microsoft) state dict, converted, makes our encoder compute what the original
    architecture computes: checked on patch merging (the part whose channel order differs) against the
    original formula, and on the key mapping of a whole model."""
    torch.manual_seed(5)
    c, o = 3, 5
    w_orig, g_orig, b_orig = torch.randn(o, 4 * c, dtype=torch.float64), torch.randn(4 * c, dtype=torch.float64), \
        torch.randn(4 * c, dtype=torch.float64)
    x = torch.randn(2, 4, 6, c, dtype=torch.float64)  # (B, H, W, C)
    # the original PatchMerging: cat of x[0::2, 0::2], x[1::2, 0::2], x[0::2, 1::2], x[1::2, 1::2], LN, Linear
    cat = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1).reshape(2, -1, 4 * c)
    ref = torch.nn.functional.layer_norm(cat, (4 * c,), g_orig, b_orig) @ w_orig.T
    conv = convert_original_swin_state_dict({
        "layers.0.downsample.reduction.weight": w_orig, "layers.0.downsample.norm.weight": g_orig,
        "layers.0.downsample.norm.bias": b_orig,
    })
    merge = PatchMerging(c, o).double()
    merge.reduction.weight.data = conv["stages.0.downsample.reduction.weight"]
    merge.norm.weight.data = conv["stages.0.downsample.norm.weight"]
    merge.norm.bias.data = conv["stages.0.downsample.norm.bias"]
    out, hw = merge(x.reshape(2, 24, c), (4, 6))
    assert hw == (2, 3)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)

    # the key mapping of a whole (tiny) model: original names -> ours, nothing of ours missing but the out norms
    model = SwinTransformer(embed_dims=8, depths=(2, 2), num_heads=(1, 2), window_size=3, out_indices=(0, 1))
    ours = model.state_dict()
    original = {}
    for k, v in ours.items():
        if k.startswith("norm"):
            continue
        k = k.replace("stages.", "layers.").replace(".attn.w_msa.", ".attn.").replace("patch_embed.projection.",
                                                                                     "patch_embed.proj.")
        original[k.replace(".ffn.layers.0.0.", ".mlp.fc1.").replace(".ffn.layers.1.", ".mlp.fc2.")] = v
    original.update({"head.weight": torch.zeros(10, 16), "norm.weight": torch.ones(16),
                     "layers.0.blocks.1.attn_mask": torch.zeros(1)})
    missing, unexpected = model.load_state_dict(convert_original_swin_state_dict(original), strict=False)
    assert sorted(missing) == ["norm0.bias", "norm0.weight", "norm1.bias", "norm1.weight"] and unexpected == []
