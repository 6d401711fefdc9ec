"""Boxes out to MCAP: the ground truth and test.py's predictions as foxglove.SceneUpdate (JSON) and ROS 2
visualization_msgs/MarkerArray beside the sensor topics, read back with the mcap readers and checked against the
info file's boxes, and against Foxglove's published SceneUpdate definition where the package is installed."""

import copy
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from nsmae.datasets.infos import load_infos
from nsmae.datasets.mcap import export_infos_to_mcap
from nsmae.errors import DataError
from nsmae.structures import CLASS_COLOURS


def _json_messages(path, topic):
    with open(path, "rb") as f:
        r = make_reader(f)
        out = []
        for schema, channel, msg in r.iter_messages(topics=[topic]):
            assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            out.append((msg.log_time, json.loads(msg.data)))
        return out


def test_gt_and_predictions_round_trip(synthetic_root, tmp_path):
    info = synthetic_root / "infos_train.json"
    d = load_infos(info)
    classes = list(d["metainfo"]["classes"])
    s0 = d["data_list"][0]
    gt0 = np.asarray(s0["annos"]["gt_boxes"], np.float64)
    # a prediction: the sample's GT boxes shifted by 0.5 m, with scores; one below the threshold
    pred = {"sample_token": s0["token"], "boxes_3d": (gt0 + [0.5, 0, 0, 0, 0, 0, 0]).tolist(),
            "scores_3d": [0.9] * (len(gt0) - 1) + [0.1],
            "labels_3d": [classes.index(n) for n in s0["annos"]["gt_names"]]}
    out = tmp_path / "scene.mcap"
    rep = export_infos_to_mcap(info, out, predictions=[pred])
    assert {"/gt/boxes/scene", "/gt/boxes/markers", "/pred/boxes/scene", "/pred/boxes/markers"} <= set(rep["topics"])

    gt_msgs = _json_messages(out, "/gt/boxes/scene")
    assert len(gt_msgs) == len(d["data_list"])
    ents = gt_msgs[0][1]["entities"]
    assert len(ents) == len(gt0)
    for e, box, name in zip(ents, gt0, s0["annos"]["gt_names"]):
        cube = e["cubes"][0]
        p, q, sz = cube["pose"]["position"], cube["pose"]["orientation"], cube["size"]
        assert [p["x"], p["y"], p["z"]] == pytest.approx(box[:3])
        assert [sz["x"], sz["y"], sz["z"]] == pytest.approx(box[3:6])
        yaw = 2 * math.atan2(q["z"], q["w"])  # a rotation about z only
        assert q["x"] == q["y"] == 0 and math.remainder(yaw - box[6], 2 * math.pi) == pytest.approx(0, abs=1e-9)
        assert e["frame_id"] == "LIDAR_TOP" and e["texts"][0]["text"] == name
        assert [cube["color"][k] * 255 for k in "rgb"] == pytest.approx(CLASS_COLOURS[name])
    (t_pred, pm), = _json_messages(out, "/pred/boxes/scene")
    assert t_pred == gt_msgs[0][0]  # at the sample's lidar stamp
    assert len(pm["entities"]) == len(gt0) - 1 and pm["entities"][0]["texts"][0]["text"].endswith(" 0.90")

    with open(out, "rb") as f:
        markers = [m for *_, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/gt/boxes/markers"])]
    first = markers[0].markers
    assert first[0].action == 3  # DELETEALL, then a cube and a text per box
    cubes = [m for m in first[1:] if m.type == 1]
    assert len(cubes) == len(gt0)
    assert cubes[0].pose.position.x == pytest.approx(gt0[0, 0]) and cubes[0].scale.z == pytest.approx(gt0[0, 5])

    fx = pytest.importorskip("foxglove_schemas_protobuf.SceneUpdate_pb2")
    from google.protobuf import json_format
    for _, msg in gt_msgs[:2] + [(t_pred, pm)]:
        probe = copy.deepcopy(msg)
        for e in probe["entities"]:  # protobuf's JSON form spells times as strings: compare the other fields
            e.pop("timestamp"), e.pop("lifetime")
        json_format.ParseDict(probe, fx.SceneUpdate())  # every field name exists in Foxglove's definition


def test_predictions_for_other_samples_are_refused(synthetic_root, tmp_path):
    with pytest.raises(DataError, match="not exported from"):
        export_infos_to_mcap(synthetic_root / "infos_train.json", tmp_path / "x.mcap",
                             predictions=[{"sample_token": "nope", "boxes_3d": [], "scores_3d": [], "labels_3d": []}])


def test_renders_as_image_topics(tiny_pretrain_cfg, tmp_path):
    import cv2
    import torch
    from mcap_ros2.decoder import DecoderFactory

    from nsmae.apis import build_model, render_to_mcap

    torch.manual_seed(0)
    model = build_model(tiny_pretrain_cfg).eval()
    r = render_to_mcap(model, tiny_pretrain_cfg, tmp_path / "renders.mcap", [0, 1], split="train")
    assert "/render/bev_depth/compressed" in r["topics"] and any(t.endswith("/color/compressed") for t in r["topics"])
    with open(r["path"], "rb") as f:
        msgs = [(c.topic, m) for _, c, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages()]
    colour = [m for t, m in msgs if t.endswith("/color/compressed")]
    img = cv2.imdecode(np.frombuffer(bytes(colour[0].data), np.uint8), cv2.IMREAD_COLOR)
    assert colour[0].format == "png" and img.shape == (16, 44, 3)  # the 16 x 44 perspective render grid
    bev = [m for t, m in msgs if t == "/render/bev_depth/compressed"]
    assert len(bev) == 2 and cv2.imdecode(np.frombuffer(bytes(bev[0].data), np.uint8), 1).shape[:2] == (64, 64)
