"""TransFusionHead: box coder, query initialisation, Hungarian targets, losses, gradients, predict, overfit.

Grid of every test: point_cloud_range x, y in [-8, 8) m, 0.25 m voxels, out_size_factor 4 -> 1 m cells,
a 16 x 16 BEV map; cell (row j, column i) covers x in [-8 + i, -7 + i), y in [-8 + j, -7 + j).
"""

import math

import pytest
import torch

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.heads.transfusion_head import TransFusionBBoxCoder, TransFusionHead, focal_match_cost
from nsmae.registry import MODELS
from nsmae.structures import Geometry

PCR = [-8.0, -8.0, -3.0, 8.0, 8.0, 1.0]
VOXEL = [0.25, 0.25, 0.2]
GEOMETRY = Geometry(PCR, VOXEL)
NAN = float("nan")


def tiny_head(**kw):
    cfg = dict(in_channels=8, classes=("car", "truck", "bus"), geometry=GEOMETRY, out_size_factor=4,
               hidden_channel=16, num_proposals=12, num_heads=2, ffn_channel=32, head_conv=16, dropout=0.0)
    cfg.update(kw)
    return TransFusionHead(**cfg)


def test_coder_round_trip_and_hand_values():
    coder = TransFusionBBoxCoder(PCR, VOXEL, 4, with_velocity=True)
    g = torch.Generator().manual_seed(0)
    n = 50
    boxes = torch.cat([torch.rand(n, 3, generator=g, dtype=torch.float64) * 16 - 8,
                       torch.rand(n, 3, generator=g, dtype=torch.float64) * 5 + 0.1,
                       (torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1) * (math.pi - 1e-3),
                       torch.randn(n, 2, generator=g, dtype=torch.float64)], dim=1)
    code = coder.encode(boxes)
    assert code.shape == (n, 10)
    c = code.T[None]  # (1, 10, n)
    back = coder.decode(c[:, 0:2], c[:, 2:3], c[:, 3:6], c[:, 6:8], c[:, 8:10])[0]
    torch.testing.assert_close(back, boxes, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="with_velocity=True needs the vel predictions") as err:
        coder.decode(c[:, 0:2], c[:, 2:3], c[:, 3:6], c[:, 6:8])
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    # Hand: x = 2.3 m is 10.3 cells from x_min = -8 at 1 m cells; y = -1.6 -> 6.4; sizes in log; yaw as (sin, cos).
    one = coder.encode(torch.tensor([[2.3, -1.6, -0.5, 4.0, 2.0, 1.5, math.pi / 2, 1.0, -2.0]], dtype=torch.float64))
    expected = [10.3, 6.4, -0.5, math.log(4.0), math.log(2.0), math.log(1.5), 1.0, 0.0, 1.0, -2.0]
    torch.testing.assert_close(one[0], torch.tensor(expected, dtype=torch.float64), atol=1e-12, rtol=0)
    # yaw = pi decodes to -pi (nsmae wraps to [-pi, pi)).
    yaw = coder.decode(torch.zeros(1, 2, 1), torch.zeros(1, 1, 1), torch.zeros(1, 3, 1),
                       torch.tensor([[[0.0], [-1.0]]]), torch.zeros(1, 2, 1))[0, 0, 6]
    assert yaw.item() == pytest.approx(-math.pi)


def test_ideal_heatmap_puts_proposals_on_the_gt_centres():
    head = tiny_head(classes=("car", "truck", "pedestrian"), num_proposals=3)
    # car at (2.3, -1.6): column floor(10.3) = 10, row floor(6.4) = 6; truck at (-4.7, 3.2): column 3, row 11.
    boxes = torch.tensor([[2.3, -1.6, 0.0, 4.0, 2.0, 1.5, 0.3], [-4.7, 3.2, 0.0, 5.0, 2.5, 2.0, 1.0]])
    heat = head.dense_heatmap_target(boxes, torch.tensor([0, 1]))  # exact CenterPoint Gaussians, peaks 1
    prop = head.select_proposals(heat[None])
    assert prop["labels"][0, :2].tolist() == [0, 1]
    assert prop["index"][0, :2].tolist() == [6 * 16 + 10, 11 * 16 + 3]
    torch.testing.assert_close(prop["pos"][0, :2], torch.tensor([[10.5, 6.5], [3.5, 11.5]]))
    assert prop["heatmap_score"][0, 0, 0].item() == 1.0 and prop["heatmap_score"][0, 1, 1].item() == 1.0
    # The 3x3 local-max filter removed the Gaussians' shoulders: the third proposal scores 0.
    assert prop["heatmap_score"][0, prop["labels"][0, 2], 2].item() == 0.0
    # Pedestrians are exempt (every cell kept): a pedestrian at (0.5, 0.5) (column 8, row 8) with radius
    # min_radius = 2 (sigma 5/6) gives proposals at its peak and then at a 4-neighbour, exp(-1 / (2 sigma^2)).
    ped = head.dense_heatmap_target(torch.tensor([[0.5, 0.5, 0.0, 0.6, 0.6, 1.7, 0.0]]), torch.tensor([2]))
    prop = head.select_proposals(ped[None])
    assert prop["labels"][0].tolist() == [2, 2, 2]
    assert prop["index"][0, 0].item() == 8 * 16 + 8
    assert prop["heatmap_score"][0, 2, 1].item() == pytest.approx(math.exp(-1 / (2 * (5 / 6) ** 2)), rel=1e-6)
    assert prop["index"][0, 1].item() in {7 * 16 + 8, 9 * 16 + 8, 8 * 16 + 7, 8 * 16 + 9}


def _hand_preds(head, centers_m, z=10.0):
    """Preds of one sample whose proposals are 1 m cubes at ``centers_m`` (z = 10 m: no IoU), logits 0."""
    c = torch.tensor(centers_m, dtype=torch.float32)
    p = c.shape[0]
    layer = {"center": torch.stack([c[:, 0] + 8.0, c[:, 1] + 8.0])[None],  # cells = metres + 8 here
             "height": torch.full((1, 1, p), z), "dim": torch.zeros(1, 3, p),
             "rot": torch.stack([torch.zeros(p), torch.ones(p)])[None], "vel": torch.zeros(1, 2, p),
             "heatmap": torch.zeros(1, head.num_classes, p)}
    return {"dense_heatmap": torch.zeros(1, head.num_classes, 16, 16), "layers": [layer],
            "query_labels": torch.zeros(1, p, dtype=torch.long),
            "query_heatmap_score": torch.ones(1, head.num_classes, p)}


def test_hungarian_targets_hand_worked():
    head = tiny_head()
    # 2 GT at (0, 0) and (4, 0); 3 proposals at x = -3, 2.5, 9 (y = 0). With equal class logits the class cost
    # is the same for every proposal and no IoU (proposals at z = 10 m), so the cost is 0.25 * L1 / 16 m:
    # (p0, p1): 3 + 1.5 = 4.5 m  < (p1, p2): 2.5 + 5 = 7.5  < (p0, p2): 3 + 5 = 8  < the rest.
    # GT 0's nearest proposal is p1 (2.5 m) but the optimum gives it p0 and p1 to GT 1; p2 is background.
    preds = _hand_preds(head, [[-3.0, 0.0], [2.5, 0.0], [9.0, 0.0]])
    gt = torch.tensor([[0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.5, 1.0, -1.0],
                       [4.0, 0.0, -0.5, 1.0, 0.8, 1.7, -0.5, NAN, NAN]])
    labels = torch.tensor([2, 0])
    boxes = head.decode_layer(preds["layers"][0])[0]
    assigned, ious = head.assign(boxes, preds["layers"][0]["heatmap"][0].T, gt, labels)
    assert assigned.tolist() == [0, 1, -1]
    assert ious.tolist() == [0.0, 0.0, 0.0]
    t = head.get_targets(preds, [gt], [labels])
    assert t["labels"][0][0].tolist() == [2, 0, 3]  # 3 = background (num_classes)
    assert t["num_pos"] == [2]
    enc0 = [8.0, 8.0, -1.0, math.log(4.0), math.log(2.0), math.log(1.5), math.sin(0.5), math.cos(0.5), 1.0, -1.0]
    enc1 = [12.0, 8.0, -0.5, 0.0, math.log(0.8), math.log(1.7), math.sin(-0.5), math.cos(-0.5), 0.0, 0.0]
    expected = torch.tensor([enc0, enc1, [0.0] * 10])
    torch.testing.assert_close(t["bbox_targets"][0][0], expected, atol=1e-6, rtol=0)
    weights = torch.tensor([[1.0] * 10, [1.0] * 8 + [0.0, 0.0], [0.0] * 10])  # NaN velocity: no velocity loss
    torch.testing.assert_close(t["bbox_weights"][0][0], weights)
    # The loss: L1 of the matched codes with code weights (velocity 0.2) over 2 positives, times 0.25.
    losses = head.loss(preds, [gt], [labels])
    pred_codes = torch.cat([preds["layers"][0][k] for k in ("center", "height", "dim", "rot", "vel")], 1)[0].T
    cw = torch.tensor([1.0] * 8 + [0.2, 0.2])
    ref = 0.25 * ((pred_codes.double() - expected.double()).abs() * weights.double() * cw.double()).sum() / 2
    assert losses["loss_bbox"].item() == pytest.approx(ref.item(), rel=1e-6)
    assert all(torch.isfinite(v) for v in losses.values())
    # mmdet's FocalLossCost at logit 0 (p = 0.5, alpha 0.25, gamma 2): -log(0.5) 0.25^2 - (-log(0.5)) 0.75 0.25.
    fc = focal_match_cost(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([1]))
    assert fc.item() == pytest.approx(math.log(2) * (0.0625 - 0.1875), rel=1e-9)


def test_every_parameter_gets_a_grad_and_registry_build():
    torch.manual_seed(0)
    head = MODELS.build(dict(type="TransFusionHead", in_channels=8, classes=["car", "truck", "bus"],
                             out_size_factor=4, hidden_channel=16, num_proposals=10, num_heads=2, ffn_channel=32,
                             head_conv=16, num_decoder_layers=2),
                        context={"geometry": dict(point_cloud_range=PCR, voxel_size=VOXEL), "classes": ("x",)})
    assert isinstance(head, TransFusionHead)
    assert head.classes == ("car", "truck", "bus")  # the dict's own classes win over the context's
    assert (head.grid_y, head.grid_x) == (16, 16)
    assert list(head.test_cfg["post_center_range"]) == [-16, -16, -10, 16, 16, 10]  # BEV range + 8 m
    preds = head(torch.randn(2, 8, 16, 16))
    gt = [torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0],
                        [-3.0, -4.0, 0.0, 1.0, 1.0, 1.0, 1.0, NAN, NAN]]),
          torch.tensor([[5.0, 5.0, -1.0, 2.0, 2.0, 2.0, -2.0, 0.0, 0.5]])]
    losses = head.loss(preds, gt, [torch.tensor([0, 2]), torch.tensor([1])])
    assert set(losses) == {"loss_heatmap", "loss_cls", "loss_bbox", "loss_cls_layer0", "loss_bbox_layer0"}
    sum(losses.values()).backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []


def test_zero_gt_is_finite_and_ignored_labels():
    torch.manual_seed(1)
    head = tiny_head()
    preds = head(torch.randn(2, 8, 16, 16))
    empty = [torch.zeros(0, 9), torch.zeros(0, 9)]
    losses = head.loss(preds, empty, [torch.zeros(0, dtype=torch.long)] * 2)
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_bbox"].item() == 0.0 and losses["loss_heatmap"].item() > 0
    sum(losses.values()).backward()
    # One sample empty, one with a box and an ignored (label -1) box.
    preds = head(torch.randn(2, 8, 16, 16))
    gt = [torch.zeros(0, 9), torch.tensor([[1.0, 1.0, 0.0, 2.0, 1.0, 1.0, 0.0, 0.0, 0.0]] * 2)]
    t = head.get_targets(preds, gt, [torch.zeros(0, dtype=torch.long), torch.tensor([1, -1])])
    assert t["num_pos"] == [1]
    assert t["heatmap"][0].sum().item() == 0.0 and t["heatmap"][1, 1].max().item() == 1.0
    assert t["heatmap"][1, 0].sum().item() == 0.0


def test_predict_scores_and_filters():
    head = tiny_head(test_cfg=dict(score_threshold=0.1, post_center_range=[-8.0, -8.0, -3.0, 8.0, 8.0, 1.0]))
    preds = _hand_preds(head, [[0.0, 0.0], [2.0, 3.0], [9.5, 0.0], [-1.0, -1.0]], z=0.0)
    logits = torch.tensor([[2.0, -1.0, 0.0], [0.0, 3.0, 0.0], [5.0, 5.0, 5.0], [-4.0, -4.0, -4.0]])
    preds["layers"][0]["heatmap"] = logits.T[None]
    preds["query_labels"] = torch.tensor([[0, 1, 0, 2]])
    preds["query_heatmap_score"] = torch.tensor([[[0.8, 0.0, 0.9, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.7]]])
    out = head.predict(preds)
    assert len(out) == 1
    # Query 0: sigmoid(2) * 0.8 (car); query 1: sigmoid(3) * 0.5 (truck); query 2 is at x = 9.5 m, outside
    # post_center_range; query 3: sigmoid(-4) * 0.7 = 0.0126 < 0.1.
    s = torch.sigmoid(torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(out[0]["scores_3d"], torch.stack([s[0] * 0.8, s[1] * 0.5]))
    assert out[0]["labels_3d"].tolist() == [0, 1] and out[0]["labels_3d"].dtype == torch.long
    torch.testing.assert_close(out[0]["boxes_3d"][:, :2], torch.tensor([[0.0, 0.0], [2.0, 3.0]]))
    assert out[0]["boxes_3d"].shape == (2, 9)


@pytest.mark.parametrize("nms", [dict(type="rotated", iou_threshold=0.2), dict(type="circle", dist_threshold=1.0)])
def test_optional_nms_per_class(nms):
    pytest.importorskip("nsmae.ops.nms")
    head = tiny_head(test_cfg=dict(score_threshold=None, nms=nms))
    # Queries 0 and 1: cars 0.3 m apart (1 m cubes, BEV IoU 0.7 / 1.3 = 0.54); query 2: a truck on top of them;
    # query 3: a car 5 m away. Per-class NMS drops query 1 (the lower-scored car of the pair) only.
    preds = _hand_preds(head, [[0.0, 0.0], [0.3, 0.0], [0.1, 0.0], [5.0, 0.0]], z=0.0)
    preds["layers"][0]["heatmap"] = torch.zeros(1, 3, 4)
    preds["query_labels"] = torch.tensor([[0, 0, 1, 0]])
    preds["query_heatmap_score"] = torch.tensor([[[0.9, 0.8, 0.0, 0.4], [0.0, 0.0, 0.6, 0.0], [0.0] * 4]])
    out = head.predict(preds)[0]
    torch.testing.assert_close(out["scores_3d"], torch.tensor([0.45, 0.3, 0.2]))
    assert out["labels_3d"].tolist() == [0, 1, 0]
    torch.testing.assert_close(out["boxes_3d"][:, 0], torch.tensor([0.0, 0.1, 5.0]))


def test_without_velocity_kitti_boxes():
    head = tiny_head(classes=("Car", "Pedestrian", "Cyclist"),
                     common_heads=dict(center=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2)))
    preds = head(torch.randn(1, 8, 16, 16))
    losses = head.loss(preds, [torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]])], [torch.tensor([0])])
    assert all(torch.isfinite(v) for v in losses.values())
    head.eval()
    assert head.predict(head(torch.randn(1, 8, 16, 16)))[0]["boxes_3d"].shape[1] == 7


def test_bad_input_errors():
    with pytest.raises(ConfigError, match=r"along x .*\[-8, 8\) is 53.3333 cells of 0.3, not a whole number; use a "
                                          r"max of 7.9 or 8.2"):
        tiny_head(geometry=dict(point_cloud_range=PCR, voxel_size=[0.3, 0.3, 0.2]))
    with pytest.raises(ConfigError, match="TransFusionHead needs its class list"):  # no silent nuScenes default
        tiny_head(classes=None)
    with pytest.raises(ConfigError, match="TransFusionHead needs a geometry"):
        tiny_head(geometry=None)
    with pytest.raises(ConfigError, match="unknown train_cfg keys"):
        tiny_head(train_cfg=dict(gausian_overlap=0.1))
    with pytest.raises(ConfigError, match="test_cfg.nms"):
        tiny_head(test_cfg=dict(nms=dict(type="rotated", dist_threshold=1.0)))
    with pytest.raises(ConfigError, match="code_weights"):
        tiny_head(train_cfg=dict(code_weights=[1.0] * 8))
    head = tiny_head()
    with pytest.raises(DataError, match=r"expected a \(B, 8, 16, 16\) BEV map"):
        head(torch.randn(1, 8, 16, 12))
    preds = head(torch.randn(1, 8, 16, 16))
    box = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3, 0.0, 0.0]])
    with pytest.raises(DataError, match="not an index"):
        head.loss(preds, [box], [torch.tensor([3])])
    with pytest.raises(DataError, match="non-positive size"):
        head.loss(preds, [box * torch.tensor([1, 1, 1, 0, 1, 1, 1, 1, 1.0])], [torch.tensor([0])])
    with pytest.raises(DataError, match=r"expected gt_bboxes_3d \(M, 9\)"):
        head.loss(preds, [box[:, :7]], [torch.tensor([0])])
    # contract checks on what the calling code hands over: ValueError, not a user-data error
    with pytest.raises(ValueError, match="1 samples predicted but 2 gt_bboxes_3d and 2 gt_labels_3d") as err:
        head.loss(preds, [box] * 2, [torch.tensor([0])] * 2)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="expected one BEV map, got a list of 2") as err:
        head([torch.randn(1, 8, 16, 16)] * 2)
    assert not isinstance(err.value, NsmaeError)


def test_overfit_recovers_three_boxes():
    torch.manual_seed(0)
    head = tiny_head()
    x = torch.randn(1, 8, 16, 16)
    gt = torch.tensor([[2.3, -1.6, -0.5, 4.2, 1.9, 1.6, 0.4, 1.0, -0.5],
                       [-4.7, 3.2, -0.8, 2.0, 1.0, 1.5, -2.0, NAN, NAN],
                       [5.1, 5.6, -0.2, 6.0, 2.5, 3.0, 1.2, 0.0, 0.0]])
    labels = torch.tensor([0, 1, 2])
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(150):
        losses = head.loss(head(x), [gt], [labels])
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    head.eval()
    out = head.predict(head(x))[0]
    top = out["scores_3d"].argsort(descending=True)[:3]
    boxes, found = out["boxes_3d"][top], out["labels_3d"][top]
    assert sorted(found.tolist()) == [0, 1, 2]
    for k in range(3):
        g = gt[labels == found[k]][0]
        assert (boxes[k, :2] - g[:2]).norm().item() < 0.5
        assert abs(boxes[k, 2] - g[2]).item() < 0.5
    assert out["scores_3d"][top].min() > 5 * out["scores_3d"].sort(descending=True).values[3]
