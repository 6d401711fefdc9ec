"""The memory / speed knobs on the real tiny NS-MAE pre-trainer, each against the plain step it stands for.

- ``render_heads.per.ray_subsample``: the loss over R sampled rays is, exactly, the full render's loss taken at
  those rays (predictions and targets gathered with the same index: a misaligned gather would pass a shape check);
- bf16 autocast on the CPU: every loss term and the gradient are those of float32 within bfloat16's precision
  (8 bits of mantissa), and the terms the loss returns are float32;
- activation checkpointing (``with_cp``) is exact for the Swin-T backbone: tests/models/encoders/test_swin.py;
  gradient accumulation equals the large batch: tests/runner/test_runner.py.
"""

import copy

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import config_context
from nsmae.models.renderers import gather_rays
from nsmae.registry import DATASETS, FUNCTIONS, MODELS

register_all_modules()


def _model(cfg, **per):
    model = copy.deepcopy(cfg.model)
    model["render_heads"]["per"].update(per)
    torch.manual_seed(0)
    return MODELS.build(model, path="model", context=config_context(cfg)).train()


def _batch(cfg, n=2):
    ds = DATASETS.build(copy.deepcopy(cfg.train_dataloader.dataset), context=config_context(cfg))
    return FUNCTIONS.get("multimodal_collate")([ds[i] for i in range(n)])


def test_sampled_rays_give_the_full_renders_loss_at_those_rays(tiny_pretrain_cfg):
    batch = _batch(tiny_pretrain_cfg)
    sub, full = _model(tiny_pretrain_cfg, ray_subsample=37), _model(tiny_pretrain_cfg)
    full.load_state_dict(sub.state_dict())
    full.eval(), sub.eval()  # no dropout / BN-statistics difference between the two forwards
    sub.render_heads["per"].train()  # ... but the head samples rays only in training
    seen = {}  # what each loss module of the sampled model is handed: (prediction, target, valid)
    for name, loss in sub.losses.items():
        loss.register_forward_hook(lambda mod, args, out, name=name: seen.__setitem__(name, args))
    torch.manual_seed(1)
    got = sub.loss(batch)
    torch.manual_seed(1)  # the same masks (drawn before the rays), the same rays
    idx = sub.render(batch)["per"]["ray_index"]
    assert idx is not None and idx.shape == (2, 2, 37)
    torch.manual_seed(1)
    out = full.render(batch)
    assert out["per"]["ray_index"] is None
    per_terms = [n for n, spec in full.targets.items() if spec.head == "per"]
    assert set(per_terms) == {"color", "depth_per"}
    for name in per_terms:
        spec = full.targets[name]
        pred = gather_rays(spec.prediction(out["per"]), idx)
        full_target, valid = spec.make(batch, tuple(out["per"]["depth"].shape[-2:]))
        target, valid = gather_rays(full_target, idx), gather_rays(valid, idx) if valid is not None else None
        s_pred, s_target, s_valid = (tuple(seen[name]) + (None,))[:3]
        torch.testing.assert_close(s_pred, pred, rtol=1e-5, atol=1e-6)  # ray r's render is full's ray idx[r] ...
        torch.testing.assert_close(s_target, target, rtol=0, atol=0)  # ... and its target the pixel idx[r]'s
        assert (s_valid is None) == (valid is None) and (valid is None or torch.equal(s_valid, valid))
        assert not torch.equal(s_target, gather_rays(full_target, idx.roll(1, -1)))  # rays differ: order matters
        want = full.losses[name](pred, target, valid)
        torch.testing.assert_close(got[f"loss_{name}"], want[f"loss_{name}"], rtol=1e-5, atol=1e-7)
    torch.manual_seed(1)
    torch.testing.assert_close(got["loss_depth_bev"], full.loss(batch)["loss_depth_bev"])  # BEV: untouched


def test_bf16_autocast_matches_float32_within_its_precision(tiny_pretrain_cfg):
    batch = _batch(tiny_pretrain_cfg)
    model = _model(tiny_pretrain_cfg)

    def step(autocast: bool):
        model.zero_grad(set_to_none=True)
        torch.manual_seed(2)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            terms = model.loss(batch)
        loss = sum(v for k, v in terms.items() if k.startswith("loss_"))
        loss.backward()
        grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        return terms, grad

    ref, g_ref = step(False)
    got, g_got = step(True)
    for k, v in ref.items():
        assert got[k].dtype == torch.float32, k  # the terms (and what is logged / summed) stay float32
        assert got[k].item() == pytest.approx(v.item(), rel=0.05), k
    cos = torch.nn.functional.cosine_similarity(g_ref.double(), g_got.double(), dim=0)
    assert cos > 0.98
    assert (g_got.norm() / g_ref.norm()).item() == pytest.approx(1.0, rel=0.1)
