"""Every experiment config in configs/ loads and builds on the CPU; every one on the embedded dataset steps.

Configs rot silently otherwise (detectron2's model-zoo test does the same).
"""

from pathlib import Path

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_dataset, build_metrics, build_model
from nsmae.config import Config
from nsmae.datasets.synthetic import SyntheticConfig
from nsmae.registry import FUNCTIONS
from nsmae.structures import Geometry

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted(p for p in (REPO / "configs").rglob("*.py") if "_base_" not in p.parts)

register_all_modules()


@pytest.mark.parametrize("path", CONFIGS, ids=[str(p.relative_to(REPO / "configs")) for p in CONFIGS])
def test_config_builds_and_tiny_ones_step(path, synthetic_root, tmp_path):
    cfg = Config.fromfile(str(path))
    dumped = tmp_path / path.name
    cfg.dump(dumped)
    assert Config.fromfile(str(dumped)).to_dict() == cfg.to_dict()
    if "study" in path.relative_to(REPO / "configs").parts:  # a study description (data_tools/study.py)
        for key in ("pretrain_config", "finetune_config"):
            assert (REPO / cfg[key]).is_file(), f"{path}: {key} {cfg[key]} does not exist"
        if cfg.get("dataset"):  # the generated dataset's spec, merged with its bases, is one the generator takes
            SyntheticConfig(**{k: v for k, v in cfg.dataset.items() if k != "workers"})
        return
    on_embedded_data = (cfg.get("train_dataloader") or {}).get("dataset", {}).get("data_root") == "data/synthetic"
    if not on_embedded_data:
        build_model(cfg)  # real-data (paper-size) configs: construction only
        return
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(synthetic_root), f"{split}.num_workers": 0})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    ds = build_dataset(cfg, "train")
    collate = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])
    batch = collate([ds[0], ds[1]])
    losses = model.loss(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    assert torch.isfinite(total)
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    model.eval()
    val = build_dataset(cfg, "val")
    preds = model.predict(collate([val[0]]))
    assert isinstance(preds, list) and len(preds) == 1


@pytest.mark.parametrize("name", ["bevfusion/bevfusion-tiny_synthetic.py",
                                  "nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py",
                                  "centerpoint/centerpoint-pillar-tiny_synthetic.py"])
def test_changing_only_the_geometry_retargets_every_grid(name, synthetic_root):
    """A robot's smaller, non-square area at other voxels: only `geometry` changes, and every grid follows
    (voxels, sparse shape, LSS bounds, BEV targets, head and map grids, the map metric); one step trains."""
    cfg = Config.fromfile(str(REPO / "configs" / name))
    pillar = "pillar" in name
    cfg.merge_from_dict({
        "geometry.point_cloud_range": [-16.0, -24.0, -3.0, 16.0, 24.0, 5.0],  # 32 m x 48 m
        "geometry.voxel_size": [0.5, 0.5, 8.0] if pillar else [0.125, 0.25, 0.2],
    })
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(synthetic_root), f"{split}.num_workers": 0})
    g = Geometry.build(cfg.geometry)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    ds = build_dataset(cfg, "train")
    collate = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])
    batch = collate([ds[0], ds[1]])
    assert batch["points"][0][:, 1].abs().max() < 24 and batch["points"][0][:, 0].abs().max() < 16
    if not pillar:
        assert batch["voxel_coords"][:, 1:].max(0).values.tolist() <= [39, 191, 255]
        assert tuple(batch["depth_bev_target"].shape[-2:]) == g.bev_shape(4) == (48, 64)  # the 1 m BEV grid
    if "gt_masks_bev" in batch:
        assert tuple(batch["gt_masks_bev"].shape[-2:]) == g.map_shape == (96, 64)
    losses = model.loss(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    assert torch.isfinite(total)
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    total.backward()
    opt.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))
    for metric in build_metrics(cfg, "val_evaluator"):
        if type(metric).__name__ == "BEVSegMetric":
            assert metric.grid_size == (96, 64)
