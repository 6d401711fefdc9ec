"""data_tools/depth_vs_mask_ratio.py (Fig. 5): one command, a PNG and the numbers, reproducible per seed."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_model
from nsmae.runner.checkpoint import atomic_torch_save

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny_pretrain_synthetic.py"


def _tool():
    spec = importlib.util.spec_from_file_location("depth_vs_mask_ratio", REPO / "data_tools" / "depth_vs_mask_ratio.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_depth_vs_mask_ratio_writes_plot_and_numbers(tmp_path, synthetic_root, tiny_pretrain_cfg):
    register_all_modules()
    torch.manual_seed(0)
    model = build_model(tiny_pretrain_cfg)
    ckpt = tmp_path / "model.pth"
    atomic_torch_save({"state_dict": model.state_dict()}, ckpt)
    opts = [f"val_dataloader.dataset.data_root={synthetic_root}", "val_dataloader.num_workers=0"]
    tool = _tool()
    out, js = tmp_path / "fig5.png", tmp_path / "fig5.json"
    assert tool.main([str(CONFIG), str(ckpt), "--ratios", "0", "0.5", "--out", str(out), "--json", str(js),
                      "--cfg-options", *opts]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    rows = json.loads(js.read_text())["model"]
    assert [r["ratio"] for r in rows] == [0.0, 0.5]
    assert all(r["per/AbsRel"] > 0 and 0 <= r["per/delta1"] <= 1 for r in rows)
    again = tool.depth_vs_mask_ratio(str(CONFIG), str(ckpt), [0.5], opts)  # seeded masks: the same numbers
    assert again[0]["per/AbsRel"] == pytest.approx(rows[1]["per/AbsRel"], rel=1e-9)
    assert tool.main([str(CONFIG), str(ckpt), "--ratios", "1.0", "--out", str(out), "--cfg-options", *opts]) == 2
