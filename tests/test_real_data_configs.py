"""The paper-size real-data configs on real data: configs/vff/vff-second_kitti.py on three KITTI frames.

``tests/test_configs.py`` only constructs the paper-size models; here the VFF-SECOND KITTI config runs end to end
at full KITTI size on the CPU: the info converted from ``kitti_object_3frames`` with the converter's Python API,
one training step (train pipeline, batch of 1, ``model.loss``, backward) and one ``model.predict`` on a
test-pipeline item, whose boxes as KITTI labels (the metric's ``kitti_annos``) are checked against the calibration
file (float64 maths written here) and scored by :class:`~nsmae.evaluation.kitti.KittiMetric`. One step only: about
7 s for the step and 3 s for the prediction on this 2-core machine, 2 GB peak RSS.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_dataset, build_metrics, build_model
from nsmae.config import Config
from nsmae.evaluation.kitti import kitti_annos
from nsmae.registry import FUNCTIONS

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO / ".." / "shared" / "data" / "kitti_object_3frames"
CONFIG = REPO / "configs" / "vff" / "vff-second_kitti.py"

register_all_modules()


@pytest.fixture(scope="module")
def kitti_cfg(tmp_path_factory):
    """The VFF-SECOND KITTI config pointed at the three real frames (converted into a temporary folder)."""
    if not KITTI.is_dir():
        pytest.skip(f"shared data {KITTI} is not available")
    from nsmae.datasets.converters.kitti import convert_kitti

    root = KITTI.resolve()  # the KITTI root (training/ under it): every info path is relative to it
    out = tmp_path_factory.mktemp("kitti_infos")
    convert_kitti(root, out, progress=False)  # no ImageSets/: the three frames form one 'train' split
    cfg = Config.fromfile(str(CONFIG))
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(root),
                             f"{split}.dataset.ann_file": str(out / "infos_train.json"),
                             f"{split}.num_workers": 0})
    return cfg


def _calib(token: str) -> dict[str, np.ndarray]:
    """An independent parse of the frame's calib file: 4x4 P2, R0_rect, Tr_velo_to_cam."""
    vals = {}
    for line in (KITTI / "training" / "calib" / f"{token}.txt").read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            vals[k] = np.array(v.split(), dtype=np.float64)
    out = {}
    for k, shape in (("P2", (3, 4)), ("R0_rect", (3, 3)), ("Tr_velo_to_cam", (3, 4))):
        m = np.eye(4)
        m[: shape[0], : shape[1]] = vals[k].reshape(shape)
        out[k] = m
    return out


def _kitti_reference(boxes: np.ndarray, token: str) -> dict[str, np.ndarray]:
    """KITTI label fields of lidar boxes (x, y, z, dx, dy, dz, yaw), float64: the bottom centre mapped by
    R0_rect @ Tr_velo_to_cam, (h, w, l) = (dz, dy, dx), rotation_y = -yaw - pi/2 wrapped to [-pi, pi)."""
    c = _calib(token)
    velo2rect = c["R0_rect"] @ c["Tr_velo_to_cam"]
    bottom = boxes[:, :3] - np.c_[np.zeros((len(boxes), 2)), boxes[:, 5] / 2]
    location = bottom @ velo2rect[:3, :3].T + velo2rect[:3, 3]
    ry = (-boxes[:, 6] - math.pi / 2 + math.pi) % (2 * math.pi) - math.pi
    return {"location": location, "dimensions": boxes[:, [5, 4, 3]], "rotation_y": ry}


def test_vff_second_kitti_trains_and_predicts_at_full_size(kitti_cfg):
    cfg = kitti_cfg
    np.random.seed(0)
    torch.manual_seed(0)
    collate = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])
    train = build_dataset(cfg, "train")
    assert len(train) == 3 and train.classes == ("Car", "Pedestrian", "Cyclist")
    item = train[0]  # 000000: the pedestrian
    assert item["sample_token"] == "000000" and item["img"].shape == (1, 368, 1232, 3)
    assert item["points"].shape[1] == 4 and 0 < len(item["voxels"]) <= 16000
    assert tuple(item["voxels"].shape[1:]) == (5, 4)
    assert item["depth_per_valid"].shape == (1, 46, 154) and item["depth_per_valid"].any()
    assert item["gt_labels_3d"].tolist() == [1]  # Pedestrian (8.7 m ahead: inside the range after augmentation)
    batch = collate([item])

    model = build_model(cfg).train()
    losses = model.loss(batch)
    assert {"loss_cls", "loss_bbox", "loss_dir"} <= set(losses)
    for name, value in losses.items():
        assert torch.isfinite(value).all(), name
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # the camera branch is trained through VoxelImageFusion: voxel centres project into the real image
    img_grad = sum(float(p.grad.abs().sum()) for p in model.embedding.img_backbone.parameters() if p.grad is not None)
    assert img_grad > 0

    # one prediction on a test-pipeline item; an untrained model scores low, so keep every box the head proposes
    model_cfg = copy.deepcopy(cfg)
    model_cfg.merge_from_dict({"model.heads.object.score_thr": 0.0}, allow_new_keys=True)
    model_eval = build_model(model_cfg)
    model_eval.load_state_dict(model.state_dict())
    model_eval.eval()
    val = build_dataset(cfg, "val")
    vitem = val[2]  # 000002: a Car and a DontCare
    assert vitem["sample_token"] == "000002" and vitem["lidar_aug_matrix"].tolist() == np.eye(4).tolist()
    gt = vitem["gt_kitti_anno"]
    label = [line.split() for line in (KITTI / "training" / "label_2" / "000002.txt").read_text().splitlines()]
    assert gt["name"].tolist() == [row[0] for row in label]  # every line, as KittiMetric wants (DontCare too)
    np.testing.assert_array_equal(gt["bbox"], np.array([row[4:8] for row in label], dtype=np.float64))
    vbatch = collate([vitem])
    preds = model_eval.predict(vbatch)
    assert len(preds) == 1
    pred = preds[0]
    assert set(pred) == {"boxes_3d", "scores_3d", "labels_3d"}  # the lidar frame only
    boxes = pred["boxes_3d"].double().numpy()
    anno = kitti_annos(vbatch, preds, cfg.class_names)[0]  # what KittiMetric makes of it
    n = len(anno["name"])
    assert len(boxes) > 0 and 0 < n <= len(boxes)
    assert set(anno["name"].tolist()) <= {"Car", "Pedestrian", "Cyclist"}
    # each KITTI row is one predicted box (the ones projecting into the 1242 x 375 image), as the calibration says
    ref = _kitti_reference(boxes, "000002")
    dist = np.linalg.norm(anno["location"][:, None] - ref["location"][None], axis=2)  # (n, K)
    j = dist.argmin(axis=1)
    np.testing.assert_allclose(anno["location"], ref["location"][j], atol=1e-4)
    np.testing.assert_allclose(anno["dimensions"], ref["dimensions"][j], atol=1e-5)
    np.testing.assert_allclose(np.cos(anno["rotation_y"] - ref["rotation_y"][j]), 1.0, atol=1e-9)
    np.testing.assert_allclose(anno["score"], pred["scores_3d"].double().numpy()[j], atol=1e-6)
    bbox = np.asarray(anno["bbox"])
    assert (bbox[:, 0] >= 0).all() and (bbox[:, 2] <= 1242).all() and (bbox[:, 1] >= 0).all()
    assert (bbox[:, 3] <= 375).all() and (bbox[:, 2] >= bbox[:, 0]).all() and (bbox[:, 3] >= bbox[:, 1]).all()

    metric = build_metrics(cfg)[0]
    metric.process(vbatch, preds)
    result = metric.compute_metrics(metric.results)
    assert set(result) == {f"{c}_{m}_{d}" for c in ("Car", "Pedestrian", "Cyclist") for m in ("bbox", "bev", "3d")
                           for d in ("easy", "moderate", "hard")}
    assert all(math.isfinite(v) and 0.0 <= v <= 100.0 for v in result.values())
    assert cfg.checkpoint["save_best"] in result  # the config's best-checkpoint metric exists


def test_collate_keeps_kitti_gt_per_sample(kitti_cfg):
    """KittiMetric reads batch['gt_kitti_anno'] as a list of per-sample annotations; the collate must keep it so."""
    cfg = kitti_cfg
    val = build_dataset(cfg, "val")
    items = [val[0], val[1]]
    batch = FUNCTIONS.get(cfg.val_dataloader.collate_fn["type"])(items)
    assert isinstance(batch["gt_kitti_anno"], list) and len(batch["gt_kitti_anno"]) == 2
    for got, it in zip(batch["gt_kitti_anno"], items):
        assert got["name"].tolist() == it["gt_kitti_anno"]["name"].tolist()


def test_vff_second_nsmae_pretrain_steps_on_kitti(kitti_cfg):
    """The VFF-SECOND NS-MAE pre-train config: masked image + voxels -> VoxelImageFusion -> BEV depth render, and
    the image features -> the FPN-like perspective render (colour, depth); one step at full KITTI size with finite,
    non-zero losses, the perspective depth reaching the image backbone only and BEV depth reaching it too."""
    cfg = Config.fromfile(str(REPO / "configs" / "nsmae" / "nsmae_vff-second_pretrain_kitti.py"))
    for split in ("train_dataloader", "val_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset": kitti_cfg[split]["dataset"].to_dict()
                             if hasattr(kitti_cfg[split]["dataset"], "to_dict") else kitti_cfg[split]["dataset"]})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    ds = build_dataset(cfg, "train")
    batch = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])([ds[1]])
    out = model.loss(batch)
    # appendix B: colour and perspective depth from the FPN-like head on the C3 map, BEV depth from the BEV map
    assert set(k for k in out if k.startswith("loss")) == {"loss_color", "loss_depth_per", "loss_depth_bev"}
    for k in ("color", "depth_per", "depth_bev"):
        assert torch.isfinite(out[f"loss_{k}"]) and out[f"loss_{k}"] > 0, k
    assert batch["depth_per_valid"].sum() > 1000  # real lidar points on the 46 x 154 render grid
    rendered = model.render(batch)["per"]
    assert rendered["depth"].shape == (1, 1, 46, 154) and rendered["rendered"].shape == (1, 1, 3, 46, 154)
    model.zero_grad()
    out["loss_depth_per"].backward(retain_graph=True)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.embedding.img_backbone.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.embedding.pts_middle_encoder.parameters())
    out["loss_depth_bev"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.embedding.img_backbone.parameters())
