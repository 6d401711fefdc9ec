"""The runner hands one class list and one geometry to every part, and refuses parts whose class lists differ."""

from pathlib import Path

import pytest

from nsmae.config import Config
from nsmae.errors import ConfigError
from nsmae.runner import Runner

REPO = Path(__file__).resolve().parents[2]
PILLAR = REPO / "configs" / "centerpoint" / "centerpoint-pillar-tiny_synthetic.py"


def _cfg(synthetic_root, tmp_path, **options) -> Config:
    cfg = Config.fromfile(str(PILLAR))
    cfg.work_dir = str(tmp_path / "work")
    cfg.merge_from_dict({f"{s}.dataset.data_root": str(synthetic_root) for s in ("train_dataloader", "val_dataloader")})
    cfg.merge_from_dict({"train_dataloader.num_workers": 0, "val_dataloader.num_workers": 0, **options})
    return cfg


def test_model_dataset_and_metric_get_the_config_class_list_and_geometry(synthetic_root, tmp_path):
    runner = Runner(_cfg(synthetic_root, tmp_path))
    runner._train_setup()  # builds the model, loaders and metrics as train() does
    classes = tuple(runner.cfg.class_names)
    assert runner.model.classes == classes == runner.model.heads["object"].classes
    assert runner.train_loader.dataset.classes == classes == runner.val_loader.dataset.classes
    assert [m.classes for m in runner.evaluators if hasattr(m, "classes")] == [classes]
    assert runner.model.geometry == runner.train_loader.dataset.geometry
    assert runner.model.geometry.voxel_size == (0.5, 0.5, 8.0)


def test_a_dataset_with_another_class_order_is_refused(synthetic_root, tmp_path):
    cfg = _cfg(synthetic_root, tmp_path)
    swapped = list(cfg.class_names)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    cfg.merge_from_dict({"train_dataloader.dataset.classes": swapped}, allow_new_keys=True)
    with pytest.raises(ConfigError, match=r"the class lists differ: model has \['car', 'truck'.*the dataset has "
                                          r"\['truck', 'car'"):
        Runner(cfg)._train_setup()
