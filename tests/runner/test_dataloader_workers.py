"""build_dataloader: an epoch too short to prefetch behind loads in the main process instead of starting workers
every epoch (the runner re-creates workers per epoch to seed them per epoch)."""

import torch
from torch.utils.data import Dataset

from nsmae.registry import DATASETS
from nsmae.runner.data import build_dataloader


@DATASETS.register_module(name="_CountingDataset", force=True)
class _CountingDataset(Dataset):
    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return {"x": torch.tensor([float(i)])}


def _loader(n: int, batch_size: int, workers: int, **kw):
    cfg = dict(dataset=dict(type="_CountingDataset", n=n), batch_size=batch_size, num_workers=workers, **kw)
    return build_dataloader(cfg, train=True, seed=0, path="train_dataloader")


def test_one_batch_per_epoch_loads_in_the_main_process():
    loader = _loader(2, 2, 2)
    assert loader.num_workers == 0
    assert sorted(float(v) for b in loader for v in b["x"].flatten()) == [0.0, 1.0]


def test_longer_epochs_and_persistent_workers_keep_their_workers():
    assert _loader(8, 2, 2).num_workers == 2  # 4 batches > 2 workers
    assert _loader(4, 2, 2).num_workers == 0  # 2 batches, 2 workers: nothing to prefetch behind
    assert _loader(2, 2, 2, persistent_workers=True).num_workers == 2
    val = build_dataloader(dict(dataset=dict(type="_CountingDataset", n=2), batch_size=2, num_workers=2),
                           train=False, seed=0, path="val_dataloader")
    assert val.num_workers == 2  # validation starts its workers once per evaluation anyway
