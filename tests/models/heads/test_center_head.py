"""CenterHead: hand-worked targets, losses against float64 formulas, encode -> decode round trips, overfitting."""

import math

import pytest
import torch

import nsmae.models.heads.center_head  # noqa: F401  (registers CenterHead until heads/__init__ imports it)
from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.heads.center_head import CenterHead
from nsmae.registry import MODELS
from nsmae.structures import CLASSES, KITTI_CLASSES, Geometry

# 16 m x 16 m, voxel 0.1 m, stride 8: a 20 x 20 map of 0.8 m cells.
PCR = [-8.0, -8.0, -3.0, 8.0, 8.0, 3.0]
VOXEL = [0.1, 0.1, 0.2]
CELL = 0.8
GEOMETRY = Geometry(PCR, VOXEL)
TASKS = [dict(class_names=["car"]), dict(class_names=["truck", "construction_vehicle", "bus"]),
         dict(class_names=["pedestrian", "traffic_cone"])]
NAN = float("nan")


def _head(**kw):
    cfg = dict(in_channels=8, tasks=TASKS, classes=CLASSES, share_conv_channel=8, head_conv=8,
               geometry=GEOMETRY, out_size_factor=8)
    cfg.update(kw)
    return CenterHead(**cfg)


def _mmdet3d_gaussian_radius(height, width, min_overlap):
    """mmdet3d.models.utils.gaussian_radius, in Python floats."""
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (height + width), (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def _ideal_preds(head, targets):
    """Prediction maps a perfect network would give: the Gaussian heatmap as logits, the codes at the target cells."""
    sizes = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}
    names = [n for n in sizes if n in head.task_heads[0].heads]
    preds = []
    for tg in targets:
        hm = tg["heatmap"].double().clamp(1e-6, 1 - 1e-6)
        b_n, _, ny, nx = hm.shape
        code = torch.zeros(b_n, head.code_size, ny * nx)
        for b in range(b_n):
            m = tg["mask"][b]
            code[b][:, tg["ind"][b][m]] = tg["anno_box"][b][m].T
        code = code.view(b_n, -1, ny, nx)
        pred = dict(heatmap=torch.log(hm / (1 - hm)).float())
        start = 0
        for n in names:
            pred[n] = code[:, start : start + sizes[n]]
            start += sizes[n]
        preds.append(pred)
    return preds


def _match(pred, gt_boxes, gt_labels):
    """Order the predictions like the ground truth (nearest centre) and check the count."""
    assert pred["boxes_3d"].shape[0] == gt_boxes.shape[0]
    d = torch.cdist(gt_boxes[:, :2].double(), pred["boxes_3d"][:, :2].double())
    idx = d.argmin(1)
    assert sorted(idx.tolist()) == list(range(gt_boxes.shape[0]))
    return pred["boxes_3d"][idx], pred["labels_3d"][idx], pred["scores_3d"][idx]


def _assert_boxes_close(got, want, atol=1e-4):
    got, want = got.double(), want.double()
    yaw_err = torch.remainder(got[:, 6] - want[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert yaw_err.abs().max() < atol
    other = [c for c in range(want.shape[1]) if c != 6]
    torch.testing.assert_close(got[:, other], want[:, other], atol=atol, rtol=0)


# ----------------------------------------------------------------- targets
def test_targets_hand_worked_single_box():
    head = _head(train_cfg=dict(gaussian_overlap=0.1, min_radius=2))
    # a bus (class 3 -> task 1, channel 2) at x = 1.0, y = -2.3
    box = torch.tensor([[1.0, -2.3, 0.5, 12.0, 3.2, 3.0, 0.3, 1.0, -0.5]])
    tg = head.get_targets([box], [torch.tensor([3])])
    # centre in cells: ((1 + 8) / 0.8, (-2.3 + 8) / 0.8) = (11.25, 7.125) -> column 11, row 7
    assert tg[1]["mask"][0].tolist() == [True] + [False] * 499
    assert int(tg[1]["ind"][0, 0]) == 7 * 20 + 11
    want = [0.25, 0.125, 0.5, math.log(12.0), math.log(3.2), math.log(3.0), math.sin(0.3), math.cos(0.3), 1.0, -0.5]
    torch.testing.assert_close(tg[1]["anno_box"][0, 0].double(), torch.tensor(want, dtype=torch.float64),
                               atol=1e-5, rtol=0)
    assert not tg[0]["mask"].any() and not tg[2]["mask"].any()
    assert tg[0]["heatmap"].abs().sum() == 0 and tg[2]["heatmap"].abs().sum() == 0

    # radius: width = dx / 0.1 / 8 = 15 cells, length = dy / 0.8 = 4 cells; gaussian_radius((length, width), 0.1)
    # r3 = (-3.8 + sqrt(3.8^2 + 4 * 0.4 * 54)) / 2 = 3.121 is the smallest -> int 3 -> max(2, 3) = 3
    r = _mmdet3d_gaussian_radius(4.0, 15.0, 0.1)
    assert abs(r - (-3.8 + math.sqrt(3.8**2 + 1.6 * 54)) / 2) < 1e-12 and max(2, int(r)) == 3
    sigma = (2 * 3 + 1) / 6
    rows, cols = torch.meshgrid(torch.arange(20.0), torch.arange(20.0), indexing="ij")
    d2 = (rows - 7) ** 2 + (cols - 11) ** 2
    window = ((rows - 7).abs() <= 3) & ((cols - 11).abs() <= 3)
    expected = torch.where(window, torch.exp(-d2.double() / (2 * sigma**2)), torch.zeros(()))
    hm = tg[1]["heatmap"][0]
    assert hm[2, 7, 11] == 1.0
    torch.testing.assert_close(hm[2].double(), expected, atol=1e-6, rtol=0)
    assert hm[:2].abs().sum() == 0


def test_targets_skip_ignored_offmap_and_cap_in_class_order():
    head = _head(train_cfg=dict(max_objs=2))
    boxes = torch.tensor([
        [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # construction_vehicle
        [3.0, 3.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # truck
        [-3.0, 3.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # truck (third of the task: over max_objs)
        [-8.1, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # car, centre left of the map: skipped
        [1.0, 1.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # label -1: ignored
        [2.0, 2.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0],  # barrier: in no task
    ])
    labels = torch.tensor([2, 1, 1, 0, -1, 5])
    tg = head.get_targets([boxes], [labels])
    # task 1 is filled class by class (trucks first), capped at 2 slots
    cells = [int(tg[1]["ind"][0, k]) for k in range(2)]
    assert tg[1]["mask"][0].tolist() == [True, True]
    assert cells == [13 * 20 + 13, 13 * 20 + 6]  # (3, 3) -> col/row 13; (-3, 3) -> col 6, row 13
    assert tg[1]["heatmap"][0, 1].sum() == 0  # the construction vehicle was capped away
    assert not tg[0]["mask"].any() and tg[0]["heatmap"].sum() == 0
    assert not tg[2]["mask"].any() and tg[2]["heatmap"].sum() == 0


# ----------------------------------------------------------------- losses
def _gt():
    boxes = [
        torch.tensor([[1.0, -2.3, 0.5, 4.0, 1.8, 1.5, 0.3, 1.0, -0.5],
                      [-4.1, 3.3, -0.2, 10.0, 2.8, 3.2, 2.8, NAN, NAN],
                      [5.2, 5.9, 0.1, 0.7, 0.6, 1.7, -1.2, 0.3, 0.2]]),
        torch.tensor([[-6.0, -6.5, 0.0, 4.5, 2.0, 1.6, -3.0, -2.0, 0.5]]),
    ]
    labels = [torch.tensor([0, 1, 8]), torch.tensor([0])]
    return boxes, labels


def test_losses_against_float64_formulas():
    torch.manual_seed(0)
    head = _head()
    preds = head(torch.randn(2, 8, 20, 20))
    boxes, labels = _gt()
    losses = head.loss(preds, boxes, labels)
    assert sorted(losses) == sorted(f"loss_{k}_task{t}" for k in ("heatmap", "bbox") for t in range(3))
    targets = head.get_targets(boxes, labels)
    weights = [1.0] * 8 + [0.2, 0.2]
    task_of = {0: (0, 0), 1: (1, 0), 8: (2, 0)}
    for t in range(3):
        # focal loss: CenterNet's formula on the clipped sigmoid, normalised by the number of peaks
        p = torch.sigmoid(preds[t]["heatmap"].double()).clamp(1e-4, 1 - 1e-4)
        y = targets[t]["heatmap"].double()
        pos = (y == 1).double()
        focal = (-torch.log(p) * (1 - p) ** 2 * pos - torch.log(1 - p) * p**2 * (1 - y) ** 4).sum()
        assert pos.sum() > 0
        torch.testing.assert_close(losses[f"loss_heatmap_task{t}"].double(), focal / pos.sum(), rtol=1e-5, atol=0)

        # L1 with code weights at each object's cell, NaN velocity left out, / (objects + 1e-4) * 0.25
        code = torch.cat([preds[t][k].detach().double() for k in ("reg", "height", "dim", "rot", "vel")], dim=1)
        total, count = 0.0, 0
        for b in range(2):
            for box, lab in zip(boxes[b].double().tolist(), labels[b].tolist()):
                if task_of[lab][0] != t:
                    continue
                cx, cy = (box[0] + 8) / CELL, (box[1] + 8) / CELL
                i, j = math.floor(cx), math.floor(cy)
                want = [cx - i, cy - j, box[2], *map(math.log, box[3:6]), math.sin(box[6]), math.cos(box[6]),
                        box[7], box[8]]
                for c, (w, v) in enumerate(zip(weights, want)):
                    if not math.isnan(v):
                        total += w * abs(float(code[b, c, j, i]) - v)
                count += 1
        want_bbox = 0.25 * total / (count + 1e-4)
        assert abs(losses[f"loss_bbox_task{t}"].item() - want_bbox) < 1e-4 * max(1.0, want_bbox)


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(1)
    head = _head()
    boxes, labels = _gt()
    losses = head.loss(head(torch.randn(2, 8, 20, 20)), boxes, labels)
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name


@pytest.mark.parametrize("boxes", [[torch.zeros(0, 9), torch.zeros(0, 9)], None])
def test_zero_gt_gives_finite_losses(boxes):
    torch.manual_seed(2)
    head = _head()
    if boxes is None:  # one sample empty, one with a box
        boxes = [torch.zeros(0, 9), torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])]
        labels = [torch.zeros(0, dtype=torch.long), torch.tensor([0])]
    else:
        labels = [torch.zeros(0, dtype=torch.long)] * 2
    losses = head.loss(head(torch.randn(2, 8, 20, 20)), boxes, labels)
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_bbox_task1"] == 0 and losses["loss_heatmap_task1"] > 0
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in head.parameters())


# ----------------------------------------------------------------- decoding
def _scene():
    boxes = torch.tensor([
        [1.0, -2.3, 0.5, 4.0, 1.8, 1.5, 0.3, 1.0, -0.5],  # car
        [-4.1, 3.3, -0.2, 10.0, 2.8, 3.2, 2.8, 0.0, 4.0],  # truck, rotated
        [4.4, 5.9, 0.1, 6.0, 3.0, 3.0, -3.05, -1.5, 0.0],  # bus, yaw near -pi
        [5.2, -5.9, 0.1, 0.7, 0.6, 1.7, -1.2, 0.3, 0.2],  # pedestrian
        [-6.1, -6.3, -0.4, 0.4, 0.4, 0.8, 0.0, 0.0, 0.0],  # traffic_cone
        [-0.7, 6.6, 0.3, 4.6, 2.0, 1.6, math.pi - 0.01, 0.0, -3.0],  # car, yaw near +pi
    ])
    labels = torch.tensor([0, 1, 3, 8, 9, 0])
    return boxes, labels


@pytest.mark.parametrize("test_cfg", [
    dict(score_threshold=0.99, nms_type="rotate", nms_thr=0.2),
    dict(score_threshold=0.1, max_pool_nms=True, nms_type="circle", min_radius=[4, 12, 0.175]),
])
def test_encode_decode_round_trip(test_cfg):
    head = _head(test_cfg=test_cfg)
    boxes, labels = _scene()
    other = torch.tensor([[2.0, 2.0, 0.0, 4.0, 2.0, 1.5, -0.7, 0.5, 0.5]])
    targets = head.get_targets([boxes, other], [labels, torch.tensor([0])])
    out = head.predict(_ideal_preds(head, targets))
    assert len(out) == 2
    for pred, (gt_b, gt_l) in zip(out, [(boxes, labels), (other, torch.tensor([0]))]):
        assert pred["boxes_3d"].dtype == torch.float32 and pred["labels_3d"].dtype == torch.long
        assert (pred["scores_3d"].diff() <= 0).all()
        got_b, got_l, got_s = _match(pred, gt_b, gt_l)
        _assert_boxes_close(got_b, gt_b)
        assert got_l.tolist() == gt_l.tolist()
        assert (got_s > 0.99).all()
        assert (pred["boxes_3d"][:, 6] >= -math.pi).all() and (pred["boxes_3d"][:, 6] < math.pi).all()


def test_round_trip_without_velocity_kitti():
    head = CenterHead(8, [dict(class_names=["Car"]), dict(class_names=["Pedestrian", "Cyclist"])],
                      classes=KITTI_CLASSES, common_heads=dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2)),
                      share_conv_channel=8, head_conv=8,
                      geometry=dict(point_cloud_range=[0.0, -8.0, -3.0, 16.0, 8.0, 1.0], voxel_size=VOXEL),
                      out_size_factor=8, test_cfg=dict(score_threshold=0.99))
    boxes = torch.tensor([[3.3, 1.1, -1.0, 3.9, 1.6, 1.5, 1.9], [9.0, -4.0, -0.9, 0.8, 0.6, 1.8, -0.4],
                          [12.5, 5.5, -0.8, 1.8, 0.6, 1.7, 3.0]])
    labels = torch.tensor([0, 1, 2])
    targets = head.get_targets([boxes], [labels])
    assert targets[0]["anno_box"].shape[-1] == 8
    (pred,) = head.predict(_ideal_preds(head, targets))
    assert pred["boxes_3d"].shape == (3, 7)
    got_b, got_l, _ = _match(pred, boxes, labels)
    _assert_boxes_close(got_b, boxes)
    assert got_l.tolist() == [0, 1, 2]


def test_decode_filters_range_and_caps_post_max_size():
    head = _head(test_cfg=dict(score_threshold=0.99, post_center_limit_range=[-8, -8, -3, 0, 8, 3],
                               post_max_size=1))
    boxes, labels = _scene()
    (pred,) = head.predict(_ideal_preds(head, head.get_targets([boxes], [labels])))
    # x <= 0 keeps the truck, the cone and the second car; one box per task survives
    assert sorted(pred["labels_3d"].tolist()) == [0, 1, 9]
    assert (pred["boxes_3d"][:, 0] <= 0).all()


def test_overfit_three_boxes():
    torch.manual_seed(0)
    head = _head(in_channels=16, share_conv_channel=16, head_conv=16,
                 test_cfg=dict(score_threshold=0.3, nms_thr=0.1))
    feats = torch.randn(1, 16, 20, 20)
    boxes = [torch.tensor([[2.3, -3.1, 0.4, 4.2, 1.9, 1.6, 0.5, 2.0, 0.0],
                           [-4.4, 4.9, 0.0, 9.0, 2.7, 3.1, -2.0, 0.0, 1.0],
                           [5.5, 5.6, -0.3, 0.6, 0.7, 1.8, 1.0, 0.5, -0.5]])]
    labels = [torch.tensor([0, 1, 8])]
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(100):
        opt.zero_grad()
        losses = head.loss(head(feats), boxes, labels)
        sum(losses.values()).backward()
        opt.step()
    head.eval()
    (pred,) = head.predict(head(feats))
    assert sorted(pred["labels_3d"][:3].tolist()) == [0, 1, 8]  # the three best detections are the three boxes
    for gt, lab in zip(boxes[0], labels[0].tolist()):
        mine = pred["labels_3d"] == lab
        assert mine.any(), lab
        best = pred["boxes_3d"][mine][pred["scores_3d"][mine].argmax()]
        assert torch.linalg.vector_norm(best[:2] - gt[:2]) < 0.5, (lab, best, gt)


# ----------------------------------------------------------------- the direction classifier
DIR_HEADS = dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2), vel=(2, 2), dir=(2, 2))


def test_direction_class_and_axis_decode_round_trip_every_heading():
    head = _head(common_heads=DIR_HEADS)
    yaw = torch.linspace(-math.pi, math.pi, 721, dtype=torch.float64)[:-1] + 0.001  # off the exact boundaries
    d = head.direction_class(yaw)
    # by hand: dir_offset pi/4, so class 0 is the half-turn [-pi/4, 3pi/4)
    want = ~((yaw >= -math.pi / 4) & (yaw < 3 * math.pi / 4))
    assert torch.equal(d.bool(), want)
    rot = torch.stack([torch.sin(2 * yaw), torch.cos(2 * yaw)], -1)
    logits = torch.nn.functional.one_hot(d, 2).double()
    got = head.decode_yaw(rot, logits)[..., 0]
    err = torch.remainder(got - yaw + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-9
    # a box and its reverse share the axis code and differ only in the direction class
    rev = torch.remainder(yaw + 2 * math.pi, 2 * math.pi) - math.pi  # yaw + pi, wrapped
    assert torch.allclose(torch.sin(2 * rev), rot[:, 0], atol=1e-9)
    assert torch.equal(head.direction_class(rev), 1 - d)


def test_direction_head_targets_loss_and_round_trip():
    head = _head(common_heads=DIR_HEADS, test_cfg=dict(score_threshold=0.99))
    boxes, labels = _scene()
    reverse = boxes.clone()
    reverse[:, 6] = torch.remainder(reverse[:, 6] + 2 * math.pi, 2 * math.pi) - math.pi  # the same boxes, reversed
    t, t_rev = head.get_targets([boxes], [labels]), head.get_targets([reverse], [labels])
    for a, b in zip(t, t_rev):
        torch.testing.assert_close(a["anno_box"], b["anno_box"], atol=1e-5, rtol=0)  # float32: L1 sees none
        m = a["mask"]
        assert torch.equal(a["dir"][m], 1 - b["dir"][m])
    preds = _ideal_preds(head, t)
    for p, tg in zip(preds, t):  # a perfect direction classifier: +-10 logits at the target cells
        b_n, _, ny, nx = p["heatmap"].shape
        dir_map = torch.zeros(b_n, 2, ny * nx)
        m = tg["mask"][0]
        dir_map[0, :, tg["ind"][0][m]] = 20 * torch.nn.functional.one_hot(tg["dir"][0][m], 2).T.float() - 10
        p["dir"] = dir_map.view(b_n, 2, ny, nx)
    losses = head.loss(preds, [boxes], [labels])
    assert {f"loss_dir_task{k}" for k in range(3)} <= set(losses)
    assert all(losses[f"loss_dir_task{k}"] < 1e-6 for k in range(3))
    (pred,) = head.predict(preds)
    got_b, got_l, _ = _match(pred, boxes, labels)
    _assert_boxes_close(got_b, boxes)
    # the same prediction maps with the direction logits swapped decode every box reversed
    for p in preds:
        p["dir"] = p["dir"].flip(1)
    (flipped,) = head.predict(preds)
    got_f, _, _ = _match(flipped, boxes, labels)
    turn = torch.remainder(got_f[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(turn.abs(), torch.full_like(turn, math.pi), atol=1e-4)


# ----------------------------------------------------------------- construction and errors
def test_structure_init_and_registry():
    head = MODELS.build(dict(type="CenterHead", in_channels=[8], tasks=TASKS, share_conv_channel=8, head_conv=8,
                             out_size_factor=8), context={"geometry": GEOMETRY, "classes": CLASSES})
    assert head.classes == CLASSES and head.feature_size == (20, 20)
    # the decoding limit defaults to the geometry's BEV range grown by 8 m
    assert list(head.test_cfg["post_center_limit_range"]) == [-16, -16, -10, 16, 16, 10]
    keys = set(head.state_dict())
    assert {"shared_conv.conv.weight", "shared_conv.bn.running_mean", "task_heads.1.heatmap.0.conv.weight",
            "task_heads.1.heatmap.0.bn.weight", "task_heads.1.heatmap.1.weight", "task_heads.0.vel.1.bias"} <= keys
    assert head.task_heads[1].heatmap[1].out_channels == 3
    assert torch.allclose(head.task_heads[2].heatmap[1].bias, torch.full((2,), -2.19))
    out = head(torch.randn(1, 8, 20, 20))
    assert [sorted(o) for o in out] == [sorted(["heatmap", "reg", "height", "dim", "rot", "vel"])] * 3
    assert out[0]["dim"].shape == (1, 3, 20, 20)


def test_config_errors():
    with pytest.raises(ConfigError, match="'lorry' is not in classes"):
        _head(tasks=[dict(class_names=["lorry"])])
    with pytest.raises(ConfigError, match="is in tasks\\[0\\] and tasks\\[1\\]"):
        _head(tasks=[dict(class_names=["car"]), dict(class_names=["car"])])
    with pytest.raises(ConfigError, match="common_heads.dim"):
        _head(common_heads=dict(reg=(2, 2), height=(1, 2), dim=(2, 2), rot=(2, 2)))
    with pytest.raises(ConfigError, match="code_weights needs 10"):
        _head(train_cfg=dict(code_weights=[1.0] * 8))
    with pytest.raises(ConfigError, match="unknown train_cfg keys \\['grid_size'\\]"):
        _head(train_cfg=dict(grid_size=[1440, 1440, 40]))
    with pytest.raises(ConfigError, match="min_radius needs 3"):
        _head(test_cfg=dict(nms_type="circle", min_radius=[4, 12]))
    with pytest.raises(ConfigError, match="nms_type"):
        _head(test_cfg=dict(nms_type="soft"))
    with pytest.raises(ConfigError, match="only type='L1Loss'"):
        _head(loss_bbox=dict(type="SmoothL1Loss"))
    with pytest.raises(ConfigError, match="CenterHead needs its class list"):  # no silent nuScenes default
        _head(classes=None)
    with pytest.raises(ConfigError, match="CenterHead needs a geometry"):
        _head(geometry=None)
    with pytest.raises(ConfigError, match="a BEV stride of 3 voxels does not divide the 160 x 160"):
        _head(out_size_factor=3)


def test_data_errors():
    head = _head()
    preds = head(torch.randn(1, 8, 20, 20))
    with pytest.raises(DataError, match="the BEV map is 10 x 10"):
        head.loss(head(torch.randn(1, 8, 10, 10)), [torch.zeros(0, 9)], [torch.zeros(0, dtype=torch.long)])
    with pytest.raises(DataError, match="has label 10"):
        head.loss(preds, [torch.zeros(1, 9) + 1], [torch.tensor([10])])
    with pytest.raises(DataError, match="must be \\(M, 9\\)"):
        head.loss(preds, [torch.zeros(1, 7) + 1], [torch.tensor([0])])
    with pytest.raises(DataError, match="non-finite"):
        head.loss(preds, [torch.full((1, 9), NAN)], [torch.tensor([0])])
    # contract checks on what the calling code hands over: ValueError, not a user-data error
    with pytest.raises(ValueError, match="batch size 1") as err:
        head.loss(preds, [torch.zeros(0, 9)] * 2, [torch.zeros(0, dtype=torch.long)] * 2)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="1 box tensors but 2 label tensors") as err:
        head.get_targets([torch.zeros(0, 9)], [torch.zeros(0, dtype=torch.long)] * 2)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="expected 3 task outputs, got 2") as err:
        head.loss(preds[:2], [torch.zeros(0, 9)], [torch.zeros(0, dtype=torch.long)])
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"expected a \(B, C, Y, X\) BEV map, got shape \(8, 20, 20\)") as err:
        head(torch.randn(8, 20, 20))
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="expected one BEV map, got 2 maps"):
        head([torch.randn(1, 8, 20, 20)] * 2)


def test_boxes_whose_size_under_or_overflows_are_dropped():
    # A log-size of -200 or +200 exps to 0.0 or inf in float32 (seen on an early fine-tune: size [12.1, 0.0, 0.001]);
    # such a peak is not a box and must not reach the metrics, the others stay.
    head = _head(test_cfg=dict(score_threshold=0.99))
    boxes, labels = _scene()
    targets = head.get_targets([boxes], [labels])
    preds = _ideal_preds(head, targets)
    car = targets[0]["ind"][0][0]  # the first car's cell (task 0)
    ny, nx = preds[0]["dim"].shape[-2:]
    preds[0]["dim"][0, 1, car // nx, car % nx] = -200.0
    (pred,) = head.predict(preds)
    assert (pred["boxes_3d"][:, 3:6] > 0).all() and torch.isfinite(pred["boxes_3d"]).all()
    assert len(pred["boxes_3d"]) == len(boxes) - 1
    preds[0]["dim"][0, 1, car // nx, car % nx] = 200.0
    (pred,) = head.predict(preds)
    assert len(pred["boxes_3d"]) == len(boxes) - 1


def test_shared_branches_are_one_trunk_and_separate_final_convs():
    # Reference in float64, written out layer by layer: trunk conv-BN-ReLU, then each output's own final conv
    # on the trunk's output (the head runs the finals as one stacked conv; this checks that it is the same sum
    # and that every output reads its own slice).
    torch.manual_seed(3)
    head = _head(shared_branches=True).double().eval()
    for m in head.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 8, 20, 20, dtype=torch.float64)
    out = head(x)
    F = torch.nn.functional

    def conv_bn_relu(mod, t):
        t = F.conv2d(t, mod.conv.weight, None, padding=1)
        bn = mod.bn
        t = (t - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
        return torch.relu(t * bn.weight[:, None, None] + bn.bias[:, None, None])

    shared = conv_bn_relu(head.shared_conv, x)
    for task, preds in zip(head.task_heads, out):
        assert "trunk" in dict(task.named_children()) and len(task.trunk) == 1
        hidden = conv_bn_relu(task.trunk[0], shared)
        for name, pred in preds.items():
            last = getattr(task, name)
            assert len(last) == 1  # no hidden layer of its own
            want = F.conv2d(hidden, last[0].weight, last[0].bias, padding=1)
            assert pred.shape == want.shape and torch.allclose(pred, want, atol=1e-10), name
    # the heatmap's prior bias and the branch names survive; far fewer hidden-layer weights than separate branches
    assert torch.allclose(head.task_heads[2].heatmap[0].bias, torch.full((2,), -2.19, dtype=torch.float64))
    n_sep = sum(p.numel() for p in _head().parameters())
    assert sum(p.numel() for p in head.parameters()) < 0.5 * n_sep


def test_shared_branches_learn_and_need_equal_depths():
    torch.manual_seed(1)
    head = _head(shared_branches=True)
    boxes, labels = _gt()
    losses = head.loss(head(torch.randn(2, 8, 20, 20)), boxes, labels)
    sum(losses.values()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    for t, task in enumerate(head.task_heads):  # the trunk gets the heatmap's gradient in every task
        assert task.trunk[0].conv.weight.grad.abs().sum() > 0, t
    with pytest.raises(ConfigError, match="same num_conv"):
        _head(shared_branches=True, num_heatmap_convs=3)
