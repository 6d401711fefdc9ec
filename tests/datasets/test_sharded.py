"""ShardedDataset: frames of many shards, split across ranks and workers with none read twice, ordered by
(seed, epoch) shard by shard, resumable mid-epoch, with a bounded number of parsed shards per process."""

import json

import numpy as np
import pytest
from torch.utils.data import DataLoader

from nsmae.datasets import ShardedDataset
from nsmae.errors import DataError
from nsmae.runner.data import ResumableDistributedSampler


def _tokens(batch):
    return [s["sample_token"] for s in batch]


@pytest.fixture(scope="module")
def manifest(tmp_path_factory, scene_copy_shards):
    # 12 scenes of 2 frames, 2 frames a shard: 12 shards, 24 frames.
    return scene_copy_shards(tmp_path_factory.mktemp("sharded"), scenes=12, frames_per_shard=2)


def _sampler(ds, rank, world, seed=3, epoch=0):
    s = ResumableDistributedSampler(ds, shuffle=True, seed=seed, num_replicas=world, rank=rank)
    s.set_epoch(epoch)
    return s


def test_two_ranks_by_two_workers_read_every_frame_once(manifest):
    ds = ShardedDataset(manifest, test_mode=True)
    assert len(ds) == 24 and len(ds.counts) == 12
    every = [ds.get_data_info(i)["sample_token"] for i in range(len(ds))]
    seen = []
    for rank in (0, 1):
        loader = DataLoader(ds, batch_size=2, sampler=_sampler(ds, rank, 2), num_workers=2, collate_fn=_tokens)
        seen += [t for batch in loader for t in batch]
    assert sorted(seen) == sorted(every) and len(set(seen)) == 24


def test_epoch_order_is_shard_by_shard_and_reproducible(manifest):
    ds = ShardedDataset(manifest, test_mode=True)
    a, b, c = ds.epoch_order(3, 0), ds.epoch_order(3, 0), ds.epoch_order(3, 1)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(np.sort(a), np.arange(24))
    shard_of = np.searchsorted(ds.offsets, a, side="right") - 1
    assert (np.diff(shard_of) != 0).sum() == 11  # each shard's frames together: 12 runs
    assert not np.array_equal(shard_of[::2], np.arange(12))  # the shards themselves are shuffled


def test_resuming_mid_epoch_neither_repeats_nor_skips(manifest):
    ds = ShardedDataset(manifest, test_mode=True)
    full = list(_sampler(ds, 1, 2, epoch=5))
    killed = list(_sampler(ds, 1, 2, epoch=5))[:7]  # 7 samples trained when the run was killed
    resumed = _sampler(ds, 1, 2, epoch=5)  # a new process: the same (seed, epoch), started at the position
    resumed.set_start(len(killed))
    assert killed + list(resumed) == full


def test_open_shards_stay_bounded_and_each_is_parsed_once_per_epoch(manifest):
    ds = ShardedDataset(manifest, test_mode=True, max_open_shards=2)
    for i in ds.epoch_order(0, 0):
        ds.get_data_info(int(i))
        assert len(ds._open) <= 2
    assert ds.shards_opened == 12


def test_manifest_that_disagrees_with_a_shard_is_an_error(manifest, tmp_path):
    man = json.loads(manifest.read_text())
    man["shards"][3]["frames"] = 5
    bad = manifest.parent / "bad_manifest.json"
    bad.write_text(json.dumps(man))
    ds = ShardedDataset(bad, test_mode=True)
    with pytest.raises(DataError, match=r"holds 2 frames, the manifest .*bad_manifest.json records 5"):
        ds.get_data_info(int(ds.offsets[3]))
    with pytest.raises(DataError, match="does not exist"):
        ShardedDataset(tmp_path / "none.json")


def test_built_from_a_config_with_the_geometry_handed_down(manifest, synthetic_root):
    from nsmae import register_all_modules
    from nsmae.datasets import MultiModalDataset
    from nsmae.registry import DATASETS

    register_all_modules()
    geo = dict(point_cloud_range=[-20.0, -20.0, -2.0, 20.0, 20.0, 2.0], voxel_size=[0.5, 0.5, 0.5])
    pipeline = [dict(type="LoadPoints", use_dims=4), dict(type="PointsRangeFilter")]
    ds = DATASETS.build(dict(type="ShardedDataset", manifest=str(manifest), pipeline=pipeline, test_mode=True),
                        context={"geometry": geo})
    ref = MultiModalDataset(synthetic_root, "infos_train.json", pipeline=pipeline, test_mode=True, geometry=geo)
    np.testing.assert_array_equal(ds[0]["points"], ref[0]["points"])  # copies of scene 0: the same clouds
