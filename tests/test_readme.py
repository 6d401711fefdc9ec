"""The README's custom-encoder snippet, run as written: its two files, one training step of the model."""

import copy
import re
import sys
from pathlib import Path

import torch

from nsmae.apis import build_dataset, build_model
from nsmae.config import Config
from nsmae.registry import FUNCTIONS

REPO = Path(__file__).resolve().parents[1]


def _snippet_files() -> dict[str, str]:
    text = (REPO / "README.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "# my_encoders.py" in b)
    parts = re.split(r"^# (my_\w+\.py)\n", block, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts), 2)}


def test_readme_custom_encoder_snippet_runs(tmp_path, synthetic_root, monkeypatch):
    files = _snippet_files()
    assert set(files) == {"my_encoders.py", "my_config.py"}
    for name, body in files.items():
        (tmp_path / name).write_text(body)
    (tmp_path / "configs").symlink_to(REPO / "configs")  # "from the repository root"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    cfg = Config.fromfile(str(tmp_path / "my_config.py"))
    assert cfg.model.embedding.img_backbone == {"type": "MyEncoder", "channels": [32, 64]}
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(synthetic_root), f"{split}.num_workers": 0})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    assert type(model.embedding.img_backbone).__name__ == "MyEncoder"
    ds = build_dataset(cfg, "train")
    batch = FUNCTIONS.get("multimodal_collate")([ds[0], copy.deepcopy(ds[0])])
    losses = model.loss(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    total.backward()
    assert torch.isfinite(total)
    assert all(p.grad is not None for p in model.embedding.img_backbone.parameters())
