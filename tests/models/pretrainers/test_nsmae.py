"""NSMAEPretrainer end to end on generated data: targets, freezing, export, overfitting, bad configs."""

import copy

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_model, config_context, input_metadata
from nsmae.errors import BuildError, ConfigError, DataError
from nsmae.registry import DATASETS, FUNCTIONS, MODELS
from nsmae.runner.checkpoint import load_weights

register_all_modules()


def _build(cfg, model: dict):
    """A changed ``model`` dict of the config ``cfg``, built with the config's geometry and classes."""
    return MODELS.build(model, path="model", context=config_context(cfg))


def _batch(cfg, pipeline_key="test_pipeline", n=2):
    ds_cfg = copy.deepcopy(cfg.train_dataloader.dataset)
    ds_cfg["pipeline"] = cfg[pipeline_key]
    ds = DATASETS.build(ds_cfg, context=config_context(cfg))
    return FUNCTIONS.get("multimodal_collate")([ds[i] for i in range(n)])


def test_loss_terms_and_targets_never_touched(tiny_pretrain_cfg):
    torch.manual_seed(0)
    model = build_model(tiny_pretrain_cfg)
    batch = _batch(tiny_pretrain_cfg)
    keep = {k: batch[k].clone() for k in ("img", "voxels", "voxel_coords", "depth_per_target", "depth_bev_target")}
    out = model.loss(batch)
    assert set(out) == {"loss_color", "color_err", "loss_depth_per", "depth_per_err", "loss_depth_bev",
                        "depth_bev_err"}
    for k in ("color", "depth_per", "depth_bev"):  # every term is alive: non-zero, and weight x error
        assert out[f"loss_{k}"].item() > 0
        w = model.losses[k].weight
        assert out[f"loss_{k}"].item() == pytest.approx(w * out[f"{k}_err"].item(), rel=1e-5)
    for k, v in keep.items():  # masking made copies; the batch (and the targets in it) is unchanged
        assert torch.equal(batch[k], v), k
    # The masker really masked: about half of the 4x4 patches of the encoder's input differ from the image.
    masked = model.render(batch)["masked_img"]
    diff = (masked != batch["img"]).any(dim=2).float()  # (B, N, H, W)
    frac = diff.unfold(2, 4, 4).unfold(3, 4, 4).amax((-1, -2)).mean().item()
    assert frac == pytest.approx(0.5, abs=0.02)
    assert masked.untyped_storage().data_ptr() != batch["img"].untyped_storage().data_ptr()


def test_freeze_really_freezes(tiny_pretrain_cfg):
    cfg = copy.deepcopy(tiny_pretrain_cfg.model)
    cfg["freeze"] = ["embedding.pts_middle_encoder"]
    model = _build(tiny_pretrain_cfg, cfg).train()
    frozen = {n: p.detach().clone() for n, p in model.named_parameters()
              if n.startswith("embedding.pts_middle_encoder")}
    assert frozen and all(not p.requires_grad for n, p in model.named_parameters() if n in frozen)
    bn = [m for m in model.embedding.pts_middle_encoder.modules()
          if isinstance(m, torch.nn.modules.batchnorm._NormBase)]
    stats = [m.running_mean.clone() for m in bn]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)  # weight decay would move them too
    batch = _batch(tiny_pretrain_cfg)
    loss = sum(v for k, v in model.loss(batch).items() if k.startswith("loss"))
    loss.backward()
    opt.step()
    for n, p in model.named_parameters():
        if n in frozen:
            assert torch.equal(p, frozen[n]), n
    assert all(not m.training for m in bn) and all(torch.equal(m.running_mean, s) for m, s in zip(bn, stats))
    moved = [n for n, p in model.named_parameters() if n.startswith("embedding.img_backbone") and p.grad is not None]
    assert moved  # the rest still trains
    with pytest.raises(BuildError, match=r"freeze: no sub-module 'embedding.pts_middel_encoder'"):
        _build(tiny_pretrain_cfg, {**cfg, "freeze": ["embedding.pts_middel_encoder"]})


@pytest.mark.parametrize("bev_input", ["concat", "fused"])
def test_exported_embedding_loads_into_the_detector_layout(tmp_path, tiny_pretrain_cfg, bev_input):
    cfg = copy.deepcopy(tiny_pretrain_cfg.model)
    cfg["bev_input"] = bev_input
    if bev_input == "fused":
        cfg["render_heads"]["bev"]["in_channels"] = 64
    model = _build(tiny_pretrain_cfg, cfg)
    path = tmp_path / "embedding.pth"
    model.export_embedding(path)

    class Detector(torch.nn.Module):  # the detector layout: embedding + task heads
        def __init__(self):
            super().__init__()
            self.embedding = _build(tiny_pretrain_cfg, tiny_pretrain_cfg.model.detector.embedding)
            self.head = torch.nn.Conv2d(64, 10, 1)

    det = Detector()
    report = load_weights(det, path)
    missing = sorted(k for k in report["missing"] if k.startswith("embedding."))
    fuser = sorted(f"embedding.{k}" for k in det.embedding.state_dict()  # BatchNorm fills a missing step count
                   if k.startswith("fuser.") and not k.endswith("num_batches_tracked"))
    # Rendering from the concatenated branches trains no fuser weight, so none is exported (the fine-tune
    # initialises it, as scratch does); rendering from the fuser's output exports it with the rest.
    assert missing == (fuser if bev_input == "concat" else [])
    assert fuser and not report["unexpected"]
    for k, v in model.embedding.state_dict().items():
        if f"embedding.{k}" not in missing:
            assert torch.equal(det.embedding.state_dict()[k], v), k


def _overfit(cfg, steps, lr):
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = _batch(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    first = last = None
    for _ in range(steps):
        out = model.loss(batch)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss")).backward()
        opt.step()
        last = {k: float(v) for k, v in out.items() if k.endswith("_err")}
        first = first or last
    return {k: first[k] / last[k] for k in first}, first, last


def test_overfits_two_samples_quickly(tiny_pretrain_cfg):
    """Both depth errors fall 5x within 120 steps on 2 samples; colour falls too (CPU)."""
    gain, first, last = _overfit(tiny_pretrain_cfg, 120, 6e-3)
    assert gain["depth_per_err"] > 5 and gain["depth_bev_err"] > 5, (first, last)
    assert gain["color_err"] > 1.0, (first, last)


@pytest.mark.slow
def test_overfits_two_samples(tiny_pretrain_cfg):
    """400 steps on 2 samples: colour error down 10x, both depth errors down 5x.

    Rays at the feature-grid pixels (``upsample=1``, targets at stride 8), as the paper renders them: one ray
    per feature pixel, each with its own features. Measured here: colour 24.7x, D^PER 74.5x, D^BEV 26.2x
    (101 s on one core). The tiny config's default ``upsample=2`` interpolates density and radiance logits
    bilinearly to a 2x finer render; that interpolation caps how much colour detail two samples can be fitted
    to (7.3x in 400 steps), which is why the test uses the paper's layout.
    """
    cfg = copy.deepcopy(tiny_pretrain_cfg)
    cfg.merge_from_dict({"model.render_heads.per.upsample": 1})
    for key in ("train_pipeline", "test_pipeline"):
        for step in cfg[key]:
            if step["type"] == "MakeDepthTargets":
                step["downsample"] = 8
    cfg.train_dataloader.dataset.pipeline = cfg.train_pipeline
    gain, first, last = _overfit(cfg, 400, 6e-3)
    assert gain["color_err"] > 10, (first, last)
    assert gain["depth_per_err"] > 5 and gain["depth_bev_err"] > 5, (first, last)


def test_bad_configs_are_explained(tiny_pretrain_cfg):
    cfg = copy.deepcopy(tiny_pretrain_cfg.model)
    with pytest.raises(BuildError, match="detector must be a detector config dict with an 'embedding'"):
        _build(tiny_pretrain_cfg, {**cfg, "detector": {"type": "BEVFusion"}})
    with pytest.raises(BuildError, match=r"losses.depth_bev needs render_heads.bev"):
        _build(tiny_pretrain_cfg, {**cfg, "render_heads": {"per": cfg["render_heads"]["per"]}})
    with pytest.raises(BuildError, match=r"losses.colour: no built-in target has this name.*target=dict"):
        _build(tiny_pretrain_cfg, {**cfg, "losses": {"colour": cfg["losses"]["color"]}})
    with pytest.raises(BuildError, match=r"bev_input must be one of"):
        _build(tiny_pretrain_cfg, {**cfg, "bev_input": "fuser"})
    model = _build(tiny_pretrain_cfg, cfg)
    batch = _batch(tiny_pretrain_cfg)
    del batch["depth_bev_target"]
    with pytest.raises(DataError, match="add MakeDepthTargets"):
        model.loss(batch)
    assert issubclass(BuildError, Exception) and issubclass(ConfigError, Exception)


def test_export_tool_keeps_exactly_the_embedding_keys(tmp_path, tiny_pretrain_cfg):
    import subprocess
    import sys

    from nsmae.runner.checkpoint import atomic_torch_save

    repo = __import__("pathlib").Path(__file__).resolve().parents[3]
    model = build_model(tiny_pretrain_cfg)
    ckpt = tmp_path / "latest.pth"
    inputs = input_metadata(tiny_pretrain_cfg)
    atomic_torch_save({"state_dict": model.state_dict(), "meta": {"epoch": 3, "iter": 30, "inputs": inputs,
                                                                  "config": "# the config text"}}, ckpt)
    out = tmp_path / "emb.pth"
    r = subprocess.run([sys.executable, str(repo / "data_tools" / "export_embedding.py"), str(ckpt), str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    exported = torch.load(out, weights_only=True)
    sd = exported["state_dict"]
    assert exported["meta"]["inputs"] == inputs and exported["meta"]["config"] == "# the config text"
    # the same keys as the in-process export: the fuser, which no loss reaches here, is left out of both
    assert sorted(sd) == sorted(model.embedding_state_dict())
    assert not any(k.startswith("embedding.fuser.") for k in sd) and any(".dtransform." in k for k in sd)
    atomic_torch_save({"state_dict": {"head.weight": torch.zeros(1)}}, tmp_path / "bad.pth")
    r = subprocess.run([sys.executable, str(repo / "data_tools" / "export_embedding.py"), str(tmp_path / "bad.pth"),
                        str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "no 'embedding.*' weights" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("loss, reaches, misses", [
    # colour and D^PER render from the camera frustum e_per: they train the camera branch only
    ("color", ("img_backbone", "img_neck", "view_transform"), ("pts_middle_encoder", "fuser")),
    ("depth_per", ("img_backbone", "img_neck", "view_transform"), ("pts_middle_encoder", "fuser")),
    # D^BEV renders from [e_I^BEV; e_L^BEV] (the paper): it trains both encoders and never the fuser
    ("depth_bev", ("pts_middle_encoder", "img_backbone", "view_transform"), ("fuser",)),
    # ... and from the fuser's output (the post-fuser variant): the fuser too
    ("depth_bev:fused", ("pts_middle_encoder", "fuser", "img_backbone"), ()),
])
def test_each_loss_reaches_the_branches_it_renders_from(tiny_pretrain_cfg, loss, reaches, misses):
    """Which embedding parts each reconstruction loss trains (the ablation's rows differ by exactly this)."""
    cfg = copy.deepcopy(tiny_pretrain_cfg.model)
    if loss.endswith(":fused"):
        loss = loss.split(":")[0]
        cfg["bev_input"] = "fused"
        cfg["render_heads"]["bev"]["in_channels"] = 64
    cfg["losses"] = {k: (v if k == loss else None) for k, v in cfg["losses"].items()}
    if loss != "depth_bev":
        cfg["render_heads"]["bev"] = None
    torch.manual_seed(0)
    model = _build(tiny_pretrain_cfg, cfg).train()
    out = model.loss(_batch(tiny_pretrain_cfg))
    assert sorted(k for k in out if k.startswith("loss")) == [f"loss_{loss}"]
    out[f"loss_{loss}"].backward()

    def has_grad(module):
        grads = [p.grad for n, p in model.named_parameters() if n.startswith(f"embedding.{module}.")]
        assert grads, module
        return any(g is not None and g.abs().sum() > 0 for g in grads)

    for m in reaches:
        assert has_grad(m), f"{loss} does not reach {m}"
    for m in misses:
        assert not has_grad(m), f"{loss} reaches {m}"
