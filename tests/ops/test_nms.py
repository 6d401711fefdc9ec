"""Greedy NMS (rotated BEV IoU, circle, per label) against a sequential float64 loop and hand-worked cases."""

import math

import pytest
import torch

from nsmae.errors import NsmaeError
from nsmae.ops.box_iou import box_iou_rotated_bev
from nsmae.ops.nms import batched_nms_rotated_bev, circle_nms, nms_rotated_bev


def _box(x, y, dx, dy, yaw, z=0.0, dz=1.0):
    return [x, y, z, dx, dy, dz, yaw]


def _reference(boxes, scores, suppresses, max_out=None):
    """The textbook loop: visit by descending score (stable), keep unless a kept box suppresses it."""
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    kept = []
    for i in order:
        if max_out is not None and len(kept) >= max_out:
            break
        if not any(suppresses(k, i) for k in kept):
            kept.append(i)
    return kept


def _iou64(boxes):
    b = boxes.double()

    def iou(i, j):  # one pair at a time, in float64
        return float(box_iou_rotated_bev(b[i : i + 1], b[j : j + 1])[0, 0])

    return iou


def _random_boxes(n, seed, extent=15.0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=torch.float64) * extent
    z = torch.rand(n, 1, generator=g, dtype=torch.float64)
    size = torch.rand(n, 3, generator=g, dtype=torch.float64) * 3.5 + 0.5
    yaw = (torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    scores = torch.rand(n, generator=g, dtype=torch.float64)
    return torch.cat([xy, z, size, yaw], 1).to(dtype), scores.to(dtype)


# ----------------------------------------------------------------- hand-worked cases
def test_two_shifted_squares_iou_one_third():
    # 2x2 squares 1 m apart along x: intersection 2, union 6, IoU 1/3.
    boxes = torch.tensor([_box(0, 0, 2, 2, 0), _box(1, 0, 2, 2, 0)])
    scores = torch.tensor([0.5, 0.9])
    assert nms_rotated_bev(boxes, scores, 0.3).tolist() == [1]
    assert nms_rotated_bev(boxes, scores, 0.34).tolist() == [1, 0]


def test_box_rotated_by_90_degrees():
    # A 4x2 box and the same box turned by 90 degrees share a 2x2 square: IoU 4 / (8 + 8 - 4) = 1/3.
    boxes = torch.tensor([_box(0, 0, 4, 2, 0), _box(0, 0, 4, 2, math.pi / 2)])
    scores = torch.tensor([0.9, 0.8])
    assert nms_rotated_bev(boxes, scores, 0.3).tolist() == [0]
    assert nms_rotated_bev(boxes, scores, 0.4).tolist() == [0, 1]
    # turned by 180 degrees it is the same rectangle: IoU 1, suppressed even at 0.99
    flipped = torch.tensor([_box(0, 0, 4, 2, 0), _box(0, 0, 4, 2, math.pi)])
    assert nms_rotated_bev(flipped, scores, 0.99).tolist() == [0]


def test_chain_keeps_the_box_whose_suppressor_was_suppressed():
    # a(0.9) overlaps b(0.8), b overlaps c(0.7), a does not reach c: greedy keeps a and c.
    boxes = torch.tensor([_box(0, 0, 2, 2, 0), _box(1.5, 0, 2, 2, 0), _box(3, 0, 2, 2, 0)])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert nms_rotated_bev(boxes, scores, 0.1).tolist() == [0, 2]


def test_disjoint_boxes_all_kept_in_score_order_and_max_out():
    boxes = torch.tensor([_box(0, 0, 1, 1, 0), _box(5, 0, 1, 1, 0.3), _box(0, 5, 1, 1, 1.0)])
    scores = torch.tensor([0.2, 0.7, 0.5])
    assert nms_rotated_bev(boxes, scores, 0.01).tolist() == [1, 2, 0]
    assert nms_rotated_bev(boxes, scores, 0.01, max_out=2).tolist() == [1, 2]
    assert nms_rotated_bev(boxes, scores, 0.01, max_out=0).tolist() == []
    # 5-column BEV boxes give the same answer
    assert nms_rotated_bev(boxes[:, [0, 1, 3, 4, 6]], scores, 0.01).tolist() == [1, 2, 0]


def test_ties_keep_input_order():
    boxes = torch.tensor([_box(0, 0, 2, 2, 0), _box(0, 0, 2, 2, 0)])
    assert nms_rotated_bev(boxes, torch.tensor([0.5, 0.5]), 0.5).tolist() == [0]


def test_empty_input():
    out = nms_rotated_bev(torch.zeros(0, 7), torch.zeros(0), 0.5)
    assert out.dtype == torch.long and out.numel() == 0
    assert circle_nms(torch.zeros(0, 2), torch.zeros(0), 1.0).numel() == 0
    empty = batched_nms_rotated_bev(torch.zeros(0, 7), torch.zeros(0), torch.zeros(0, dtype=torch.long), 0.5)
    assert empty.numel() == 0


def test_circle_nms_hand_worked_and_boundary():
    centres = torch.tensor([[0.0, 0.0], [3.0, 4.0], [10.0, 0.0], [10.5, 0.0]])
    scores = torch.tensor([0.9, 0.8, 0.3, 0.6])
    # distance 5 between the first two: suppressed at threshold 5 (<=), kept at 4.99
    assert circle_nms(centres, scores, 5.0).tolist() == [0, 3]
    assert circle_nms(centres, scores, 4.99).tolist() == [0, 1, 3]
    assert circle_nms(centres, scores, 0.4).tolist() == [0, 1, 3, 2]
    assert circle_nms(centres, scores, 0.4, max_out=3).tolist() == [0, 1, 3]


def test_batched_nms_keeps_overlapping_boxes_of_other_labels():
    boxes = torch.tensor([_box(0, 0, 2, 2, 0), _box(0.2, 0, 2, 2, 0), _box(0.1, 0, 2, 2, 0.1)])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert batched_nms_rotated_bev(boxes, scores, torch.tensor([0, 1, 0]), 0.5).tolist() == [0, 1]
    assert batched_nms_rotated_bev(boxes, scores, torch.tensor([0, 0, 0]), 0.5).tolist() == [0]
    assert batched_nms_rotated_bev(boxes, scores, torch.tensor([3, 7, 5]), 0.5).tolist() == [0, 1, 2]


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="scores must have shape") as err:
        nms_rotated_bev(torch.zeros(3, 7), torch.zeros(2), 0.5)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match="5 columns"):
        nms_rotated_bev(torch.zeros(3, 6), torch.zeros(3), 0.5)
    with pytest.raises(ValueError, match="max_out"):
        circle_nms(torch.zeros(3, 2), torch.zeros(3), 1.0, max_out=-1)
    with pytest.raises(TypeError, match="labels must be an integer"):
        batched_nms_rotated_bev(torch.zeros(3, 7), torch.zeros(3), torch.zeros(3), 0.5)


# ----------------------------------------------------------------- against the sequential loop
@pytest.mark.parametrize("seed,thr", [(0, 0.1), (1, 0.3), (2, 0.5), (3, 0.0)])
def test_rotated_nms_matches_sequential_loop(seed, thr):
    boxes, scores = _random_boxes(120, seed)
    iou = _iou64(boxes)
    ref = _reference(boxes, scores, lambda k, i: iou(k, i) > thr)
    assert nms_rotated_bev(boxes, scores, thr).tolist() == ref
    assert nms_rotated_bev(boxes, scores, thr, max_out=7).tolist() == ref[:7]
    # float32 input, same set (no pair of these seeds sits within float32 rounding of the threshold)
    assert nms_rotated_bev(boxes.float(), scores.float(), thr).tolist() == ref


@pytest.mark.parametrize("seed,thr", [(4, 1.0), (5, 2.5)])
def test_circle_nms_matches_sequential_loop(seed, thr):
    boxes, scores = _random_boxes(150, seed)
    xy = boxes[:, :2]

    def near(k, i):
        return float(((xy[k] - xy[i]) ** 2).sum()) <= thr**2

    ref = _reference(boxes, scores, near)
    assert circle_nms(xy, scores, thr).tolist() == ref
    assert circle_nms(boxes, scores, thr, max_out=5).tolist() == ref[:5]


@pytest.mark.parametrize("seed", [6, 7])
def test_batched_nms_matches_per_label_loop(seed):
    boxes, scores = _random_boxes(120, seed, extent=10.0)
    labels = torch.randint(0, 3, (120,), generator=torch.Generator().manual_seed(seed))
    iou = _iou64(boxes)
    ref = _reference(boxes, scores, lambda k, i: labels[k] == labels[i] and iou(k, i) > 0.2)
    assert batched_nms_rotated_bev(boxes, scores, labels, 0.2).tolist() == ref
    assert batched_nms_rotated_bev(boxes.float(), scores.float(), labels, 0.2, max_out=10).tolist() == ref[:10]
