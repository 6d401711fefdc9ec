"""The faithful BEVFusion NS-MAE wiring: depth-aware LSS fed the MASKED lidar depth, BEV depth rendered from the
concatenated branch maps, and render targets as registered components (intensity, and a user's own)."""

import copy
import textwrap

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_model, config_context
from nsmae.config import Config
from nsmae.errors import BuildError
from nsmae.models.view_transforms.lss import project_points_to_depth
from nsmae.registry import DATASETS, FUNCTIONS, MODELS

register_all_modules()

REPO = __import__("pathlib").Path(__file__).resolve().parents[3]


def _build(cfg, model: dict):
    return MODELS.build(model, path="model", context=config_context(cfg))


def _grad(model, prefix: str) -> float:
    return sum(float(p.grad.abs().sum()) for n, p in model.named_parameters() if n.startswith(prefix)
               and p.grad is not None)


def _batch(cfg, n=2):
    ds_cfg = copy.deepcopy(cfg.train_dataloader.dataset)
    ds_cfg["pipeline"] = cfg.test_pipeline
    ds = DATASETS.build(ds_cfg, context=config_context(cfg))
    return FUNCTIONS.get("multimodal_collate")([ds[i] for i in range(n)])


def test_a_depth_aware_lss_is_never_fed_the_unmasked_targets(tiny_pretrain_cfg):
    cfg = copy.deepcopy(tiny_pretrain_cfg.model)
    assert cfg["detector"]["embedding"]["view_transform"]["depth_input"] is True
    no_masker = copy.deepcopy(cfg)
    no_masker["maskers"]["depth"] = None
    with pytest.raises(BuildError, match="depth-aware.*no 'depth' entry.*DepthPointMasker"):
        _build(tiny_pretrain_cfg, no_masker)
    plain = copy.deepcopy(cfg)
    plain["detector"]["embedding"]["view_transform"]["depth_input"] = False
    with pytest.raises(BuildError, match="maskers.depth is set but the embedding's view transform takes no depth"):
        _build(tiny_pretrain_cfg, plain)

    model = _build(tiny_pretrain_cfg, cfg).train()
    batch = _batch(tiny_pretrain_cfg)
    keep = batch["depth_per_target"].clone()
    kwargs, masks = model._masked_inputs(batch, apply=True)
    vt = model.embedding.view_transform
    full = project_points_to_depth(batch["points"], batch["cam_intrinsic"], batch["cam2lidar"],
                                   batch.get("img_aug_matrix"), batch.get("lidar_aug_matrix"), vt.image_size)
    seen = (kwargs["sparse_depth"][:, :, 0] > 0).flatten(2).sum(-1).double()  # (B, N) points the camera sees
    total = (full[:, :, 0] > 0).flatten(2).sum(-1).double()
    assert total.min() > 50
    # exactly round(0.1 n) of each image's n depth points are left (90 % masked, SPEC), at the same pixels
    assert torch.equal(seen, total - torch.round(0.9 * total))
    assert ((kwargs["sparse_depth"] > 0) <= (full > 0)).all()
    assert torch.equal(batch["depth_per_target"], keep)  # the target is untouched
    # the camera branch really gets the masked copy: its frustum changes with the depth input
    with torch.no_grad():
        model.eval()
        a = model.embedding(batch, sparse_depth=kwargs["sparse_depth"])["e_img_bev"]
        b = model.embedding(batch)["e_img_bev"]  # unmasked points, as the detector at fine-tuning
    assert not torch.allclose(a, b)


def test_bev_depth_is_rendered_from_the_concatenated_branches(tiny_pretrain_cfg):
    model = build_model(tiny_pretrain_cfg).eval()
    seen = {}
    model.render_heads["bev"].register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0]))
    with torch.no_grad():
        out = model.render(_batch(tiny_pretrain_cfg), mask=False)
    emb = out["embedding"]
    want = torch.cat([emb["e_img_bev"], emb["e_lidar_bev"]], dim=1)  # [e_I^BEV; e_L^BEV], camera first
    assert seen["x"].shape[1] == 32 + 64 and torch.equal(seen["x"], want)
    post = Config.fromfile(str(REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny-postfuser_pretrain_synthetic.py"))
    assert post.model.bev_input == "fused" and post.model.render_heads.bev.in_channels == 64


def test_intensity_is_a_fourth_modality(synthetic_root):
    cfg = Config.fromfile(str(REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny-intensity_pretrain_synthetic.py"))
    cfg.merge_from_dict({"train_dataloader.dataset.data_root": str(synthetic_root)})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = _batch(cfg)
    assert batch["intensity_per_target"].shape == batch["depth_per_target"].shape
    assert 0 <= batch["intensity_bev_target"].min() and batch["intensity_bev_target"].max() <= 1
    out = model.loss(batch)
    assert {"loss_intensity_per", "loss_intensity_bev", "loss_color", "loss_depth_per", "loss_depth_bev"} <= set(out)
    # I^PER compares channel 3 of the perspective head's radiance (colour is 0-2) on the depth rays: by hand
    model.zero_grad()
    out["loss_intensity_per"].backward(retain_graph=True)
    radiance_w = model.render_heads["per"].radiance_layer.weight.grad.flatten(1).abs().sum(1)  # per out channel
    assert radiance_w[3] > 0 and torch.all(radiance_w[:3] == 0)  # only the intensity channel is trained by it
    model.zero_grad()
    out["loss_intensity_bev"].backward()
    assert _grad(model, "embedding.pts_middle_encoder.") > 0
    preds = model.eval().predict(batch)
    cams = batch["img"].shape[1]
    assert preds[0]["color_per"].shape[:2] == (cams, 3) and preds[0]["intensity_per"].shape[:2] == (cams, 1)


def test_a_users_own_target_from_their_file(tmp_path, synthetic_root):
    (tmp_path / "my_targets.py").write_text(textwrap.dedent('''
        import torch
        from nsmae.models.renderers.targets import RenderTarget
        from nsmae.registry import MODELS

        @MODELS.register_module()
        class BEVOccupancyTarget(RenderTarget):
            """The BEV ray's accumulated opacity against 'this column has a lidar point'."""
            def __init__(self):
                super().__init__("bev", "acc")
            def make(self, batch, grid):
                return batch["depth_bev_valid"].float(), None
    '''))
    (tmp_path / "cfg.py").write_text(textwrap.dedent(f'''
        _base_ = ["{REPO / 'configs' / 'nsmae' / 'nsmae_bevfusion-tiny_pretrain_synthetic.py'}"]
        custom_imports = dict(imports=["my_targets"], allow_failed_imports=False)
        model = dict(losses=dict(occupancy=dict(type="ReconstructionLoss", p=2, weight=1.0,
                                                target=dict(type="BEVOccupancyTarget"))))
    '''))
    cfg = Config.fromfile(str(tmp_path / "cfg.py"))
    cfg.merge_from_dict({"train_dataloader.dataset.data_root": str(synthetic_root)})
    model = build_model(cfg).train()
    batch = _batch(cfg)
    out = model.loss(batch)
    acc = model.render(batch)["bev"]["acc"]
    assert acc.shape == batch["depth_bev_valid"].shape
    assert out["occupancy_err"].item() > 0 and "loss_occupancy" in out
    out["loss_occupancy"].backward()
    assert _grad(model, "embedding.pts_middle_encoder.") > 0
