"""MultiModalDataset on a small dataset written in the info format: raw samples, subsets, GT, a full batch."""

from __future__ import annotations

import json
import math
import os

import cv2
import numpy as np
import pytest
import torch

from nsmae.datasets import MultiModalDataset, class_balanced_indices, label_subset, multimodal_collate
from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.nuscenes import NuScenesMetric, evaluate_nuscenes
from nsmae.registry import DATASETS, FUNCTIONS
from nsmae.structures import CLASSES, MAP_LAYERS, lidar_boxes_to_nusc

K = [[60.0, 0.0, 63.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]]
H, W = 64, 128


def _rz(yaw, t=(0.0, 0.0, 0.0)):
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, -s, 0.0, t[0]], [s, c, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]], [0.0, 0.0, 0.0, 1.0]]


def _cam2lidar(yaw):
    """A camera at (0.3, 0, 0.2) looking along the lidar direction ``yaw`` (optical axis level)."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam axes in lidar coords
    m = np.eye(4)
    m[:3, :3] = np.array(_rz(yaw))[:3, :3] @ base
    m[:3, 3] = [0.3, 0.0, 0.2]
    return m.tolist()


def make_dataset(root, n=4, split="train", with_annos=True, with_map=True, sweeps=1):
    """Write a small dataset (points, sweeps, two cameras, maps, boxes) in the info format; return the info path."""
    rng = np.random.default_rng(0)
    cams = {"CAM_FRONT": 0.0, "CAM_LEFT": math.pi / 2}
    data = []
    for i in range(n):
        tok = f"s0_f{i:02d}"
        pts = np.concatenate([rng.uniform([-20, -20, -1.8], [20, 20, 1.0], (500, 3)), rng.uniform(0, 1, (500, 2))],
                             1).astype(np.float32)
        (root / "samples/LIDAR_TOP").mkdir(parents=True, exist_ok=True)
        pts.tofile(root / f"samples/LIDAR_TOP/{tok}.bin")
        sw = []
        for j in range(sweeps):
            (root / "sweeps/LIDAR_TOP").mkdir(parents=True, exist_ok=True)
            pts[:100].tofile(root / f"sweeps/LIDAR_TOP/{tok}_{j}.bin")
            sw.append({"path": f"sweeps/LIDAR_TOP/{tok}_{j}.bin", "timestamp": 0.5 * i - 0.05 * (j + 1),
                       "sensor2lidar": _rz(0.0, (1.0 * (j + 1), 0.0, 0.0))})
        cam_entries = {}
        for name, yaw in cams.items():
            (root / f"samples/{name}").mkdir(parents=True, exist_ok=True)
            img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            cv2.imwrite(str(root / f"samples/{name}/{tok}.png"), img)
            cam_entries[name] = {"path": f"samples/{name}/{tok}.png", "width": W, "height": H, "cam_intrinsic": K,
                                 "cam2lidar": _cam2lidar(yaw), "cam2ego": _cam2lidar(yaw), "timestamp": 0.5 * i}
        s = {"sample_idx": 100 + i, "token": tok, "scene_token": "s0", "frame_idx": i, "timestamp": 0.5 * i,
             "ego2global": _rz(0.2 * i, (50.0 + i, 20.0, 0.0)),
             "lidar": {"path": f"samples/LIDAR_TOP/{tok}.bin", "num_features": 5, "lidar2ego": _rz(0.0, (1.0, 0, 1.8))},
             "sweeps": sw, "cameras": cam_entries}
        if with_annos:
            s["annos"] = {
                "gt_boxes": [[8.0, 1.0, -0.9, 4.2, 1.9, 1.6, 0.3], [12.0, -3.0, -0.8, 0.7, 0.6, 1.8, 3.1],
                             [5.0, 4.0, -1.2, 0.5, 0.5, 0.9, -3.1415]],
                "gt_velocity": [[2.0, 0.5], [None, None], [0.0, 0.0]],
                "gt_names": ["car", "pedestrian", "traffic_cone"],
                "gt_attrs": ["vehicle.moving", "pedestrian.standing", ""],
                "num_lidar_pts": [30, 4, 2], "instance_ids": ["o1", "o2", "o3"]}
        if with_map:
            (root / "maps").mkdir(exist_ok=True)
            masks = np.zeros((6, 40, 40), np.uint8)
            masks[0, :, 20:] = 1  # drivable area where x >= 0
            masks[5, 10, :] = 1  # a divider along y = -10 + 10.5 * 0.5
            np.savez_compressed(root / f"maps/{tok}.npz", masks=masks)
            s["map"] = {"path": f"maps/{tok}.npz", "range": [-10.0, -10.0, 10.0, 10.0], "resolution": 0.5}
        data.append(s)
    infos = {"metainfo": {"version": "1.0", "dataset": "unit", "classes": list(CLASSES),
                          "map_layers": list(MAP_LAYERS), "point_features": ["x", "y", "z", "intensity", "ring"],
                          "intensity_range": [0.0, 1.0], "cameras": list(cams), "split": split},
             "data_list": data}
    path = root / f"infos_{split}.json"
    path.write_text(json.dumps(infos))
    return path


@pytest.fixture()
def root(tmp_path):
    make_dataset(tmp_path)
    return tmp_path


def test_raw_sample(root):
    ds = MultiModalDataset(root, "infos_train.json")
    assert len(ds) == 4 and DATASETS.get("MultiModalDataset") is MultiModalDataset
    r = ds.get_data_info(1)
    assert r["sample_idx"] == 101 and r["sample_token"] == "s0_f01" and r["cam_names"] == ["CAM_FRONT", "CAM_LEFT"]
    assert r["lidar_path"] == str((root / "samples/LIDAR_TOP/s0_f01.bin").resolve())
    # lidar2img = K4 @ inv(cam2lidar), checked in float64 against a point: a point 10 m ahead of CAM_FRONT
    p = np.array([10.3, 0.0, 0.2, 1.0])
    uvw = np.asarray(r["lidar2img"][0], np.float64) @ p
    np.testing.assert_allclose(uvw[:2] / uvw[2], [63.5, 31.5], atol=1e-4)
    np.testing.assert_allclose(uvw[2], 10.0, atol=1e-5)
    for key, shape in (("cam_intrinsic", (2, 4, 4)), ("cam2lidar", (2, 4, 4)), ("lidar2cam", (2, 4, 4)),
                       ("img_aug_matrix", (2, 4, 4)), ("lidar_aug_matrix", (4, 4))):
        assert r[key].shape == shape and r[key].dtype == np.float32, key
    np.testing.assert_allclose(r["lidar2cam"][1] @ r["cam2lidar"][1], np.eye(4), atol=1e-6)
    assert r["ego2global"].dtype == np.float64 and r["ego_translation"].tolist() == [51.0, 20.0, 0.0]
    b = r["gt_bboxes_3d"]
    assert b.shape == (3, 9) and b.dtype == np.float32
    assert r["gt_labels_3d"].tolist() == [0, 8, 9] and r["gt_labels_3d"].dtype == np.int64
    np.testing.assert_allclose(b[1, 7:], [0.0, 0.0])  # unknown velocity -> 0 in the training target
    assert -math.pi <= b[2, 6] < math.pi
    assert r["gt_names"].tolist() == ["car", "pedestrian", "traffic_cone"]
    assert r["sweeps"][0]["timestamp"] == pytest.approx(0.45) and r["sweeps"][0]["sensor2lidar"].dtype == np.float64
    assert r["map_resolution"] == 0.5


def test_classes_cameras_sweeps_and_interval(root):
    ds = MultiModalDataset(root, str(root / "infos_train.json"), classes=["pedestrian", "car"], cameras=["CAM_LEFT"],
                           max_sweeps=0, load_interval=2)
    assert len(ds) == 2
    r = ds.get_data_info(1)
    assert r["sample_token"] == "s0_f02" and r["cam_names"] == ["CAM_LEFT"] and r["sweeps"] == []
    assert r["gt_names"].tolist() == ["car", "pedestrian"] and r["gt_labels_3d"].tolist() == [1, 0]
    with pytest.raises(ConfigError, match=r"cameras \['CAM_BACK'\] are not in"):
        MultiModalDataset(root, "infos_train.json", cameras=["CAM_BACK"])


def test_label_subsets_are_deterministic_and_nested(tmp_path):
    for n in (1, 37, 1000):
        small, mid, big = (label_subset(n, r, seed=3) for r in (0.01, 0.05, 0.1))
        assert len(small) == max(1, round(0.01 * n)) and len(big) == max(1, round(0.1 * n))
        assert set(small) <= set(mid) <= set(big)
        assert np.array_equal(small, label_subset(n, 0.01, seed=3))
    assert not np.array_equal(label_subset(1000, 0.1, 0), label_subset(1000, 0.1, 1))
    make_dataset(tmp_path, n=10)
    ds = MultiModalDataset(tmp_path, "infos_train.json", label_ratio=0.2, label_seed=5)
    assert len(ds) == 2
    assert [ds.get_data_info(i)["sample_idx"] - 100 for i in range(2)] == label_subset(10, 0.2, 5).tolist()
    with pytest.raises(ConfigError, match=r"label_ratio must be in \(0, 1\]"):
        MultiModalDataset(tmp_path, "infos_train.json", label_ratio=0.0)
    make_dataset(tmp_path, n=3, split="val")
    with pytest.raises(ConfigError, match="label_ratio selects a labelled subset of a train split"):
        MultiModalDataset(tmp_path, "infos_val.json", label_ratio=0.5)


def test_class_balanced_sampling_is_cbgs(tmp_path):
    # Hand-worked: class 0 in samples 0-3, class 1 only in sample 3 -> D = 5 listings, K = 2: each class draws
    # int(5 / 2) = 2 samples from its own list, so the rare class's sample appears at least twice.
    idx = class_balanced_indices([[0], [0, 0], [0], [0, 1]], num_classes=2, seed=0)
    assert len(idx) == 4 and set(idx[:2]) <= {0, 1, 2, 3} and idx[2:].tolist() == [3, 3]
    assert (idx == 3).sum() >= 2
    # a class no sample contains draws nothing; K = 3 -> int(5 / 3) = 1 per class with samples
    assert class_balanced_indices([[0], [0], [0], [0, 1]], num_classes=3, seed=0).tolist()[-1] == 3
    assert len(class_balanced_indices([[0], [0], [0], [0, 1]], num_classes=3, seed=0)) == 2
    assert np.array_equal(class_balanced_indices([[0], [0, 1]] * 5, 2, seed=4),
                          class_balanced_indices([[0], [0, 1]] * 5, 2, seed=4))
    # The dataset option: every sample has car (30 pts), pedestrian (4) and traffic_cone (2): D = 3 * 6,
    # K = 10 -> int(18 / 10) = 1 draw for each of the three classes. Without lidar points a class does not count.
    make_dataset(tmp_path, n=6)
    ds = MultiModalDataset(tmp_path, "infos_train.json", class_balanced=True, label_seed=1)
    assert len(ds) == 3 and "class_balanced=True" in repr(ds)
    doc = json.loads((tmp_path / "infos_train.json").read_text())
    for s in doc["data_list"]:
        s["annos"]["num_lidar_pts"] = [30, 0, 0]
    (tmp_path / "infos_train.json").write_text(json.dumps(doc))
    assert len(MultiModalDataset(tmp_path, "infos_train.json", class_balanced=True)) == 0  # int(6 / 10) = 0
    with pytest.raises(ConfigError, match="class_balanced resamples by the labels"):
        make_dataset(tmp_path, n=2, split="val", with_annos=False)
        MultiModalDataset(tmp_path, "infos_val.json", class_balanced=True, test_mode=True)


def test_test_mode_and_unlabelled(tmp_path):
    make_dataset(tmp_path, n=2, with_annos=False, with_map=False)
    with pytest.raises(DataError, match=r"data_list\[0\] \(token 's0_f00'\) has no 'annos'.*test_mode=True"):
        MultiModalDataset(tmp_path, "infos_train.json")
    ds = MultiModalDataset(tmp_path, "infos_train.json", test_mode=True)
    r = ds.get_data_info(0)
    assert "gt_bboxes_3d" not in r and "gt_nusc_boxes" not in r and "map_path" not in r


def test_escaping_path_is_refused_when_loading(tmp_path):
    info = make_dataset(tmp_path / "root", n=1)
    (tmp_path / "elsewhere.bin").write_bytes(b"")
    os.symlink(tmp_path / "elsewhere.bin", tmp_path / "root/samples/LIDAR_TOP/link.bin")
    infos = json.loads(info.read_text())
    infos["data_list"][0]["lidar"]["path"] = "samples/LIDAR_TOP/link.bin"
    info.write_text(json.dumps(infos))
    ds = MultiModalDataset(tmp_path / "root", "infos_train.json")
    with pytest.raises(DataError,
                       match=r"infos_train\.json: field data_list\[0\]\.lidar\.path: .*outside the data root"):
        ds[0]


def test_nusc_gt_and_perfect_predictions_score_one(root):
    ds = MultiModalDataset(root, "infos_train.json", test_mode=True)
    gt = {"samples": {}, "results": {}}
    pred = {"results": {}}
    for i in range(len(ds)):
        r = ds.get_data_info(i)
        g = ds.get_nusc_gt(i)
        assert json.dumps(g["gt_nusc_boxes"]) == json.dumps(r["gt_nusc_boxes"])  # (NaN != NaN as a value)
        assert g["ego_translation"] == r["ego_translation"].tolist()
        gt["samples"][g["sample_token"]] = {"ego_translation": g["ego_translation"]}
        gt["results"][g["sample_token"]] = g["gt_nusc_boxes"]
        boxes = np.array(json.loads((root / "infos_train.json").read_text())["data_list"][i]["annos"]["gt_boxes"])
        vel = np.nan_to_num(np.array([[2.0, 0.5], [np.nan, np.nan], [0.0, 0.0]]))
        pred["results"][r["sample_token"]] = lidar_boxes_to_nusc(
            np.concatenate([boxes, vel], 1), [0.9, 0.8, 0.7], r["gt_labels_3d"], r["sample_token"], r["lidar2ego"],
            r["ego2global"], attributes=["vehicle.moving", "pedestrian.standing", ""])
    box = gt["results"]["s0_f01"][0]
    # hand-worked: lidar (8, 1, -0.9) -> ego (+1, 0, +1.8) = (9, 1, 0.9) -> global Rz(0.2) then + (51, 20, 0)
    c, s = math.cos(0.2), math.sin(0.2)
    np.testing.assert_allclose(box["translation"], [51 + 9 * c - 1 * s, 20 + 9 * s + 1 * c, 0.9], atol=1e-9)
    np.testing.assert_allclose(box["rotation"], [math.cos(0.25), 0, 0, math.sin(0.25)], atol=1e-9)  # yaw 0.3 + 0.2
    assert box["size"] == [1.9, 4.2, 1.6] and box["num_pts"] == 30 and box["attribute_name"] == "vehicle.moving"
    assert all(math.isnan(v) for v in gt["results"]["s0_f01"][1]["velocity"])  # unknown stays unknown for the metric
    m = evaluate_nuscenes(gt, pred)
    for name in ("car", "pedestrian", "traffic_cone"):
        assert m["mean_dist_aps"][name] == pytest.approx(1.0)
    for name in ("car", "pedestrian"):  # classes without GT score error 1, so look at these two
        for err in ("trans_err", "scale_err", "orient_err", "attr_err"):
            assert m["per_class_tp"][name][err] == pytest.approx(0.0, abs=1e-7), (name, err)


def test_full_pipeline_batch(root):
    # the dataset hands its geometry to every step that takes one: the range filters, the BEV depth target and
    # the voxels on [-20, 20]^2 at 0.5 m, the map masks on [-10, 10]^2 at 0.5 m
    geometry = dict(point_cloud_range=[-20.0, -20.0, -2.0, 20.0, 20.0, 2.0], voxel_size=[0.5, 0.5, 0.5],
                    map_range=[-10.0, -10.0, 10.0, 10.0], map_resolution=0.5)
    pipeline = [
        dict(type="LoadMultiViewImages", to_float32=False),
        dict(type="LoadPoints", use_dims=4, max_sweeps=1),
        dict(type="LoadMapMasks"),
        dict(type="ImageAug3D", final_dim=(32, 96), resize_lim=(0.75, 0.85), bot_pct_lim=(0.0, 0.1),
             rot_lim=(-5.0, 5.0), rand_flip=True, is_train=True),
        dict(type="GlobalRotScaleTrans", rot_range=(-0.3, 0.3), scale_ratio_range=(0.95, 1.05)),
        dict(type="RandomFlip3D"),
        dict(type="PointsRangeFilter"),
        dict(type="ObjectRangeFilter"),
        dict(type="ObjectNameFilter", classes=list(CLASSES)),
        dict(type="MakeDepthTargets", downsample=4),
        dict(type="Voxelize", max_num_points=5),
        dict(type="NormalizeImages"),
    ]
    ds = MultiModalDataset(root, "infos_train.json", pipeline=pipeline, test_mode=True, geometry=geometry)
    np.random.seed(0)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=FUNCTIONS.get("multimodal_collate"))
    batch = next(iter(loader))
    assert FUNCTIONS.get("multimodal_collate") is multimodal_collate
    assert batch["img"].shape == (2, 2, 3, 32, 96) and batch["img"].dtype == torch.float32
    for key, shape in (("cam_intrinsic", (2, 2, 4, 4)), ("lidar2img", (2, 2, 4, 4)), ("img_aug_matrix", (2, 2, 4, 4)),
                       ("lidar_aug_matrix", (2, 4, 4)), ("gt_masks_bev", (2, 6, 40, 40)),
                       ("depth_per_target", (2, 2, 8, 24)), ("depth_per_valid", (2, 2, 8, 24)),
                       ("depth_bev_target", (2, 80, 80)), ("img_norm_mean", (2, 3))):
        assert tuple(batch[key].shape) == shape, key
    assert isinstance(batch["points"], list) and batch["points"][0].shape[1] == 5  # x y z intensity time_lag
    assert batch["voxel_coords"].shape[1] == 4 and set(batch["voxel_coords"][:, 0].tolist()) == {0, 1}
    assert batch["voxels"].shape[0] == batch["num_points"].shape[0] == batch["voxel_coords"].shape[0]
    assert isinstance(batch["gt_bboxes_3d"], list) and batch["gt_bboxes_3d"][0].shape[1] == 9
    assert batch["sample_idx"].tolist() == [100, 101] and batch["sample_token"] == ["s0_f00", "s0_f01"]
    assert len(batch["gt_nusc_boxes"]) == 2 and batch["ego_translation"].shape == (2, 3)
    assert (batch["depth_per_target"][batch["depth_per_valid"]] > 0).all()
    assert batch["depth_per_valid"].any() and batch["depth_bev_valid"].any()
    # the batch carries what NuScenesMetric reads (tokens, poses, GT); no detections: every GT box is missed
    metric = NuScenesMetric()
    none = {"boxes_3d": torch.zeros(0, 9), "scores_3d": torch.zeros(0), "labels_3d": torch.zeros(0, dtype=torch.long)}
    metric.process(batch, [none, none])
    scores = metric.evaluate()
    assert scores["mAP"] == 0.0 and "NDS" in scores


def test_dataset_pickles_for_worker_processes(root):
    import pickle

    ds = MultiModalDataset(root, "infos_train.json", pipeline=[dict(type="LoadPoints")])
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone[2]["points"], ds[2]["points"])


def test_generated_infos_record_point_counts_and_a_cut_file_is_refused(tmp_path, synthetic_root):
    # The fault campaign's case: a .bin cut at a row boundary trained without a word. The generator records
    # each keyframe's point count; the dataset hands it to LoadPoints, which compares the file with it.
    import shutil
    from pathlib import Path

    from nsmae.errors import DataError

    root = tmp_path / "copy"
    shutil.copytree(synthetic_root, root)
    ds = MultiModalDataset(root, "infos_train.json", pipeline=[dict(type="LoadPoints")])
    info = ds.get_data_info(0)
    n = info["lidar_num_points"]
    assert n == (Path(info["lidar_path"]).stat().st_size // 20) > 0
    assert len(ds[0]["points"]) > 0
    data = Path(info["lidar_path"]).read_bytes()
    Path(info["lidar_path"]).write_bytes(data[: (n - 3) * 20])  # three whole rows fewer
    with pytest.raises(DataError, match=rf"holds {n - 3} points but the info records {n} \(lidar.num_points\)"):
        ds[0]


def test_visualize_dataset_index_out_of_range_is_a_clear_error(synthetic_root, tmp_path, capsys, data_tool):
    mod = data_tool("visualize_dataset")
    out = tmp_path / "panel.png"
    assert mod.main(["--infos", str(synthetic_root / "infos_val.json"), "--index", "99", "--out", str(out)]) == 2
    assert "--index 99 is out of range: the dataset has 2 samples" in capsys.readouterr().err
    assert not out.exists()
