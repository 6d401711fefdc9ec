"""Exports carry what their weights read, and a fine-tune that gives other inputs is refused by name."""

import copy
from pathlib import Path

import pytest
import torch

from nsmae.apis import compare_inputs, input_metadata
from nsmae.config import Config
from nsmae.errors import CheckpointError
from nsmae.runner import Runner
from nsmae.runner.checkpoint import atomic_torch_save

REPO = Path(__file__).resolve().parents[2]
PAIRS = [  # (pre-train config, the fine-tune config its export loads into)
    ("nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py", "bevfusion/bevfusion-tiny_nsmae_synthetic.py"),
    ("nsmae/nsmae_centerpoint-tiny_pretrain_synthetic.py", "centerpoint/centerpoint-tiny_nsmae_synthetic.py"),
    ("nsmae/nsmae_bevdet-tiny_pretrain_synthetic.py", "bevdet/bevdet-tiny_synthetic.py"),
    ("nsmae/nsmae_vff-tiny_pretrain_synthetic.py", "vff/vff-tiny_synthetic.py"),
    ("nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py",
     "bevfusion/bevfusion-swint_nsmae_9sweeps-256x704_20e_nuscenes.py"),
    ("nsmae/nsmae_vff-second_pretrain_kitti.py", "vff/vff-second_nsmae_kitti.py"),
]


def _meta(rel: str) -> dict:
    return input_metadata(Config.fromfile(str(REPO / "configs" / rel)))


@pytest.mark.parametrize("pre, fine", PAIRS, ids=[Path(f).stem for _, f in PAIRS])
def test_shipped_pretrainings_and_their_finetunes_read_the_same_inputs(pre, fine):
    a, b = _meta(pre), _meta(fine)
    assert compare_inputs(a, b) == [], (a, b)
    assert a["modalities"] and "geometry" in a


def test_every_difference_is_named():
    a = _meta("nsmae/nsmae_bevfusion-tiny_pretrain_synthetic.py")
    a["lidar"]["intensity"] = [0.0, 1.0]  # what the runner reads from the built dataset's metainfo
    assert a["lidar"]["use_dims"] == [0, 1, 2, 3] and a["images"]["size"] == [64, 176]
    assert a["geometry"]["voxel_size"] == [0.25, 0.25, 0.2]
    b = copy.deepcopy(a)
    b["geometry"]["voxel_size"][0] = 0.2
    b["lidar"]["intensity"] = [0.0, 255.0]
    b["images"]["mean"] = [123.675, 116.28, 103.53]
    diffs = compare_inputs(a, b)
    assert any(d.startswith("geometry.voxel_size[0]: 0.25 vs 0.2") for d in diffs)
    assert "lidar.intensity[1]: 1.0 vs 255.0" in diffs
    assert any(d.startswith("images.mean[0]: 0.485 vs 123.675") for d in diffs)
    # a lidar-only fine-tune of a camera + lidar export: the camera weights go unused, not a difference
    lidar_only = {k: v for k, v in a.items() if k != "images"} | {"modalities": ["lidar"]}
    assert compare_inputs(a, lidar_only) == []
    assert compare_inputs(a, {"modalities": ["radar"]}) == ["modalities: ['camera', 'lidar'] vs ['radar']"]


def test_runner_refuses_an_export_trained_on_other_inputs(tmp_path, write_toy_config, toy_plugin):
    geometry = dict(point_cloud_range=[-32.0, -32.0, -3.0, 32.0, 32.0, 5.0], voxel_size=[0.25, 0.25, 0.2])
    path = write_toy_config("toy.py", geometry=geometry)
    sd = toy_plugin.ToyMLP(in_dim=8, hidden=32, depth=2, dropout=0.0).state_dict()
    export = tmp_path / "embedding.pth"
    trained = {"modalities": [], "geometry": dict(geometry, voxel_size=[0.5, 0.5, 0.2])}
    atomic_torch_save({"state_dict": sd, "meta": {"inputs": trained}}, export)
    cfg = Config.fromfile(str(path))
    cfg.work_dir, cfg.load_from = str(tmp_path / "w"), str(export)
    with pytest.raises(CheckpointError, match=r"geometry.voxel_size\[0\]: 0.5 vs 0.25.*check_inputs=False"):
        Runner(cfg).train()
    cfg.load_cfg = dict(check_inputs=False)  # the knowing user
    Runner(cfg).train()
    # the runner writes the inputs into every checkpoint, and the export tool passes them on
    cfg = Config.fromfile(str(path))
    cfg.work_dir = str(tmp_path / "w2")
    Runner(cfg).train()
    ckpt = torch.load(tmp_path / "w2" / "latest.pth", map_location="cpu", weights_only=True)
    assert ckpt["meta"]["inputs"] == {"modalities": [], "geometry": geometry}
