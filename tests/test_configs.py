"""Every experiment config in configs/ loads and builds on the CPU; every one on the embedded dataset steps.

Configs rot silently otherwise (detectron2's model-zoo test does the same).
"""

import copy
from pathlib import Path

import pytest
import torch

from nsmae import register_all_modules
from nsmae.config import Config
from nsmae.registry import DATASETS, FUNCTIONS, MODELS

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
        return
    on_embedded_data = (cfg.get("train_dataloader") or {}).get("dataset", {}).get("data_root") == "data/synthetic"
    if not on_embedded_data:
        MODELS.build(cfg.model)  # real-data (paper-size) configs: construction only
        return
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(synthetic_root), f"{split}.num_workers": 0})
    torch.manual_seed(0)
    model = MODELS.build(cfg.model).train()
    ds = DATASETS.build(copy.deepcopy(cfg.train_dataloader.dataset))
    collate = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])
    batch = collate([ds[0], ds[1]])
    losses = model.loss(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    assert torch.isfinite(total)
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    model.eval()
    val = DATASETS.build(copy.deepcopy(cfg.val_dataloader.dataset))
    preds = model.predict(collate([val[0]]))
    assert isinstance(preds, list) and len(preds) == 1
