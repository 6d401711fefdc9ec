"""Fixtures shared across test folders."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_configure(config):
    # One intra-op thread: the tests' tensors are small, and two OpenMP threads on a busy
    # 2-core machine were measured 10-100x slower than one (spin-waiting on a taken core).
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def data_tool():
    """``data_tool(name)``: the module of ``data_tools/<name>.py`` (scripts, not a package)."""
    import importlib.util

    def _load(name: str):
        spec = importlib.util.spec_from_file_location(name, REPO / "data_tools" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return _load


@pytest.fixture(scope="session")
def scene_copy_shards(synthetic_root, data_tool):
    """``scene_copy_shards(out, scenes, frames_per_shard) -> manifest``: an info file of ``scenes`` copies of the
    synthetic fixture's train scene (new tokens ``<token>_c<copy>``, the same sensor files) written to
    ``out/infos_all.json`` and sharded there with data_tools/shard.py."""
    import copy
    import json

    from nsmae.datasets.infos import load_infos

    def _make(out: Path, scenes: int, frames_per_shard: int) -> Path:
        src = load_infos(synthetic_root / "infos_train.json")
        data = []
        for c in range(scenes):
            for s in src["data_list"]:
                s = copy.deepcopy(s)
                s["sample_idx"], s["token"], s["scene_token"] = len(data), f"{s['token']}_c{c}", f"scene_c{c}"
                data.append(s)
        out.mkdir(parents=True, exist_ok=True)
        info = out / "infos_all.json"
        info.write_text(json.dumps({"metainfo": src["metainfo"], "data_list": data}))
        data_tool("shard").shard_infos(info, out / "shards", frames_per_shard, data_root=synthetic_root,
                                       progress=False)
        return out / "shards" / "manifest.json"

    return _make


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """A tiny generated dataset (2 scenes x 2 keyframes, 2 cameras, no sweeps): train = scene 0, val = scene 1."""
    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset

    root = tmp_path_factory.mktemp("synthetic")
    generate_dataset(root, SyntheticConfig(scenes=2, frames_per_scene=2, cameras=2, seed=0, val_scenes=1, sweeps=0),
                     workers=1, progress=False)
    return root


@pytest.fixture
def tiny_pretrain_cfg(synthetic_root):
    """The tiny NS-MAE pre-train config pointed at the session's tiny dataset (single-process loading)."""
    from nsmae.config import Config

    cfg = Config.fromfile(str(REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny_pretrain_synthetic.py"))
    cfg.merge_from_dict({
        "train_dataloader.dataset.data_root": str(synthetic_root),
        "val_dataloader.dataset.data_root": str(synthetic_root),
        "train_dataloader.num_workers": 0,
        "val_dataloader.num_workers": 0,
    })
    return cfg
