"""Rotated-box overlaps against hand-worked cases and an independent shapely polygon reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nsmae.errors import NsmaeError
from nsmae.ops import box_iou as box_iou_module
from nsmae.ops import box_iou_3d, box_iou_rotated_bev, box_overlap_bev


def _t(rows, dtype=torch.float64):
    return torch.tensor(rows, dtype=dtype)


# ----------------------------------------------------------------------------- hand-worked
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hand_worked_bev_cases(dtype):
    unit = _t([[0.0, 0.0, 1.0, 1.0, 0.0]], dtype)
    others = _t(
        [
            [0.5, 0.0, 1.0, 1.0, 0.0],  # offset by half a side: 0.5 / 1.5
            [0.0, 0.0, 1.0, 1.0, 0.0],  # identical
            [1.0, 0.0, 1.0, 1.0, 0.0],  # touching edges
            [3.0, 0.0, 1.0, 1.0, 0.0],  # disjoint
            [0.0, 0.0, 0.0, 1.0, 0.0],  # zero length
            [0.0, 0.0, 1.0, 1.0, math.pi / 4],  # same centre, 45 degrees: octagon 2(sqrt2 - 1)
            [0.0, 0.0, 1.0, 1.0, math.pi / 2],  # 90 degrees: identical footprint
            [0.5, 0.5, 1.0, 1.0, 0.0],  # corner overlap 0.25 / 1.75
        ],
        dtype,
    )
    octagon = 2 * (math.sqrt(2) - 1)
    expected = [1 / 3, 1.0, 0.0, 0.0, 0.0, octagon / (2 - octagon), 1.0, 0.25 / 1.75]
    tol = 1e-5 if dtype == torch.float64 else 1e-4
    iou = box_iou_rotated_bev(unit, others)
    assert iou.dtype == dtype and iou.shape == (1, len(expected))
    np.testing.assert_allclose(iou[0].double().numpy(), expected, atol=tol)
    inter = box_overlap_bev(unit, others, mode="intersection")
    np.testing.assert_allclose(inter[0, :2].double().numpy(), [0.5, 1.0], atol=tol)


def test_rotated_square_inside_larger_square():
    big = _t([[2.0, -1.0, 2.0, 2.0, 0.3]])
    small = _t([[2.0, -1.0, 1.0, 1.0, 0.3 + math.pi / 4]])  # diagonal sqrt(2) < 2: fully inside
    assert box_overlap_bev(big, small, mode="intersection").item() == pytest.approx(1.0, abs=1e-12)
    assert box_iou_rotated_bev(big, small).item() == pytest.approx(0.25, abs=1e-12)
    assert box_iou_rotated_bev(small, big).item() == pytest.approx(0.25, abs=1e-12)


def test_parallel_overlapping_edges_and_far_from_origin():
    # Collinear top and bottom edges, 2000 m from the origin, in float32.
    a = _t([[2000.0, 1000.0, 4.0, 2.0, 0.7]], torch.float32)
    b = a.clone()
    b[0, 0] += 1.0 * math.cos(0.7)
    b[0, 1] += 1.0 * math.sin(0.7)  # shifted 1 m along its own heading: overlap 3 x 2
    assert box_iou_rotated_bev(a, b).item() == pytest.approx(6 / 10, abs=1e-4)


def test_3d_hand_worked():
    a = _t([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    b = _t(
        [
            [1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],  # half along x: 4 / 12
            [0.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0],  # half along z: 4 / 12
            [0.0, 0.0, 2.0, 2.0, 2.0, 2.0, 0.0],  # touching in z
            [0.0, 0.0, 0.0, 2.0, 2.0, 0.0, 0.0],  # zero height
            [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, math.pi / 2],  # identical
        ]
    )
    np.testing.assert_allclose(box_iou_3d(a, b)[0].numpy(), [1 / 3, 1 / 3, 0.0, 0.0, 1.0], atol=1e-12)


def test_degenerate_boxes_give_zero_not_nan():
    zero = torch.zeros(3, 7, dtype=torch.float64)
    assert torch.equal(box_iou_3d(zero, zero), torch.zeros(3, 3, dtype=torch.float64))
    assert torch.equal(box_iou_rotated_bev(zero, zero), torch.zeros(3, 3, dtype=torch.float64))
    negative = _t([[0.0, 0.0, 0.0, -1.0, 2.0, 1.0, 0.0]])
    assert box_iou_3d(negative, negative).item() == 0.0
    assert box_iou_rotated_bev(torch.zeros(0, 5), torch.zeros(4, 5)).shape == (0, 4)
    assert box_iou_3d(torch.zeros(2, 9), torch.zeros(0, 9)).shape == (2, 0)


def test_column_layouts_agree():
    g = torch.Generator().manual_seed(0)
    boxes7 = _random_boxes(30, g)
    boxes5 = boxes7[:, [0, 1, 3, 4, 6]]
    boxes9 = torch.cat([boxes7, torch.randn(30, 2, generator=g, dtype=torch.float64)], dim=1)
    ref = box_iou_rotated_bev(boxes5, boxes5)
    assert torch.equal(box_iou_rotated_bev(boxes7, boxes9), ref)
    assert torch.equal(box_iou_rotated_bev(boxes9, boxes5), ref)


def test_bad_inputs_raise_data_error():
    with pytest.raises(ValueError, match="5 columns") as err:
        box_iou_rotated_bev(torch.zeros(2, 6), torch.zeros(2, 6))
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(ValueError, match="at least 7"):
        box_iou_3d(torch.zeros(2, 5), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="aligned"):
        box_iou_3d(torch.zeros(2, 7), torch.zeros(3, 7), aligned=True)
    with pytest.raises(ValueError, match="dtype"):
        box_iou_3d(torch.zeros(2, 7), torch.zeros(2, 7, dtype=torch.float64))
    with pytest.raises(TypeError, match="float32 or float64"):
        box_iou_3d(torch.zeros(2, 7, dtype=torch.int64), torch.zeros(2, 7, dtype=torch.int64))
    with pytest.raises(ValueError, match="mode"):
        box_overlap_bev(torch.zeros(2, 5), torch.zeros(2, 5), mode="giou")


# ----------------------------------------------------------------------------- vs shapely
def _random_boxes(n: int, g: torch.Generator, spread: float = 4.0) -> torch.Tensor:
    """(n, 7) float64 boxes crowded into a few metres so that many pairs overlap."""
    centre = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * spread
    size = 0.2 + 3.0 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    yaw = (torch.rand(n, 1, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    return torch.cat([centre, size, yaw], dim=1)


def _near_degenerate(boxes: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Copies of ``boxes``: exact, turned 90 degrees with swapped sizes, nudged by 1e-7, shifted by a side."""
    n = boxes.shape[0]
    out = boxes.clone()
    kind = torch.randint(0, 4, (n,), generator=g)
    out[kind == 1, 6] += math.pi / 2
    out[kind == 1] = out[kind == 1][:, [0, 1, 2, 4, 3, 5, 6]]  # swapped sizes: the same footprint
    out[kind == 2, :2] += 1e-7
    shift = kind == 3
    out[shift, 0] += out[shift, 3] * torch.cos(out[shift, 6])
    out[shift, 1] += out[shift, 3] * torch.sin(out[shift, 6])
    return out


def _polygons(boxes: np.ndarray):
    shapely_geometry = pytest.importorskip("shapely.geometry")
    polys = []
    for x, y, _, dx, dy, _, yaw in boxes[:, :7]:
        local = np.array([[dx, dy], [-dx, dy], [-dx, -dy], [dx, -dy]]) / 2
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        polys.append(shapely_geometry.Polygon(local @ rot.T + [x, y]))
    return polys


def _reference(boxes_a: np.ndarray, boxes_b: np.ndarray):
    """(N, M) BEV IoU, 3D IoU and BEV intersection from shapely, in float64."""
    pa, pb = _polygons(boxes_a), _polygons(boxes_b)
    bev = np.zeros((len(pa), len(pb)))
    iou3d = np.zeros_like(bev)
    inter = np.zeros_like(bev)
    for i, (p, a) in enumerate(zip(pa, boxes_a)):
        for j, (q, b) in enumerate(zip(pb, boxes_b)):
            area = p.intersection(q).area
            inter[i, j] = area
            bev[i, j] = area / (p.area + q.area - area)
            h = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
            vol = area * h
            iou3d[i, j] = vol / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - vol)
    return bev, iou3d, inter


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-5), (torch.float32, 1e-4)])
def test_random_boxes_match_shapely(dtype, tol):
    g = torch.Generator().manual_seed(1)
    boxes_a = _random_boxes(60, g)
    boxes_b = torch.cat([_random_boxes(40, g), _near_degenerate(boxes_a[:20], g)])
    bev_ref, iou3d_ref, inter_ref = _reference(boxes_a.numpy(), boxes_b.numpy())
    assert (bev_ref > 0).mean() > 0.3  # the test exercises real overlaps

    a, b = boxes_a.to(dtype), boxes_b.to(dtype)
    bev = box_iou_rotated_bev(a, b)
    iou3d = box_iou_3d(a, b)
    inter = box_overlap_bev(a, b, mode="intersection")
    assert bev.dtype == dtype and bev.shape == (60, 60)
    np.testing.assert_allclose(bev.double().numpy(), bev_ref, atol=tol, rtol=0)
    np.testing.assert_allclose(iou3d.double().numpy(), iou3d_ref, atol=tol, rtol=0)
    np.testing.assert_allclose(inter.double().numpy(), inter_ref, atol=tol * 10, rtol=tol)

    diag = box_iou_3d(a[:60], b[:60], aligned=True)
    torch.testing.assert_close(
        diag, torch.diagonal(iou3d), atol=1e-12 if dtype == torch.float64 else 1e-6, rtol=0
    )


def test_chunking_gives_the_same_result(monkeypatch):
    g = torch.Generator().manual_seed(2)
    a, b = _random_boxes(37, g), _random_boxes(23, g)
    full_bev, full_3d = box_iou_rotated_bev(a, b), box_iou_3d(a, b)
    full_aligned = box_iou_3d(a[:23], b, aligned=True)
    monkeypatch.setattr(box_iou_module, "_CHUNK_PAIRS", 5)  # 80-pair masks, 5-pair kernel calls
    assert torch.equal(box_iou_rotated_bev(a, b), full_bev)
    assert torch.equal(box_iou_3d(a, b), full_3d)
    assert torch.equal(box_iou_3d(a[:23], b, aligned=True), full_aligned)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(3)
    a, b = _random_boxes(50, g), _random_boxes(40, g)
    for dtype in (torch.float32, torch.float64):
        cpu = box_iou_3d(a.to(dtype), b.to(dtype))
        gpu = box_iou_3d(a.to(dtype).cuda(), b.to(dtype).cuda())
        assert gpu.device.type == "cuda"
        torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=0)
