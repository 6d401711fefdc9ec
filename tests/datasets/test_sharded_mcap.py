"""ShardedDataset over a ``data_tools/shard.py mcap`` manifest: each MCAP log a shard, read lazily as an McapDataset
with the dataset's options, whose frame counts the manifest holds (taken with those options: camera tolerance
skips sweeps), so no file is opened to know its length; options that select differently, and a file whose length
is not the manifest's, are refused."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from torch.utils.data import DataLoader

from nsmae.datasets import McapDataset, ShardedDataset
from nsmae.errors import ConfigError, DataError
from nsmae.runner.data import ResumableDistributedSampler

T0 = 1_700_000_000 * 10 ** 9
#: one camera, images 5 ms after their sweep; a sweep without an image has the next one ~95 ms away: skipped
OPTS = dict(lidar=dict(topic="/lidar"), tolerance=0.02,
            cameras=dict(CAM_FRONT=dict(image_topic="/cam/image", info_topic="/cam/info")))
#: the logs: (path in the folder, sweeps, sweeps without an image); c.mcap, day1/run.mcap, day2/run.mcap in order
LOGS = [("day1/run.mcap", 6, {1}), ("day2/run.mcap", 4, set()), ("c.mcap", 7, {0, 4})]


def write_log(path: Path, sweeps: int, gaps: set, seed: int) -> Path:
    """A ROS 2 MCAP (our writer) of ``sweeps`` lidar sweeps at 10 Hz, a PNG camera image 5 ms after every sweep not
    in ``gaps``, one CameraInfo and static TF base_link -> LIDAR_TOP -> CAM_FRONT."""
    import cv2

    from nsmae.datasets.mcap import Ros2McapWriter

    rng = np.random.default_rng(seed)
    cam2lidar = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
    with Ros2McapWriter(path) as w:
        w.transforms(T0, [("base_link", "LIDAR_TOP", np.eye(4)), ("LIDAR_TOP", "CAM_FRONT", cam2lidar)], static=True)
        w.camera_info("/cam/info", T0, "CAM_FRONT", np.array([[8.0, 0, 4], [0, 8, 3], [0, 0, 1]]), 8, 6)
        for i in range(sweeps):
            t = T0 + i * 100_000_000
            pts = np.concatenate([rng.uniform(1, 10, (16, 3)), rng.uniform(0, 255, (16, 1))], 1)
            w.pointcloud("/lidar", t, "LIDAR_TOP", pts, ["x", "y", "z", "intensity"])
            if i not in gaps:
                png = cv2.imencode(".png", rng.integers(0, 255, (6, 8, 3), np.uint8))[1].tobytes()
                w.compressed_image("/cam/image", t + 5_000_000, "CAM_FRONT", png, "png")
    return path


@pytest.fixture(scope="module")
def manifest(tmp_path_factory, data_tool) -> Path:
    """3 logs (5 + 5 + 4 = 14 samples of 17 sweeps) sharded with ``shard.py mcap --config``; two share a stem."""
    root = tmp_path_factory.mktemp("mcap_shards")
    for seed, (rel, sweeps, gaps) in enumerate(LOGS):
        write_log(root / "logs" / rel, sweeps, gaps, seed)
    cfg = root / "topics.py"
    cfg.write_text(f"mcap_topics = {OPTS!r}\n")
    out = root / "logs" / "manifest.json"
    assert data_tool("shard").main(["mcap", str(root / "logs"), "--out", str(out), "--config", str(cfg)]) == 0
    return out


def _sampler(ds, rank, world, seed=3, epoch=0):
    s = ResumableDistributedSampler(ds, shuffle=True, seed=seed, num_replicas=world, rank=rank)
    s.set_epoch(epoch)
    return s


def _altered(manifest: Path, name: str, change) -> Path:
    man = json.loads(manifest.read_text())
    change(man)
    path = manifest.parent / name
    path.write_text(json.dumps(man))
    return path


def test_manifest_counts_the_samples_mcap_dataset_gives_with_the_options(manifest, data_tool):
    man = json.loads(manifest.read_text())
    assert [e["path"] for e in man["shards"]] == ["c.mcap", "day1/run.mcap", "day2/run.mcap"]
    assert [e["scene"] for e in man["shards"]] == ["c", "day1-run", "day2-run"]  # repeated stems: the folder path
    assert [e["lidar_messages"] for e in man["shards"]] == [7, 6, 4]
    assert [e["frames"] for e in man["shards"]] == [5, 5, 4] and man["frames"] == 14  # tolerance skipped 3 sweeps
    assert [e["skipped"] for e in man["shards"]] == [2, 1, 0]
    for e in man["shards"]:
        assert e["frames"] == len(McapDataset(manifest.parent / e["path"], **OPTS))
    assert man["mcap_options"] == json.loads(json.dumps(OPTS))
    assert man["selection"] == {"lidar_topic": "/lidar", "load_interval": 1, "tolerance": 0.02,
                                "time_source": "header", "bad_frames": "refuse", "cameras": [
                                    {"image_topic": "/cam/image", "info_topic": "/cam/info", "intrinsic": "K"}]}
    assert data_tool("shard").validate_manifest(manifest) == []


def test_two_ranks_by_two_workers_read_every_frame_once(manifest):
    ds = ShardedDataset(manifest)
    assert len(ds) == 14 and ds.counts.tolist() == [5, 5, 4] and not ds._open  # no file opened to know that
    every = [ds.get_data_info(i)["sample_token"] for i in range(len(ds))]
    assert len(set(every)) == 14 and every[5] == "day1-run_000000"
    seen = []
    for rank in (0, 1):
        loader = DataLoader(ds, batch_size=2, sampler=_sampler(ds, rank, 2), num_workers=2,
                            collate_fn=lambda b: [s["sample_token"] for s in b])
        seen += [t for batch in loader for t in batch]
    assert sorted(seen) == sorted(every) and len(seen) == 14


def test_open_shards_stay_bounded_and_workers_start_with_none(manifest):
    ds = ShardedDataset(manifest, max_open_shards=1)
    order = ds.epoch_order(0, 0)
    assert np.array_equal(np.sort(order), np.arange(14))
    for i in order:
        assert ds.get_data_info(int(i))["sample_idx"] == int(i)  # the global index, unique over the files
        assert len(ds._open) <= 1
    assert ds.shards_opened == 3  # shard by shard: each file opened once in the epoch
    assert isinstance(ds.shard(0), McapDataset)
    assert pickle.loads(pickle.dumps(ds))._open == {}


def test_options_that_select_differently_and_a_wrong_count_are_errors(manifest, data_tool):
    with pytest.raises(DataError, match=r"load_interval: manifest 1, these options 2.*Rewrite the manifest"):
        ShardedDataset(manifest, mcap={**OPTS, "load_interval": 2})
    with pytest.raises(DataError, match=r"manifest.json.*tolerance: manifest 0.02, these options 0.2"):
        ShardedDataset(manifest, mcap={**OPTS, "tolerance": 0.2})
    with pytest.raises(DataError, match=r"cameras: manifest \[.*\], these options '\(absent\)'"):
        ShardedDataset(manifest, mcap={"lidar": "/lidar"})
    # Options that shape a sample without changing the count are the user's to change.
    shaped = {**OPTS, "max_sweeps": 1, "lidar": dict(topic="/lidar", features=["x", "y", "z"]), "chunk_cache_mb": 8}
    ds = ShardedDataset(manifest, mcap=shaped)
    info = ds.get_data_info(1)
    assert len(ds) == 14 and info["points"].shape[1] == 3 and len(info["sweeps"]) == 1

    # A count the file does not have: refused when the shard is opened, and reported by validate.
    def wrong(man):
        man["shards"][1]["frames"] = 6
        man["frames"] = 15
    bad = _altered(manifest, "wrong_count.json", wrong)
    ds = ShardedDataset(bad)
    with pytest.raises(DataError, match=r"run.mcap holds 5 frames, the manifest .*wrong_count.json records 6"):
        ds.get_data_info(int(ds.offsets[1]))
    assert any("5 frames, the manifest records 6" in p for p in data_tool("shard").validate_manifest(bad))

    def older(man):
        del man["mcap_options"], man["selection"], man["selection_sha256"]
    with pytest.raises(DataError, match=r"without the dataset options .*--config"):
        ShardedDataset(_altered(manifest, "older.json", older))
    with pytest.raises(ConfigError, match=r"\['cameras', 'max_sweeps'\] are options of info-file shards"):
        ShardedDataset(manifest, cameras=["CAM_FRONT"], max_sweeps=1)
    with pytest.raises(ConfigError, match="test_mode=False"):
        ShardedDataset(manifest, test_mode=False)
    with pytest.raises(ConfigError, match=r"must not set \['files'\]"):
        ShardedDataset(manifest, mcap={**OPTS, "files": ["x.mcap"]})
    with pytest.raises(ConfigError, match=r"unknown McapDataset arguments \['tolerence'\]"):
        ShardedDataset(manifest, mcap={**OPTS, "tolerence": 0.1})


def test_built_from_a_config_with_the_geometry_handed_down(manifest):
    from nsmae import register_all_modules
    from nsmae.registry import DATASETS

    register_all_modules()
    geo = dict(point_cloud_range=[-6.0, -6.0, -2.0, 6.0, 6.0, 12.0], voxel_size=[0.5, 0.5, 0.5])
    pipeline = [dict(type="PointsRangeFilter")]
    ds = DATASETS.build(dict(type="ShardedDataset", manifest=str(manifest), pipeline=pipeline, mcap=OPTS),
                        context={"geometry": geo})
    ref = McapDataset(manifest.parent / "day2" / "run.mcap", pipeline=pipeline, geometry=geo, **OPTS)
    got = ds[10]  # shard 2 (day2/run.mcap), its frame 0
    np.testing.assert_array_equal(got["points"], ref[0]["points"])
    assert len(got["points"]) < len(ref.get_data_info(0)["points"])  # the range filter ran, with the geometry
    assert got["img"].shape == (1, 6, 8, 3) and got["sample_idx"] == 10 and got["scene_token"] == "day2-run"
    assert ds.metainfo["cameras"] == ["CAM_FRONT"] and ds.metainfo["point_features"] == ["x", "y", "z", "intensity"]


def test_shard_tool_reads_the_options_of_a_training_config(manifest, tmp_path, data_tool, capsys):
    tool = data_tool("shard")
    cfg = tmp_path / "train.py"
    cfg.write_text(f"mcap_topics = {OPTS!r}\ntrain_dataloader = dict(dataset=dict(type='ShardedDataset', "
                   f"manifest='m.json', mcap=dict(mcap_topics, load_interval=2)))\n")
    out = tmp_path / "m.json"
    assert tool.main(["mcap", str(manifest.parent), "--out", str(out), "--config", str(cfg), "--key",
                      "train_dataloader.dataset"]) == 0
    man = json.loads(out.read_text())
    assert man["selection"]["load_interval"] == 2 and [e["frames"] for e in man["shards"]] == [2, 3, 2]
    assert len(ShardedDataset(out)) == 7  # read with the options it records
    capsys.readouterr()
    assert tool.main(["mcap", str(manifest.parent), "--out", str(out), "--config", str(cfg), "--lidar-topic",
                      "/lidar"]) == 2
    assert "not both" in capsys.readouterr().err
    assert tool.main(["mcap", str(manifest.parent), "--out", str(out), "--config", str(cfg), "--key", "nope"]) == 2
    assert "has no 'nope'" in capsys.readouterr().err
