"""The README's "Pre-train on your own recording" on the real Ouster ROS 1 file: inspect_mcap.py writes a config
that is right for the file, train.py pre-trains with it, the export carries what it read, and a model that reads
the points differently is refused by name."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae.apis import build_model, compare_inputs, input_metadata
from nsmae.config import Config
from nsmae.runner.checkpoint import load_weights

REPO = Path(__file__).resolve().parents[3]
LOG = REPO.parent / "shared" / "data" / "ouster_os1_64_ros1_mcap" / "test.mcap"
pytestmark = pytest.mark.skipif(not LOG.is_file(), reason=f"shared data {LOG} is not available")


def _run(*args):
    r = subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_inspect_train_export_on_the_ouster_recording(tmp_path):
    cfg_path = tmp_path / "my_log.py"
    report = json.loads(_run(REPO / "data_tools" / "inspect_mcap.py", LOG, "--json", "--config-out", cfg_path).stdout)
    lidar = report["suggested_config"]["lidar"]
    # the sensor body frame from the TF tree (os1_lidar is os1_sensor turned 180 degrees about z), the measured
    # intensity scale (raw 9-845), and only the four features the model reads (no ring)
    assert lidar["frame"] == "os1_sensor" and lidar["features"] == ["x", "y", "z", "intensity"]
    assert lidar["intensity_range"] == [0.0, 850.0] and lidar["normalize_intensity"] is True
    cfg = Config.fromfile(str(cfg_path))
    geo = cfg.geometry
    assert geo["voxel_size"] == [0.1, 0.1, 0.2] and geo["point_cloud_range"][3] == pytest.approx(10.4)

    work = tmp_path / "work"
    _run(REPO / "train.py", cfg_path, "--work-dir", work, "--cfg-options", "train_cfg.max_iters=2",
         "train_dataloader.num_workers=0", "val_dataloader.num_workers=0")
    # the points really came out in os1_sensor: x flipped relative to the driver's os1_lidar frame
    from nsmae.apis import build_dataset
    cfg.merge_from_dict({"train_dataloader.num_workers": 0})
    pts = build_dataset(cfg, "val")[0]["points"]
    assert pts.shape[1] == 4 and 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    assert np.mean(pts[:, 0]) < 0  # mean x is -0.133 in os1_sensor (+0.133 in os1_lidar)

    out = tmp_path / "embedding.pth"
    _run(REPO / "data_tools" / "export_embedding.py", work / "latest.pth", out)
    meta = torch.load(out, weights_only=True)["meta"]
    inputs = meta["inputs"]
    assert inputs["lidar"]["frame"] == "os1_sensor" and inputs["lidar"]["intensity"] == [0.0, 1.0]
    assert inputs["geometry"] == {k: list(geo[k]) for k in ("point_cloud_range", "voxel_size")}
    # it loads into the detector it was pre-trained for ...
    detector = build_model(Config({**cfg.to_dict(), "model": cfg.model.detector}))
    report = load_weights(detector, out)
    assert not report["unexpected"] and not [k for k in report["missing"] if k.startswith("embedding.")]
    assert compare_inputs(inputs, input_metadata(cfg)) == []
    # ... and a config that reads the points in the driver's frame, unnormalised, is named as different
    other = Config.fromfile(str(cfg_path))
    other.merge_from_dict({"train_dataloader.dataset.lidar.frame": "os1_lidar",
                           "train_dataloader.dataset.lidar.normalize_intensity": False})
    diffs = compare_inputs(inputs, input_metadata(other))
    assert "lidar.frame: 'os1_sensor' vs 'os1_lidar'" in diffs
    assert any(d.startswith("lidar.intensity[1]: 1.0 vs 850.0") for d in diffs), diffs


def test_predictions_on_a_log_go_out_in_its_frame_and_stamps(tmp_path):
    """test.py --out-mcap on an MCAP log: the predicted boxes in the log's lidar frame, at its sweeps' stamps."""
    from mcap.reader import make_reader

    from nsmae.runner import Runner
    from nsmae.runner.checkpoint import atomic_torch_save

    cfg_path = tmp_path / "my_log.py"
    _run(REPO / "data_tools" / "inspect_mcap.py", LOG, "--config-out", cfg_path)
    pre = Config.fromfile(str(cfg_path))
    cfg = Config({**pre.to_dict(), "model": pre.model.detector, "val_evaluator": None, "test_evaluator": None,
                  "work_dir": str(tmp_path / "w")})
    cfg.merge_from_dict({"test_dataloader.num_workers": 0, "model.heads.object.test_cfg.score_threshold": 0.0,
                         "model.heads.object.test_cfg.pre_max_size": 20})
    torch.manual_seed(0)
    ckpt = tmp_path / "det.pth"
    atomic_torch_save({"state_dict": build_model(cfg).state_dict()}, ckpt)
    out = tmp_path / "preds.mcap"
    Runner(cfg).test(ckpt, out_mcap=out, show_score_thr=0.0)
    with open(out, "rb") as f:
        msgs = [(c.topic, m) for _, c, m in make_reader(f).iter_messages(topics=["/pred/boxes/scene"])]
    assert len(msgs) == 2  # one per sweep of the log
    with open(LOG, "rb") as f:  # the clouds' header stamps, read independently
        from mcap_ros1.decoder import DecoderFactory

        stamps = sorted(m.header.stamp.to_nsec() for *_, m in make_reader(f, decoder_factories=[DecoderFactory()])
                        .iter_decoded_messages(topics=["/os1_cloud_node/points"]))
    assert sorted(m.log_time for _, m in msgs) == stamps
    ents = json.loads(msgs[0][1].data)["entities"]
    assert ents and {e["frame_id"] for e in ents} == {"os1_sensor"}
