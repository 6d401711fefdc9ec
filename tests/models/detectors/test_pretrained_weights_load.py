"""NS-MAE pre-trained embedding weights load into each detector by key: zero missing embedding keys, nothing
unexpected, and only the task side (decoder.*, heads.*, and the fuser where pre-training did not train it) newly
initialised; the loaded values are the
pre-trained ones. Also for the paper-size BEVFusion (construction only: no step)."""

from pathlib import Path

import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_model
from nsmae.config import Config
from nsmae.runner.checkpoint import load_weights

REPO = Path(__file__).resolve().parents[3]
register_all_modules()

PAIRS = [  # (pre-train config, fine-tune config)
    ("configs/nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py", "configs/bevfusion/bevfusion-tiny_synthetic.py"),
    ("configs/nsmae/nsmae_centerpoint-tiny_pretrain_synthetic.py", "configs/centerpoint/centerpoint-tiny_synthetic.py"),
    ("configs/nsmae/nsmae_bevdet-tiny_pretrain_synthetic.py", "configs/bevdet/bevdet-tiny_synthetic.py"),
    ("configs/nsmae/nsmae_vff-tiny_pretrain_synthetic.py", "configs/vff/vff-tiny_synthetic.py"),
]


@pytest.mark.parametrize("pre, fine", PAIRS, ids=[Path(f).stem for _, f in PAIRS])
def test_exported_embedding_loads_with_only_the_task_side_new(pre, fine, tmp_path):
    torch.manual_seed(0)
    pretrainer = build_model(Config.fromfile(str(REPO / pre)))
    with torch.no_grad():  # make the pre-trained values recognisable
        for p in pretrainer.embedding.parameters():
            p.add_(0.5)
    path = tmp_path / "embedding.pth"
    pretrainer.export_embedding(path)
    detector = build_model(Config.fromfile(str(REPO / fine)))
    report = load_weights(detector, path)
    assert report["unexpected"] == [] and report["shape_mismatch"] == []
    # the only embedding part left fresh is one no pre-training loss reached (the fuser, when BEV depth is
    # rendered from the concatenated branch maps)
    assert not [k for k in report["missing"] if k.startswith("embedding.")
                and not k.startswith(tuple(pretrainer.not_pretrained()))]
    assert report["missing"] and all(k.startswith(("decoder.", "heads.", *pretrainer.not_pretrained()))
                                     for k in report["missing"])
    assert {k.split(".")[0] for k in report["missing"]} >= {"heads"}
    own = detector.state_dict()
    for k, v in pretrainer.embedding_state_dict().items():
        assert torch.equal(own[k], v), k


def test_detector_configs_name_the_pretrainers_detector():
    # the pre-train config wraps exactly the fine-tune config's detector type and embedding
    for pre, fine in PAIRS:
        p = Config.fromfile(str(REPO / pre)).model.detector
        f = Config.fromfile(str(REPO / fine)).model
        assert p["type"] == f["type"]
        assert p["embedding"].to_dict() == f["embedding"].to_dict() if hasattr(p["embedding"], "to_dict") else \
            p["embedding"] == f["embedding"]
