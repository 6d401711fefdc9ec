"""multimodal_collate: layouts, batch indices in voxel coordinates, lists for variable sizes, partial maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nsmae.datasets.collate import multimodal_collate
from nsmae.errors import DataError
from nsmae.pipelines import Voxelize
from nsmae.registry import FUNCTIONS


def _item(i, n_pts, with_map=True):
    rng = np.random.default_rng(i)
    pts = rng.uniform(-4, 4, (n_pts, 4)).astype(np.float32)
    it = {"sample_idx": i, "sample_token": f"t{i}", "img": rng.uniform(0, 1, (2, 4, 6, 3)).astype(np.float32),
          "cam_intrinsic": np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)) * (i + 1),
          "lidar_aug_matrix": np.eye(4, dtype=np.float32), "points": pts,
          "gt_bboxes_3d": np.zeros((i + 1, 9), np.float32), "gt_labels_3d": np.arange(i + 1),
          "gt_names": np.array(["car"] * (i + 1), dtype=object),
          "depth_per_target": np.full((2, 2, 3), float(i), np.float32), "depth_per_valid": np.ones((2, 2, 3), bool),
          "img_norm_mean": np.zeros(3, np.float32), "num_nonfinite_points": i}
    if with_map:
        it["gt_masks_bev"] = np.full((6, 5, 5), 1, np.uint8)
    return Voxelize(dict(point_cloud_range=[-4, -4, -4, 4, 4, 4], voxel_size=[1.0, 1.0, 1.0]), 3)(it)


def test_layouts_and_voxel_batch_index():
    items = [_item(0, 50), _item(1, 80)]
    b = FUNCTIONS.get("multimodal_collate")(items)
    assert b["img"].shape == (2, 2, 3, 4, 6)
    np.testing.assert_array_equal(b["img"][1, 0, 2].numpy(), items[1]["img"][0, :, :, 2])  # (B, N, 3, H, W)
    assert b["cam_intrinsic"].shape == (2, 2, 4, 4) and b["cam_intrinsic"][1, 0, 0, 0] == 2
    assert isinstance(b["points"], list) and [p.shape[0] for p in b["points"]] == [50, 80]
    assert [x.shape[0] for x in b["gt_bboxes_3d"]] == [1, 2] and b["gt_labels_3d"][1].tolist() == [0, 1]
    v0, v1 = len(items[0]["voxels"]), len(items[1]["voxels"])
    assert b["voxels"].shape == (v0 + v1, 3, 4) and b["num_points"].shape == (v0 + v1,)
    c = b["voxel_coords"]
    assert c.shape == (v0 + v1, 4) and c.dtype == torch.long
    assert (c[:v0, 0] == 0).all() and (c[v0:, 0] == 1).all()
    assert torch.equal(c[v0:, 1:], items[1]["voxel_coords"])  # (b, z, y, x)
    assert b["depth_per_target"].shape == (2, 2, 2, 3) and b["depth_per_valid"].dtype == torch.bool
    assert b["gt_masks_bev"].shape == (2, 6, 5, 5) and "gt_masks_bev_valid" not in b
    assert b["sample_idx"].tolist() == [0, 1] and b["sample_token"] == ["t0", "t1"]
    assert b["num_nonfinite_points"].tolist() == [0, 1] and len(b["gt_names"]) == 2


def test_partial_maps_and_mismatches():
    b = multimodal_collate([_item(0, 10), _item(1, 10, with_map=False)])
    assert b["gt_masks_bev"].shape == (2, 6, 5, 5) and b["gt_masks_bev_valid"].tolist() == [True, False]
    assert b["gt_masks_bev"][1].sum() == 0
    assert "gt_masks_bev" not in multimodal_collate([_item(0, 10, with_map=False)])
    other = _item(1, 10)
    other["depth_per_target"] = np.zeros((2, 3, 3), np.float32)
    with pytest.raises(DataError, match=r"'depth_per_target' must have one shape across the batch"):
        multimodal_collate([_item(0, 10), other])
    del other["points"]
    with pytest.raises(DataError, match="items of one batch have different keys"):
        multimodal_collate([_item(0, 10), other])
