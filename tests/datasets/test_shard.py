"""data_tools/shard.py: info files into shards of whole scenes, a folder of MCAP logs into a manifest (with the
McapDataset options, in tests/datasets/test_sharded_mcap.py), and the manifest checked against its shards."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from nsmae.datasets import MultiModalDataset
from nsmae.datasets.infos import load_infos

REPO = Path(__file__).resolve().parents[2]
OUSTER = REPO.parent / "shared" / "data" / "ouster_os1_64_ros1_mcap" / "test.mcap"


def test_info_file_into_shards_of_whole_scenes_that_load_with_the_data_root(synthetic_root, tmp_path, capsys,
                                                                                 data_tool):
    tool = data_tool("shard")
    out = tmp_path / "shards"
    # 2 frames per scene: with 1 frame per shard each scene is still one shard (scenes are never split).
    # Both splits in one info file (two scenes), kept outside the data root: --data-root says where it is.
    train, val = load_infos(synthetic_root / "infos_train.json"), load_infos(synthetic_root / "infos_val.json")
    extra = {"metainfo": train["metainfo"], "data_list": train["data_list"] + val["data_list"]}
    for i, s in enumerate(extra["data_list"]):
        s["sample_idx"] = i
    src = tmp_path / "infos_all.json"
    src.write_text(json.dumps(extra))
    assert tool.main(["infos", str(src), "--out", str(out), "--frames-per-shard", "1", "--data-root",
                      str(synthetic_root)]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["kind"] == "infos" and man["frames"] == len(extra["data_list"])
    assert [e["scenes"] for e in man["shards"]] == [1] * len({s["scene_token"] for s in extra["data_list"]})
    root = (out / man["data_root"]).resolve()
    assert root == synthetic_root.resolve()
    whole = MultiModalDataset(synthetic_root, src, test_mode=True)
    assert len(man["shards"]) == 2
    tokens = []
    for e in man["shards"]:
        shard = out / e["path"]
        assert e["sha256"] == hashlib.sha256(shard.read_bytes()).hexdigest() and e["bytes"] == shard.stat().st_size
        ds = MultiModalDataset(root, shard, test_mode=True)
        tokens += [ds.get_data_info(i)["sample_token"] for i in range(len(ds))]
        assert e["time_span"][0] <= e["time_span"][1]
    assert tokens == [whole.get_data_info(i)["sample_token"] for i in range(len(whole))]  # every frame once, in order
    assert tool.main(["validate", str(out / "manifest.json")]) == 0
    capsys.readouterr()

    # A changed shard, a missing one and a wrong count are all reported, in one go.
    first, second = (out / e["path"] for e in man["shards"][:2])
    first.write_text(first.read_text().replace('"frame_idx"', '"frame_idx" ', 1))
    second.unlink()
    assert tool.main(["validate", str(out / "manifest.json")]) == 2
    err = capsys.readouterr().err
    assert "shards[0]" in err and "SHA-256" in err and f"shards[1] ({second.name}): {second} does not exist" in err


def test_mcap_folder_manifest_counts_the_samples_of_the_lidar_topic(tmp_path, capsys, data_tool):
    if not OUSTER.is_file():
        pytest.skip(f"{OUSTER} (the shared Ouster recording) is not here")
    logs = tmp_path / "logs"
    (logs / "day1").mkdir(parents=True)
    shutil.copy(OUSTER, logs / "day1" / "a.mcap")
    shutil.copy(OUSTER, logs / "b.mcap")
    tool = data_tool("shard")
    assert tool.main(["mcap", str(logs), "--out", str(logs / "manifest.json")]) == 0
    man = json.loads((logs / "manifest.json").read_text())
    assert [e["path"] for e in man["shards"]] == ["b.mcap", "day1/a.mcap"]
    from nsmae.datasets.mcap import McapIndex

    index = McapIndex(OUSTER, cache=None)
    counts = {t["topic"]: t["count"] for t in index.topic_summary()}
    e = man["shards"][0]
    # Without --config: a lidar-only McapDataset of the busiest cloud, which gives every message of it.
    assert e["lidar_topic"] == "/os1_cloud_node/points" and e["lidar_messages"] == counts["/os1_cloud_node/points"]
    assert e["frames"] == e["lidar_messages"] and e["skipped"] == 0 and man["frames"] == 2 * e["frames"]
    assert man["mcap_options"] == {"lidar": "/os1_cloud_node/points"}
    assert man["selection"] == {"lidar_topic": "/os1_cloud_node/points", "load_interval": 1}
    assert [s["scene"] for s in man["shards"]] == ["b", "a"]
    from nsmae.datasets import ShardedDataset

    ds = ShardedDataset(logs / "manifest.json")
    assert len(ds) == man["frames"] and ds.get_data_info(len(ds) - 1)["scene_token"] == "a"
    assert tool.main(["validate", str(logs / "manifest.json")]) == 0
    assert tool.main(["mcap", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.json")]) == 2
    assert "is not a folder of MCAP files" in capsys.readouterr().err
