"""Tests of nsmae.evaluation.bev_seg against hand-counted pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nsmae.errors import ConfigError, DataError
from nsmae.evaluation.bev_seg import MAP_CLASSES, BEVSegMetric, bev_seg_counts, summarize_bev_seg
from nsmae.registry import METRICS
from nsmae.structures import Geometry

#: BEVFusion's nuScenes grid and its map grid: [-50, 50] m at 0.5 m, 200 x 200 cells.
NUSCENES_GEOMETRY = Geometry([-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], [0.075, 0.075, 0.2],
                             map_range=[-50.0, -50.0, 50.0, 50.0], map_resolution=0.5)


def test_counts_by_hand():
    # One class, four pixels: probabilities 0.9, 0.5, 0.4, 0.1 against GT 1, 1, 0, 1.
    pred = np.array([[[0.9, 0.5], [0.4, 0.1]]], np.float32)
    gt = np.array([[[1, 1], [0, 1]]], np.uint8)
    tp, fp, fn = bev_seg_counts(pred, gt, thresholds=(0.35, 0.5, 0.6))
    # >= 0.35: predicted 0.9, 0.5, 0.4 -> TP 2, FP 1, FN 1. >= 0.5: 0.9, 0.5 -> TP 2, FP 0, FN 1.
    # >= 0.6: 0.9 -> TP 1, FP 0, FN 2.
    np.testing.assert_array_equal(tp, [[2, 2, 1]])
    np.testing.assert_array_equal(fp, [[1, 0, 0]])
    np.testing.assert_array_equal(fn, [[1, 1, 2]])
    assert tp.dtype == np.int64


def test_threshold_compared_in_float32_like_bevfusion():
    # 0.35 in float32 is 0.3499999940...; a float32 prediction of 0.35 is positive at threshold 0.35.
    tp, _, _ = bev_seg_counts(np.full((1, 1, 1), 0.35, np.float32), np.ones((1, 1, 1)), thresholds=(0.35,))
    assert tp[0, 0] == 1


def test_validity_mask_and_batch_axis():
    pred = torch.tensor([[[[0.9, 0.9], [0.1, 0.1]]], [[[0.9, 0.1], [0.9, 0.1]]]])  # (B=2, C=1, 2, 2)
    gt = torch.tensor([[[[1, 0], [1, 0]]], [[[1, 1], [0, 0]]]])
    valid = torch.tensor([[[1, 1], [1, 1]], [[1, 0], [1, 1]]])  # (B, Y, X): sample 1 ignores pixel (0, 1)
    tp, fp, fn = bev_seg_counts(pred, gt, thresholds=(0.5,), valid=valid)
    # Sample 0: TP (0,0), FP (0,1), FN (1,0). Sample 1 without (0,1): TP (0,0), FP (1,0).
    assert (tp[0, 0], fp[0, 0], fn[0, 0]) == (2, 2, 1)
    with pytest.raises(DataError, match="validity mask"):
        bev_seg_counts(pred, gt, thresholds=(0.5,), valid=valid[:, :1])
    with pytest.raises(DataError, match="same shape"):
        bev_seg_counts(pred, gt[:1], thresholds=(0.5,))


def test_summary_best_threshold_and_means():
    tp = np.array([[8, 6], [1, 3]])
    fp = np.array([[2, 0], [0, 0]])
    fn = np.array([[0, 2], [3, 1]])
    out = summarize_bev_seg(tp, fp, fn, thresholds=(0.4, 0.5), classes=("a", "b"))
    assert out["a/IoU"] == pytest.approx(0.8) and out["a/best_threshold"] == 0.4
    assert out["a/IoU@0.5"] == pytest.approx(0.75)
    assert out["b/IoU"] == pytest.approx(0.75) and out["b/best_threshold"] == 0.5
    assert out["b/IoU@0.5"] == pytest.approx(0.75)
    assert out["mIoU"] == pytest.approx((0.8 + 0.75) / 2)
    assert out["mIoU@0.5"] == pytest.approx(0.75)
    with pytest.raises(ConfigError, match="0.5"):
        summarize_bev_seg(tp, fp, fn, thresholds=(0.4, 0.6), classes=("a", "b"))


def test_metric_accumulates_over_batches_not_per_sample():
    geometry = dict(point_cloud_range=[-1, -1, -1, 1, 1, 1], voxel_size=[1, 1, 1], map_resolution=1.0)
    metric = METRICS.build({"type": "BEVSegMetric", "prefix": "val/"}, context={"geometry": geometry})
    assert isinstance(metric, BEVSegMetric) and metric.grid_size == (2, 2)
    c = len(MAP_CLASSES)
    # Batch 1: drivable_area all predicted 0.9, GT all 1 -> 4 TP. Batch 2: predicted 0.9 on 1 pixel of 4 GT
    # pixels -> 1 TP, 3 FN. Dataset IoU 5 / 8 (the mean of per-sample IoUs would be (1 + 0.25) / 2).
    gt = torch.zeros(1, c, 2, 2)
    gt[:, 0] = 1
    p1 = torch.zeros(c, 2, 2)
    p1[0] = 0.9
    p2 = torch.zeros(c, 2, 2)
    p2[0, 0, 0] = 0.9
    metric.process({"gt_masks_bev": gt}, [{"masks_bev": p1}])
    metric.process({"gt_masks_bev": gt.numpy()}, [{"masks_bev": p2.numpy()}])
    out = metric.evaluate()
    assert out["val/drivable_area/IoU"] == pytest.approx(5 / 8)
    assert out["val/drivable_area/IoU@0.5"] == pytest.approx(5 / 8)
    assert out["val/walkway/IoU"] == 0.0  # never present, never predicted
    assert out["val/mIoU"] == pytest.approx(5 / 8 / c)
    assert set(out) >= {"val/mIoU@0.5", "val/divider/best_threshold"}


def test_metric_checks_shapes_and_keys():
    metric = BEVSegMetric(geometry=NUSCENES_GEOMETRY)
    assert metric.grid_size == (200, 200) and metric.map_classes == MAP_CLASSES
    gt = torch.zeros(1, 6, 200, 200)
    with pytest.raises(DataError, match=r"shape \(6, 100, 100\); expected \(C, Y, X\) = \(6, 200, 200\)"):
        metric.process({"gt_masks_bev": gt}, [{"masks_bev": torch.zeros(6, 100, 100)}])
    unchecked = BEVSegMetric()  # no geometry: no grid of its own, the GT and the prediction must still agree
    assert unchecked.grid_size is None
    with pytest.raises(DataError, match="same shape"):
        unchecked.process({"gt_masks_bev": gt}, [{"masks_bev": torch.zeros(6, 100, 100)}])
    with pytest.raises(DataError, match="masks_bev"):
        metric.process({"gt_masks_bev": gt}, [{}])
    with pytest.raises(ConfigError):
        BEVSegMetric(thresholds=(0.4,))
