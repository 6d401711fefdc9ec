"""Detector outputs and the evaluation forms made of them: boxes predicted in an augmented frame come back in
the sample's own lidar frame, and the metric's nuScenes submission boxes of them score AP 1 against the
sample's ground truth; lidar-frame boxes made from real KITTI labels come back as the same KITTI labels
(hand-parsed calibration, float64)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_model
from nsmae.config import Config
from nsmae.evaluation.nuscenes import DETECTION_CVPR_2019, evaluate_nuscenes, submission_boxes
from nsmae.registry import DATASETS, FUNCTIONS
from nsmae.structures import CLASSES, lidar_boxes_to_kitti_anno, read_kitti_label, transform_boxes

REPO = Path(__file__).resolve().parents[3]
KITTI = REPO / ".." / "shared" / "data" / "kitti_object_3frames" / "training"
register_all_modules()


def _map_only_bevfusion():
    cfg = Config.fromfile(str(REPO / "configs" / "bevfusion" / "bevfusion-tiny_synthetic.py"))
    cfg.model.heads.object = None  # the box forms below do not need a detection head
    return build_model(cfg), cfg


def test_augmented_predictions_come_back_as_nuscenes_boxes_with_ap_1(synthetic_root):
    model, cfg = _map_only_bevfusion()
    pipeline = [dict(type="LoadPoints", use_dims=[0, 1, 2, 3], max_sweeps=0, time_lag=False),
                dict(type="GlobalRotScaleTrans", rot_range=[0.6, 0.6], scale_ratio_range=[1.1, 1.1],
                     translation_std=[0.0, 0.0, 0.0]),
                dict(type="RandomFlip3D", flip_ratio_bev_horizontal=1.0, flip_ratio_bev_vertical=0.0)]
    ds = DATASETS.build(dict(type="MultiModalDataset", data_root=str(synthetic_root), ann_file="infos_val.json",
                             pipeline=pipeline, test_mode=True))
    plain = DATASETS.build(dict(type="MultiModalDataset", data_root=str(synthetic_root), ann_file="infos_val.json",
                                pipeline=pipeline[:1], test_mode=True))
    collate = FUNCTIONS.get("multimodal_collate")
    batch = collate([ds[0], ds[1]])
    assert not torch.allclose(batch["lidar_aug_matrix"][0].double(), torch.eye(4, dtype=torch.float64))
    gt_cfg = {"samples": {}, "results": {}}
    outs = []
    for i in range(2):
        # augmented frame: what a head would predict on this input (GT without lidar points are not scored,
        # so predicting them would be false positives)
        seen = torch.as_tensor(np.asarray(plain[i]["gt_num_lidar_pts"]) > 0)
        boxes = batch["gt_bboxes_3d"][i][seen]
        det = {"boxes_3d": boxes, "scores_3d": torch.linspace(0.9, 0.5, len(boxes)),
               "labels_3d": batch["gt_labels_3d"][i][seen]}
        out = model._format_boxes(batch, i, det)
        assert set(out) == {"boxes_3d", "scores_3d", "labels_3d"}  # the lidar frame only
        outs.append(out)
        token = batch["sample_token"][i]
        gt_cfg["samples"][token] = {"ego_translation": list(map(float, batch["ego_translation"][i]))}
        gt_cfg["results"][token] = batch["gt_nusc_boxes"][i]
        # the lidar-frame boxes are the un-augmented GT (the augmentation is a similarity, exactly invertible)
        ref = plain[i]["gt_bboxes_3d"][seen.numpy()].astype(np.float64)
        got = out["boxes_3d"].numpy().astype(np.float64)
        assert np.allclose(got[:, :6], ref[:, :6], atol=2e-3) and np.allclose(np.cos(got[:, 6] - ref[:, 6]), 1,
                                                                              atol=1e-5)
    # what NuScenesMetric.process makes of them: the submission boxes through the batch's poses
    pred = {"results": dict(zip(batch["sample_token"], submission_boxes(batch, outs, CLASSES)))}
    metrics = evaluate_nuscenes(gt_cfg, pred)
    rng = DETECTION_CVPR_2019["class_range"]
    present = {b["detection_name"] for t, bs in gt_cfg["results"].items() for b in bs if b["num_pts"] > 0 and
               np.hypot(*(np.subtract(b["translation"], gt_cfg["samples"][t]["ego_translation"])[:2]))
               < rng[b["detection_name"]]}
    assert present
    for name in present:
        assert metrics["mean_dist_aps"][name] == pytest.approx(1.0), name
        assert metrics["per_class_tp"][name]["trans_err"] < 1e-3
        assert metrics["per_class_tp"][name]["scale_err"] < 1e-3
        if name != "traffic_cone":
            assert metrics["per_class_tp"][name]["orient_err"] < 1e-3


def _calib(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            rows[k] = np.array(v.split(), np.float64)
    p2 = np.eye(4)
    p2[:3] = rows["P2"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = rows["R0_rect"].reshape(3, 3)
    tr = np.eye(4)
    tr[:3] = rows["Tr_velo_to_cam"].reshape(3, 4)
    return p2, r0 @ tr


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI frames not present")
@pytest.mark.parametrize("frame", ["000000", "000001", "000002"])
def test_kitti_labels_survive_the_lidar_frame_round_trip(frame):
    p2, lidar2cam = _calib(KITTI / "calib" / f"{frame}.txt")
    gt = read_kitti_label(KITTI / "label_2" / f"{frame}.txt")
    keep = gt["name"] != "DontCare"
    # lidar-frame boxes as the KITTI converter defines them (mmdet3d / OpenPCDet), in float64: the bottom
    # centre into the Velodyne frame with the inverse calibration, lifted h/2 along lidar z; yaw = -ry - pi/2
    loc, dims, ry = gt["location"][keep], gt["dimensions"][keep], gt["rotation_y"][keep]
    cam2lidar = np.linalg.inv(lidar2cam)
    bottom = loc @ cam2lidar[:3, :3].T + cam2lidar[:3, 3]
    centre = bottom + np.stack([np.zeros(len(loc)), np.zeros(len(loc)), dims[:, 0] / 2], 1)
    boxes = np.concatenate([centre, dims[:, [2, 1, 0]], (-ry - np.pi / 2)[:, None]], 1)
    classes = sorted(set(gt["name"][keep]))
    labels = np.array([classes.index(n) for n in gt["name"][keep]])
    anno = lidar_boxes_to_kitti_anno(boxes, np.ones(len(boxes)), labels, classes, lidar2cam, p2, (375, 1242))
    assert list(anno["name"]) == list(gt["name"][keep])
    assert np.allclose(anno["location"], loc, atol=1e-6)
    assert np.allclose(anno["dimensions"], dims, atol=1e-9)
    assert np.allclose(np.cos(anno["rotation_y"] - ry), 1, atol=1e-9)
    # the KITTI alpha of the label (rounded to 0.01 there) and the 2D box from the projected corners
    assert np.allclose(np.cos(anno["alpha"] - gt["alpha"][keep]), 1, atol=1e-3)
    # the 2D box from the projected corners covers the annotated one (annotators drew the visible extent)
    a, b = anno["bbox"], gt["bbox"][keep]
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    iou = iw * ih / (area(a) + area(b) - iw * ih)
    assert (iou > 0.7).all(), iou


def test_labels_out_of_range_are_refused():
    from nsmae.errors import DataError
    with pytest.raises(DataError, match="labels"):
        lidar_boxes_to_kitti_anno(np.zeros((1, 7)) + 1, [1.0], [3], ["Car"], np.eye(4), np.eye(4))


def test_transform_boxes_inverse_is_exact():
    rng = np.random.default_rng(0)
    b = np.concatenate([rng.normal(size=(5, 3)) * 10, rng.uniform(1, 4, (5, 3)), rng.uniform(-3, 3, (5, 1)),
                        rng.normal(size=(5, 2))], 1)
    c, s = np.cos(0.4), np.sin(0.4)
    a = np.array([[c, -s, 0, 1], [s, c, 0, 2], [0, 0, 1, 0.5], [0, 0, 0, 1]]) @ np.diag([1.1, -1.1, 1.1, 1])
    back = transform_boxes(transform_boxes(b, a), np.linalg.inv(a))
    assert np.allclose(back[:, :6], b[:, :6]) and np.allclose(np.cos(back[:, 6] - b[:, 6]), 1)
    assert np.allclose(back[:, 7:], b[:, 7:])
    assert CLASSES[0] == "car"
