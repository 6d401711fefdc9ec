"""AnchorHead3D (SECOND's anchor head): anchors, box coder, IoU assignment, losses, prediction, overfitting.

References are independent of the code: anchor positions and IoUs worked out by hand (boxes shifted along
their length have IoU (l - d) / (l + d)), the delta coder's published formulas, and the focal / smooth-L1 /
cross-entropy losses written out in float64.
"""

from __future__ import annotations

import importlib.util
import math

import pytest
import torch

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.heads.anchor_head import (
    AnchorHead3D,
    decode_boxes,
    direction_target,
    encode_boxes,
    max_iou_assign,
)
from nsmae.registry import MODELS
from nsmae.structures import KITTI_CLASSES, Geometry

CAR, PED, CYC = (3.9, 1.6, 1.56), (0.8, 0.6, 1.73), (1.76, 0.6, 1.73)
HAS_NMS = importlib.util.find_spec("nsmae.ops.nms") is not None


def _head(x_range=(0.0, 8.0), y_range=(-2.0, 2.0), in_channels=8, **kw) -> AnchorHead3D:
    x0, x1 = x_range
    y0, y1 = y_range
    ranges = [[x0, y0, -1.78, x1, y1, -1.78], [x0, y0, -0.6, x1, y1, -0.6], [x0, y0, -0.6, x1, y1, -0.6]]
    kw.setdefault("classes", KITTI_CLASSES)
    return AnchorHead3D(in_channels=in_channels, anchor_ranges=ranges, **kw)


def _flat(j, i, s, r, nx, n_sizes=3, n_rot=2) -> int:
    """Index of anchor (row j, column i, size s, rotation r) in the (y, x, class, rotation) order."""
    return ((j * nx + i) * n_sizes + s) * n_rot + r


# ----------------------------------------------------------------------------- anchors
def test_anchor_grid_hand_worked():
    head = _head()
    a = head.anchors((2, 8), dtype=torch.float64)  # cells 1 m along x, 2 m along y
    assert a.shape == (2, 8, 3, 2, 7)
    # cell (row 1, column 2): x = 0 + 2.5 * 1, y = -2 + 1.5 * 2; car z = bottom -1.78 + 1.56 / 2
    assert a[1, 2, 0, 0].tolist() == pytest.approx([2.5, 1.0, -1.0, 3.9, 1.6, 1.56, 0.0])
    assert a[1, 2, 0, 1].tolist() == pytest.approx([2.5, 1.0, -1.0, 3.9, 1.6, 1.56, math.pi / 2])
    # pedestrian and cyclist: bottom -0.6, centre -0.6 + 1.73 / 2 = 0.265
    assert a[0, 7, 1, 0].tolist() == pytest.approx([7.5, -1.0, 0.265, 0.8, 0.6, 1.73, 0.0])
    assert a[0, 0, 2, 1].tolist() == pytest.approx([0.5, -1.0, 0.265, 1.76, 0.6, 1.73, math.pi / 2])
    centred = _head(range_z_is_bottom=False).anchors((2, 8), dtype=torch.float64)
    assert centred[0, 0, 0, 0, 2].item() == pytest.approx(-1.78)


def test_kitti_anchor_grid_is_the_bev_cell_centres():
    pcr, voxel, factor = [0, -40, -3, 70.4, 40, 1], [0.05, 0.05, 0.1], 8
    head = AnchorHead3D(in_channels=4, classes=KITTI_CLASSES, geometry=Geometry(pcr, voxel), out_size_factor=factor)
    assert head.expected_size == (200, 176)
    a = head.anchors((200, 176), dtype=torch.float64)
    s = 0.05 * 8
    i, j = torch.arange(176, dtype=torch.float64), torch.arange(200, dtype=torch.float64)
    assert torch.allclose(a[0, :, 0, 0, 0], 0 + (i + 0.5) * s)
    assert torch.allclose(a[:, 0, 1, 1, 1], -40 + (j + 0.5) * s)
    out = head(torch.zeros(1, 4, 200, 176))
    assert out["cls_score"].shape == (1, 6 * 3, 200, 176)
    assert out["bbox_pred"].shape == (1, 6 * 7, 200, 176) and out["dir_cls_pred"].shape == (1, 12, 200, 176)
    with pytest.raises(DataError, match="BEV map is"):
        head(torch.zeros(1, 4, 100, 88))
    with pytest.raises(ValueError, match=r"feats must be a \(B, 4, Y, X\) BEV map, got \(1, 3, 200, 176\)") as err:
        head(torch.zeros(1, 3, 200, 176))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(TypeError, match="feats must be a .* BEV map, got ndarray"):
        head(torch.zeros(1, 4, 200, 176).numpy())
    with pytest.raises(ValueError, match="feats is an empty sequence"):
        head([])


def test_config_errors():
    with pytest.raises(ConfigError, match="must span the BEV grid"):
        AnchorHead3D(in_channels=4, classes=KITTI_CLASSES,
                     geometry=dict(point_cloud_range=[0, -39.68, -3, 69.12, 39.68, 1], voxel_size=[0.16, 0.16, 4]))
    with pytest.raises(ConfigError, match="one anchor size and range per class"):
        AnchorHead3D(in_channels=4, classes=["Car", "Pedestrian"])
    with pytest.raises(ConfigError, match="pos_iou_thr"):
        AnchorHead3D(in_channels=4, classes=KITTI_CLASSES, pos_iou_thr=[0.6, 0.5])
    with pytest.raises(ConfigError, match="AnchorHead3D needs its class list"):  # no silent KITTI default
        AnchorHead3D(in_channels=4)
    head = MODELS.build({"type": "AnchorHead3D", "in_channels": 4}, context={"classes": KITTI_CLASSES})
    assert head.classes == ("Car", "Pedestrian", "Cyclist") and head.num_anchors == 6


# ----------------------------------------------------------------------------- coder
def test_coder_hand_worked_and_round_trip():
    anchor = torch.tensor([[0.0, 0.0, 0.0, 4.0, 3.0, 2.0, 0.0]], dtype=torch.float64)
    box = torch.tensor([[5.0, -2.5, 1.0, 8.0, 3.0, 1.0, 0.5]], dtype=torch.float64)
    # diagonal sqrt(16 + 9) = 5: (5 / 5, -2.5 / 5, 1 / 2, log 2, log 1, log 0.5, 0.5)
    expected = [1.0, -0.5, 0.5, math.log(2), 0.0, math.log(0.5), 0.5]
    assert encode_boxes(anchor, box)[0].tolist() == pytest.approx(expected)
    g = torch.Generator().manual_seed(0)
    anchors = torch.cat([torch.randn(200, 3, generator=g) * 10, torch.rand(200, 3, generator=g) * 4 + 0.3,
                         torch.rand(200, 1, generator=g) * 6 - 3], 1)
    boxes = torch.cat([torch.randn(200, 3, generator=g) * 10, torch.rand(200, 3, generator=g) * 4 + 0.3,
                       torch.rand(200, 1, generator=g) * 6 - 3], 1)
    assert torch.allclose(decode_boxes(anchors, encode_boxes(anchors, boxes)), boxes, atol=1e-5, rtol=0)
    assert torch.allclose(encode_boxes(anchors, decode_boxes(anchors, encode_boxes(anchors, boxes))),
                          encode_boxes(anchors, boxes), atol=1e-5, rtol=0)


def test_direction_target_bins():
    # bin 0 holds yaw in [pi/4, pi/4 + pi), bin 1 the rest (dir_offset pi/4)
    # (-3.0 is 3.28 after adding 2 pi, inside bin 0; -2.0 is 4.28, past 5 pi / 4 = 3.93)
    yaw = torch.tensor([0.0, 0.8, math.pi / 2, 3.0, -3.0, -2.0, -math.pi / 2])
    assert direction_target(yaw, 0.7854).tolist() == [1, 0, 0, 0, 0, 1, 1]


# ----------------------------------------------------------------------------- assignment
def test_max_iou_assign_hand_matrix():
    overlaps = torch.tensor([[0.9, 0.5, 0.1, 0.0, 0.3],
                             [0.2, 0.55, 0.05, 0.0, 0.3]])
    # anchor 0: 0.9 >= 0.6 -> box 0; anchor 1: best 0.55 (ignored by thresholds) but box 1's best -> box 1;
    # anchor 2: 0.1 < 0.4 -> negative; anchor 3: 0 -> negative; anchor 4: 0.3 between 0.2 and... < 0.4 -> negative
    assert max_iou_assign(overlaps, 0.6, 0.4, 0.4).tolist() == [1, 2, 0, 0, 0]
    # min_pos_iou above box 1's best: anchor 1 stays ignored
    assert max_iou_assign(overlaps, 0.6, 0.4, 0.56).tolist() == [1, -1, 0, 0, 0]
    # two boxes whose best is the same anchor: the later box wins it (mmdet's loop order)
    tied = torch.tensor([[0.5, 0.1], [0.5, 0.2]])
    assert max_iou_assign(tied, 0.6, 0.3, 0.3).tolist() == [2, 0]
    assert max_iou_assign(torch.zeros(0, 3), 0.6, 0.4, 0.4).tolist() == [0, 0, 0]


def test_assignment_hand_worked_grid():
    head = _head()  # (Y, X) = (2, 8): anchors every 1 m along x at x = 0.5 .. 7.5, rows y = -1 and +1
    anchors = head.anchors((2, 8))
    gt = torch.tensor([[3.5, -1.0, -1.0, *CAR, 0.0]])  # exactly the car anchor of cell (0, 3), rotation 0
    t = head.get_targets(anchors, [gt], [torch.tensor([0])])
    labels, weights = t["labels"][0], t["label_weights"][0]
    bg = 3

    def at(j, i, s, r):
        k = _flat(j, i, s, r, 8)
        return int(labels[k]), float(weights[k])

    assert at(0, 3, 0, 0) == (0, 1.0)  # IoU 1 -> positive car
    assert t["bbox_targets"][0, _flat(0, 3, 0, 0, 8)].abs().max().item() < 1e-6
    # shifted 1 m along the length: IoU (3.9 - 1) / (3.9 + 1) = 0.592 in [0.45, 0.6) -> ignored
    assert at(0, 2, 0, 0) == (bg, 0.0) and at(0, 4, 0, 0) == (bg, 0.0)
    # shifted 2 m: IoU 1.9 / 5.9 = 0.32 -> negative; the pi/2 anchor at the same cell: 2.56 / 9.92 = 0.26
    assert at(0, 1, 0, 0) == (bg, 1.0) and at(0, 5, 0, 0) == (bg, 1.0) and at(0, 3, 0, 1) == (bg, 1.0)
    assert at(1, 3, 0, 0) == (bg, 1.0) and at(0, 7, 0, 0) == (bg, 1.0)  # no overlap
    # pedestrian / cyclist anchors never match a car: negatives even on top of it
    assert at(0, 3, 1, 0) == (bg, 1.0) and at(0, 3, 2, 1) == (bg, 1.0)
    assert int(t["pos"].sum()) == 1
    assert int(t["dir_targets"][0, _flat(0, 3, 0, 0, 8)]) == 1  # yaw 0 is in bin 1 for dir_offset pi/4
    assert int((weights == 0).sum()) == 2


def test_assignment_low_quality_match():
    head = _head(x_range=(0.0, 9.6))  # X = 4 cells of 2.4 m: car anchors at x = 1.2, 3.6, 6.0, 8.4
    anchors = head.anchors((2, 4))
    gt = torch.tensor([[4.7, -1.0, -1.0, *CAR, 0.0]])
    t = head.get_targets(anchors, [gt], [torch.tensor([0])])
    labels, weights = t["labels"][0], t["label_weights"][0]
    # x = 3.6: d = 1.1, IoU 2.8 / 5.0 = 0.56 < 0.6 but the box's best and >= min_pos_iou 0.45 -> positive
    assert int(labels[_flat(0, 1, 0, 0, 4)]) == 0
    # x = 6.0: d = 1.3, IoU 2.6 / 5.2 = 0.5 -> ignored; x = 1.2 and 8.4: < 0.45 -> negative
    assert float(weights[_flat(0, 2, 0, 0, 4)]) == 0.0 and int(labels[_flat(0, 2, 0, 0, 4)]) == 3
    assert float(weights[_flat(0, 0, 0, 0, 4)]) == 1.0 and float(weights[_flat(0, 3, 0, 0, 4)]) == 1.0
    expected = [(4.7 - 3.6) / math.hypot(3.9, 1.6), 0, 0, 0, 0, 0, 0]
    assert t["bbox_targets"][0, _flat(0, 1, 0, 0, 4)].tolist() == pytest.approx(expected, abs=1e-6)
    # ignored boxes (label -1) take no anchors
    t2 = head.get_targets(anchors, [gt], [torch.tensor([-1])])
    assert int(t2["pos"].sum()) == 0 and bool((t2["label_weights"] == 1).all())


# ----------------------------------------------------------------------------- losses
def _focal64(x: torch.Tensor, t: torch.Tensor, alpha=0.25, gamma=2.0) -> torch.Tensor:
    p = 1 / (1 + torch.exp(-x))
    pos = -alpha * (1 - p) ** gamma * torch.log(p)
    neg = -(1 - alpha) * p**gamma * torch.log(1 - p)
    return torch.where(t > 0, pos, neg)


def _sl1(d: torch.Tensor, beta=1 / 9) -> torch.Tensor:
    d = d.abs()
    return torch.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)


def test_losses_against_float64_formulas():
    head = _head()
    g = torch.Generator().manual_seed(1)
    preds = {"cls_score": torch.randn(1, 18, 2, 8, generator=g), "bbox_pred": torch.randn(1, 42, 2, 8, generator=g),
             "dir_cls_pred": torch.randn(1, 12, 2, 8, generator=g)}
    gt = torch.tensor([[3.5, -1.0, -1.0, *CAR, 0.0]])
    losses = head.loss(preds, [gt], [torch.tensor([0])])
    assert set(losses) == {"loss_cls", "loss_bbox", "loss_dir"}

    cls = preds["cls_score"].double().permute(0, 2, 3, 1).reshape(-1, 3)  # anchor-major, class-minor
    pos_k = _flat(0, 3, 0, 0, 8)
    ignored = {_flat(0, 2, 0, 0, 8), _flat(0, 4, 0, 0, 8)}
    target = torch.zeros_like(cls)
    target[pos_k, 0] = 1
    weight = torch.ones(cls.shape[0], dtype=torch.float64)
    weight[list(ignored)] = 0
    ref_cls = (_focal64(cls, target) * weight[:, None]).sum() / 1  # one positive
    assert losses["loss_cls"].item() == pytest.approx(ref_cls.item(), rel=1e-5)

    reg = preds["bbox_pred"].double().permute(0, 2, 3, 1).reshape(-1, 7)[pos_k]  # target deltas are all 0
    ref_box = 2.0 * (_sl1(reg[:6]).sum() + _sl1(torch.sin(reg[6]) * math.cos(0.0) - 0.0))
    assert losses["loss_bbox"].item() == pytest.approx(ref_box.item(), rel=1e-5)

    d = preds["dir_cls_pred"].double().permute(0, 2, 3, 1).reshape(-1, 2)[pos_k]
    ref_dir = 0.2 * -(d[1] - torch.logsumexp(d, 0))  # yaw 0 -> bin 1
    assert losses["loss_dir"].item() == pytest.approx(ref_dir.item(), rel=1e-5)


def test_zero_gt_is_finite_and_every_parameter_gets_a_grad():
    head = _head()
    x = torch.randn(2, 8, 2, 8)
    empty = torch.zeros(0, 7)
    losses = head.loss(head(x), [empty, torch.tensor([[3.5, -1.0, -1.0, *CAR, 0.0]])],
                       [torch.zeros(0, dtype=torch.long), torch.tensor([0])])
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name

    head.zero_grad()
    losses = head.loss(head(x), [empty, empty], [torch.zeros(0, dtype=torch.long)] * 2)
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_bbox"].item() == 0 and losses["loss_dir"].item() == 0
    # all anchors negative, normalised by max(num_pos, 1) per sample = 2
    cls = head(x)["cls_score"].detach().double().permute(0, 2, 3, 1).reshape(-1, 3)
    ref = _focal64(cls, torch.zeros_like(cls)).sum() / 2
    assert losses["loss_cls"].item() == pytest.approx(ref.item(), rel=1e-5)
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in head.parameters())


def test_bad_ground_truth_is_refused():
    head = _head()
    preds = head(torch.zeros(1, 8, 2, 8))
    with pytest.raises(DataError, match="has label 3"):
        head.loss(preds, [torch.tensor([[3.5, -1.0, -1.0, *CAR, 0.0]])], [torch.tensor([3])])
    with pytest.raises(DataError, match="non-positive size"):
        head.loss(preds, [torch.tensor([[3.5, -1.0, -1.0, 0.0, 1.6, 1.56, 0.0]])], [torch.tensor([0])])
    with pytest.raises(ValueError, match="expected 1") as err:
        head.loss(preds, [], [])
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="preds lacks 'dir_cls_pred'"):
        head.loss({k: v for k, v in preds.items() if k != "dir_cls_pred"}, [torch.zeros(0, 7)],
                  [torch.zeros(0, dtype=torch.long)])


# ----------------------------------------------------------------------------- decoding and prediction
def test_decode_direction_fix_up():
    head = _head()
    preds = {k: torch.zeros_like(v) for k, v in head(torch.zeros(1, 8, 2, 8)).items()}
    # anchor (0, 3, car, rot 0) regresses a yaw of +3.0 (anchor yaw 0 + delta 3.0); the sine loss cannot tell
    # 3.0 from 3.0 - pi, the direction classifier can: bin 0 -> yaw in [pi/4, 5 pi/4) = 3.0; bin 1 -> 3.0 - pi
    k = _flat(0, 3, 0, 0, 8)
    cell_slot = k % 6  # the anchor's slot (class * R + rotation) within its cell
    preds["bbox_pred"][0, cell_slot * 7 + 6, 0, 3] = 3.0
    preds["cls_score"][0, cell_slot * 3 + 0, 0, 3] = 5.0
    preds["dir_cls_pred"][0, cell_slot * 2 + 0, 0, 3] = 2.0  # bin 0
    out = head.decode(preds, nms_pre=1)[0]
    assert int(out["anchor_index"][0]) == k
    assert out["boxes_3d"][0].tolist() == pytest.approx([3.5, -1.0, -1.0, *CAR, 3.0], abs=1e-5)
    preds["dir_cls_pred"][0, cell_slot * 2 + 1, 0, 3] = 4.0  # bin 1
    out = head.decode(preds, nms_pre=1)[0]
    assert out["boxes_3d"][0, 6].item() == pytest.approx(3.0 - math.pi, abs=1e-5)


@pytest.mark.skipif(not HAS_NMS, reason="nsmae.ops.nms (nms_rotated_bev) is not written yet")
def test_predict_thresholds_and_nms():
    head = _head(score_thr=0.5, nms_thr=0.1)
    preds = {k: torch.zeros_like(v) for k, v in head(torch.zeros(1, 8, 2, 8)).items()}
    preds["cls_score"][:] = -10.0
    # two overlapping car anchors (cells (0, 3) and (0, 4), IoU 0.59) and one far pedestrian anchor
    preds["cls_score"][0, 0 * 3 + 0, 0, 3] = 3.0  # slot 0 = car, rot 0
    preds["cls_score"][0, 0 * 3 + 0, 0, 4] = 2.0
    preds["cls_score"][0, 2 * 3 + 1, 1, 7] = 1.0  # slot 2 = pedestrian, rot 0
    preds["cls_score"][0, 4 * 3 + 2, 1, 0] = -0.1  # cyclist below the 0.5 score threshold
    out = head.predict(preds)[0]
    assert out["labels_3d"].tolist() == [0, 1]
    assert out["scores_3d"].tolist() == pytest.approx([1 / (1 + math.exp(-3)), 1 / (1 + math.exp(-1))])
    assert out["boxes_3d"].shape == (2, 7)
    assert out["boxes_3d"][0, :2].tolist() == pytest.approx([3.5, -1.0])
    assert out["boxes_3d"][1, :3].tolist() == pytest.approx([7.5, 1.0, 0.265])


def test_overfit_recovers_three_boxes():
    torch.manual_seed(0)
    head = AnchorHead3D(in_channels=64, classes=KITTI_CLASSES,
                        anchor_ranges=[[0, -6.4, -1.78, 12.8, 6.4, -1.78],
                                       [0, -6.4, -0.6, 12.8, 6.4, -0.6],
                                       [0, -6.4, -0.6, 12.8, 6.4, -0.6]])
    bev = torch.randn(1, 64, 32, 32)  # 0.4 m cells over [0, 12.8] x [-6.4, 6.4]
    gt = torch.tensor([[6.1, 2.05, -0.9, 3.9, 1.6, 1.56, 0.3],    # car
                       [3.0, -3.0, -0.8, 0.8, 0.6, 1.73, -1.2],   # pedestrian
                       [9.1, -2.1, -0.85, 1.76, 0.6, 1.73, 2.5]])  # cyclist
    labels = torch.tensor([0, 1, 2])
    opt = torch.optim.Adam(head.parameters(), lr=0.01)
    for _ in range(150):
        opt.zero_grad()
        losses = head.loss(head(bev), [gt], [labels])
        sum(losses.values()).backward()
        opt.step()
    cand = head.decode(head(bev), nms_pre=0)[0]
    for m in range(3):
        best = cand["scores"][:, m].argmax()
        box = cand["boxes_3d"][best]
        assert torch.dist(box[:3], gt[m, :3]).item() < 0.3, (m, box, gt[m])
        assert box[3:6].tolist() == pytest.approx(gt[m, 3:6].tolist(), abs=0.2)
        assert abs(math.remainder(box[6].item() - gt[m, 6].item(), 2 * math.pi)) < 0.2
    if HAS_NMS:
        det = head.predict(head(bev))[0]
        for m in range(3):
            mine = det["boxes_3d"][det["labels_3d"] == m]
            assert len(mine) and torch.cdist(mine[:, :3], gt[m:m + 1, :3]).min().item() < 0.3
