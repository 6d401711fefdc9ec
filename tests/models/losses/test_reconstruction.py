"""ReconstructionLoss: the paper's three terms against float64 by hand; weights explicit and never silently 0."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from nsmae.errors import BuildError, ConfigError, NsmaeError
from nsmae.models.losses import ReconstructionLoss
from nsmae.registry import MODELS


def _paper_losses():
    return {
        "color": MODELS.build(dict(type="ReconstructionLoss", p=2, weight=1e4, modality="color", channel_dim=2)),
        "depth_per": MODELS.build(dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_per")),
        "depth_bev": MODELS.build(dict(type="ReconstructionLoss", p=1, weight=1e-2, modality="depth_bev")),
    }


def test_the_papers_three_terms_equal_weight_times_float64_and_all_train():
    gen = torch.Generator().manual_seed(0)
    color_pred = torch.rand(2, 3, 3, 4, 5, generator=gen, requires_grad=True)
    color_tgt = torch.rand(2, 3, 3, 4, 5, generator=gen)
    per_pred = (torch.rand(2, 3, 4, 5, generator=gen) * 50).requires_grad_(True)
    per_tgt = torch.rand(2, 3, 4, 5, generator=gen) * 50
    per_valid = torch.rand(2, 3, 4, 5, generator=gen) < 0.3
    bev_pred = (torch.rand(2, 6, 7, generator=gen) * 8).requires_grad_(True)
    bev_tgt = torch.rand(2, 6, 7, generator=gen) * 8
    bev_valid = torch.rand(2, 6, 7, generator=gen) < 0.5
    losses = _paper_losses()
    out = {}
    out.update(losses["color"](color_pred, color_tgt))
    out.update(losses["depth_per"](per_pred, per_tgt, per_valid))
    out.update(losses["depth_bev"](bev_pred, bev_tgt, bev_valid))

    # Independent float64: mean over rays of sum_c |d|^2 (colour), mean over valid rays of |d| (depths).
    c = color_pred.detach().numpy().astype(np.float64) - color_tgt.numpy()
    want_color = (c**2).sum(2).mean()
    d = np.abs(per_pred.detach().numpy().astype(np.float64) - per_tgt.numpy())
    want_per = d[per_valid.numpy()].mean()
    b = np.abs(bev_pred.detach().numpy().astype(np.float64) - bev_tgt.numpy())
    want_bev = b[bev_valid.numpy()].mean()
    for key, weight, want in (("color", 1e4, want_color), ("depth_per", 1e-2, want_per), ("depth_bev", 1e-2, want_bev)):
        assert out[f"loss_{key}"].item() == pytest.approx(weight * want, rel=1e-5)
        assert out[f"{key}_err"].item() == pytest.approx(want, rel=1e-5)
        assert out[f"loss_{key}"].item() != 0
        assert not out[f"{key}_err"].requires_grad
    total = sum(v for k, v in out.items() if k.startswith("loss"))
    total.backward()
    for pred in (color_pred, per_pred, bev_pred):
        assert pred.grad is not None and pred.grad.abs().sum() > 0
    # Only valid depth rays receive gradient, each 1e-2 * sign / n_valid.
    expected = 1e-2 * torch.sign(per_pred.detach() - per_tgt) * per_valid / per_valid.sum()
    torch.testing.assert_close(per_pred.grad, expected)


def test_weights_are_constant_over_steps():
    loss = ReconstructionLoss(p=1, weight=1e-2, modality="depth_per")
    pred, target = torch.full((4, 4), 3.0), torch.zeros(4, 4)
    values = [loss(pred, target)["loss_depth_per"].item() for _ in range(5)]
    assert values == [pytest.approx(0.03)] * 5
    assert "weight" not in loss.state_dict()  # no checkpoint can rewrite it either


def test_weight_is_required_and_zero_must_be_explicit():
    with pytest.raises(BuildError, match="missing required argument 'weight'"):
        MODELS.build(dict(type="ReconstructionLoss", p=1, modality="depth_per"))
    with pytest.warns(UserWarning, match=r"ReconstructionLoss\('depth_bev'\) has weight 0"):
        zero = ReconstructionLoss(p=1, weight=0, modality="depth_bev")
    assert zero(torch.ones(3), torch.zeros(3))["depth_bev_err"].item() == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ReconstructionLoss(p=1, weight=1e-8, modality="depth_bev")  # tiny but explicit: no warning
    with pytest.raises(ConfigError, match="weight must be a finite number >= 0"):
        ReconstructionLoss(p=1, weight=-1.0, modality="color")
    with pytest.raises(ConfigError, match="weight must be a finite number >= 0"):
        ReconstructionLoss(p=1, weight=float("nan"), modality="color")
    with pytest.raises(ConfigError, match="p must be a positive number"):
        ReconstructionLoss(p=0, weight=1.0, modality="color")


def test_empty_valid_mask_gives_zero_with_gradient_graph():
    pred = torch.rand(2, 5, requires_grad=True)
    loss = ReconstructionLoss(p=1, weight=1e-2, modality="depth_per")
    out = loss(pred, torch.rand(2, 5), torch.zeros(2, 5, dtype=torch.bool))
    assert out["loss_depth_per"].item() == 0.0 and out["loss_depth_per"].requires_grad
    out["loss_depth_per"].backward()
    assert torch.equal(pred.grad, torch.zeros(2, 5))


def test_invalid_rays_with_inf_targets_leak_nothing():
    pred = torch.rand(6, requires_grad=True)
    target = torch.tensor([1.0, float("inf"), 2.0, float("nan"), 0.5, float("inf")])
    valid = torch.isfinite(target)
    out = ReconstructionLoss(p=2, weight=1.0, modality="depth")(pred, target, valid)
    want = ((pred.detach()[valid].double() - target[valid].double()) ** 2).mean().item()
    assert out["loss_depth"].item() == pytest.approx(want, rel=1e-6)
    out["loss_depth"].backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad[~valid] == 0).all()


def test_channel_mean_reduction_names_and_valid_shapes():
    gen = torch.Generator().manual_seed(1)
    pred, target = torch.rand(2, 3, 10, generator=gen), torch.rand(2, 3, 10, generator=gen)  # (B, C, R) rays
    valid = torch.rand(2, 10, generator=gen) < 0.5
    summed = ReconstructionLoss(p=2, weight=1.0, modality="color", channel_dim=1)(pred, target, valid)
    mean = ReconstructionLoss(p=2, weight=1.0, modality="color", channel_dim=1, channel_reduction="mean",
                              loss_name="loss_rgb")(pred, target, valid)
    assert set(mean) == {"loss_rgb", "rgb_err"}
    assert mean["loss_rgb"].item() == pytest.approx(summed["loss_color"].item() / 3, rel=1e-6)
    # A full-shape valid mask counts a ray only where all its channels are valid.
    full = valid.unsqueeze(1).expand(2, 3, 10).clone()
    same = ReconstructionLoss(p=2, weight=1.0, modality="color", channel_dim=1)(pred, target, full)
    assert same["loss_color"].item() == pytest.approx(summed["loss_color"].item())
    with pytest.raises(ValueError, match=r"valid \(2, 3\) must have the ray shape \(2, 10\)") as err:
        ReconstructionLoss(p=2, weight=1.0, modality="color", channel_dim=1)(pred, target, valid[:, :3])
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match="must have the same shape"):
        ReconstructionLoss(p=2, weight=1.0, modality="color")(pred, target[:, :2])
    with pytest.raises(ConfigError, match="loss_name must start with 'loss'"):
        ReconstructionLoss(p=2, weight=1.0, modality="color", loss_name="rgb")


def test_p_other_than_one_or_two():
    pred, target = torch.tensor([2.0, -1.0]), torch.tensor([0.0, 0.0])
    out = ReconstructionLoss(p=1.5, weight=2.0, modality="x")(pred, target)
    assert out["loss_x"].item() == pytest.approx(2.0 * (2**1.5 + 1) / 2)


def test_bf16_predictions_are_reduced_in_float32():
    pred = torch.full((1000,), 10.0, dtype=torch.bfloat16, requires_grad=True)
    out = ReconstructionLoss(p=1, weight=1.0, modality="depth")(pred, torch.zeros(1000))
    assert out["loss_depth"].dtype == torch.float32 and out["loss_depth"].item() == pytest.approx(10.0)
