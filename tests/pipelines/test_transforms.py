"""Augmentations keep every modality consistent: re-projecting the augmented points with the recorded
matrices lands on the same image content, boxes still hold their points, map cells follow the points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsmae.errors import ConfigError
from nsmae.pipelines import (
    Compose,
    GlobalRotScaleTrans,
    ImageAug3D,
    LoadMapMasks,
    MakeDepthTargets,
    NormalizeImages,
    ObjectNameFilter,
    ObjectRangeFilter,
    PointsRangeFilter,
    RandomFlip3D,
)
from nsmae.pipelines.transforms_3d import apply_lidar_transform
from nsmae.structures import Geometry

H, W = 96, 160
K4 = np.array([[100.0, 0, 79.5, 0], [0, 100.0, 47.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _cam2lidar(yaw):
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera axes in lidar coordinates
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ base
    m[:3, 3] = [0.2, 0.0, 0.1]
    return m


def _project64(xyz, lidar2img):
    """Reference pinhole projection in float64: (P, 3) -> (N, P, 3) (u, v, z)."""
    hom = np.concatenate([xyz, np.ones((len(xyz), 1))], 1)
    cam = np.einsum("nij,pj->npi", lidar2img, hom)
    return np.concatenate([cam[..., :2] / cam[..., 2:3], cam[..., 2:3]], -1)


def _points_in_box(xyz, box):
    """Reference: rotate into the box frame and compare with the half sizes."""
    d = xyz - box[:3]
    c, s = math.cos(-box[6]), math.sin(-box[6])
    lx, ly = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


def _scene(seed=0):
    """Two cameras (front, left), sparse points in view painted as white 5x5 squares, boxes and a map."""
    rng = np.random.default_rng(seed)
    cams = np.stack([_cam2lidar(0.0), _cam2lidar(math.pi / 2)])
    l2c = np.linalg.inv(cams)
    l2i = K4 @ l2c
    # points on a coarse lattice in each camera's view so that the squares do not touch
    pts = []
    for yaw in (0.0, math.pi / 2):
        u = np.linspace(20, W - 20, 7)
        v = np.linspace(15, H - 15, 5)
        uu, vv = np.meshgrid(u, v)
        depth = rng.uniform(6, 15, uu.size)
        cam_pts = np.stack([(uu.ravel() - 79.5) / 100 * depth, (vv.ravel() - 47.5) / 100 * depth, depth,
                            np.ones(uu.size)])
        pts.append((_cam2lidar(yaw) @ cam_pts).T[:, :3])
    xyz = np.concatenate(pts)
    img = np.zeros((2, H, W, 3), np.float32)
    uvz = _project64(xyz, l2i)
    for n in range(2):
        ok = (uvz[n, :, 2] > 0) & (uvz[n, :, 0] > 2) & (uvz[n, :, 0] < W - 3)
        ok &= (uvz[n, :, 1] > 2) & (uvz[n, :, 1] < H - 3)
        for u, v in np.round(uvz[n, ok, :2]).astype(int):
            img[n, v - 2:v + 3, u - 2:u + 3] = 1.0
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], 1).astype(np.float32)
    boxes = np.array([[8.0, 1.0, 0.0, 4.0, 2.0, 1.6, 0.4, 1.5, -0.5], [2.0, 9.0, 0.3, 1.0, 0.8, 1.8, -2.0, 0.0, 1.0]],
                     np.float32)
    # put some points inside the boxes so that "contains" is exercised (after the 70 painted ones)
    extra = np.concatenate([boxes[i, :3] + rng.uniform(-0.3, 0.3, (10, 3)) for i in range(2)])
    ground = np.concatenate([rng.uniform(-9.5, 9.5, (300, 2)), rng.uniform(-1.5, 0.5, (300, 1))], 1)
    more = np.concatenate([extra, ground])
    points = np.concatenate([points, np.concatenate([more, np.zeros((len(more), 1))], 1).astype(np.float32)])
    yy, xx = np.mgrid[0:80, 0:80]
    checker = (((yy // 8) + (xx // 8)) % 2).astype(np.uint8)  # 2 m squares at 0.25 m
    masks = np.stack([checker, 1 - checker] + [np.zeros_like(checker)] * 4)
    return {
        "sample_idx": 0, "sample_token": "t0", "img": img, "img_shape": np.array([[H, W], [H, W]]),
        "lidar2img": l2i.astype(np.float32), "cam2lidar": cams.astype(np.float32), "lidar2cam": l2c.astype(np.float32),
        "img_aug_matrix": np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)),
        "lidar_aug_matrix": np.eye(4, dtype=np.float32),
        "points": points, "gt_bboxes_3d": boxes, "gt_labels_3d": np.array([0, 8]),
        "gt_names": np.array(["car", "pedestrian"], dtype=object), "gt_masks_bev": masks,
        "map_bev_range": np.array([-10.0, -10.0, 10.0, 10.0]), "map_resolution": 0.25,
    }


AUG = [
    dict(type="ImageAug3D", final_dim=(64, 128), resize_lim=(0.7, 0.9), bot_pct_lim=(0.0, 0.2), rot_lim=(-10, 10),
         rand_flip=True, is_train=True),
    dict(type="GlobalRotScaleTrans", rot_range=(-0.6, 0.6), scale_ratio_range=(0.9, 1.1),
         translation_std=(0.5, 0.5, 0.1)),
    dict(type="RandomFlip3D"),
]


@pytest.mark.parametrize("seed", range(6))
def test_projection_and_image_content_stay_consistent(seed):
    np.random.seed(seed)
    before = _scene()
    after = Compose(AUG)(_scene())
    assert not np.allclose(after["lidar_aug_matrix"], np.eye(4)) and not np.allclose(after["img_aug_matrix"][0],
                                                                                       np.eye(4))
    # reference re-projection in float64 with the recorded matrices
    m_inv = np.linalg.inv(after["lidar_aug_matrix"].astype(np.float64))
    xyz_aug = after["points"][:, :3].astype(np.float64)
    xyz_back = xyz_aug @ m_inv[:3, :3].T + m_inv[:3, 3]
    np.testing.assert_allclose(xyz_back, before["points"][:, :3], atol=1e-4)  # the points really moved with M
    uvz = _project64(xyz_back, after["lidar2img"].astype(np.float64))
    uvz0 = _project64(before["points"][:, :3].astype(np.float64), before["lidar2img"].astype(np.float64))
    a = after["img_aug_matrix"].astype(np.float64)
    uv_expected = np.einsum("nij,npj->npi", a[:, :2, :2], uvz0[..., :2]) + a[:, None, :2, 3]
    uv_aug = np.einsum("nij,npj->npi", a[:, :2, :2], uvz[..., :2]) + a[:, None, :2, 3]
    front = uvz0[..., 2] > 1.0  # in front of the camera (points near its plane project to +-1e4 px)
    np.testing.assert_allclose(uv_aug[front], uv_expected[front], atol=1e-2)  # well within a pixel
    # the image content moved exactly as the matrix says: the white squares are where the points project
    checked = 0
    for n in range(2):
        u0, v0, z0 = uvz0[n].T
        painted = (z0 > 0) & (u0 > 2) & (u0 < W - 3) & (v0 > 2) & (v0 < H - 3) & (np.arange(len(z0)) < 70)
        u, v = uv_aug[n].T
        inside = painted & (u > 1) & (u < 127 - 1) & (v > 1) & (v < 63 - 1)
        ui, vi = np.round(u[inside]).astype(int), np.round(v[inside]).astype(int)
        assert (after["img"][n, vi, ui, 0] > 0.5).all()
        checked += inside.sum()
    assert checked > 20
    # boxes hold the same points
    for b0, b1 in zip(before["gt_bboxes_3d"].astype(np.float64), after["gt_bboxes_3d"].astype(np.float64)):
        np.testing.assert_array_equal(_points_in_box(before["points"][:, :3], b0), _points_in_box(xyz_aug, b1))
    # BEV map cells follow the points; nearest resampling moves a cell by at most half a diagonal (0.18 m at
    # scale <= 1.1), so points farther than 0.4 m from a square's edge must agree exactly
    def cell(xyz, mask):
        ix = np.floor((xyz[:, 0] + 10) / 0.25).astype(int)
        iy = np.floor((xyz[:, 1] + 10) / 0.25).astype(int)
        ok = (ix >= 0) & (ix < 80) & (iy >= 0) & (iy < 80)
        return ok, mask[0, np.clip(iy, 0, 79), np.clip(ix, 0, 79)]

    ok0, m0 = cell(before["points"][:, :3], before["gt_masks_bev"])
    ok1, m1 = cell(xyz_aug, after["gt_masks_bev"])
    edge = np.abs(((before["points"][:, :2] + 10) + 1) % 2 - 1).min(axis=1)  # distance to the nearest 2 m edge
    both = ok0 & ok1 & (np.minimum(edge, 2 - edge) > 0.4)
    assert both.sum() > 30
    np.testing.assert_array_equal(m0[both], m1[both])


def test_flips_and_rotation_hand_worked():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.3, 1.0, 0.5]], np.float32)
    h = RandomFlip3D(1.0, 0.0)({"gt_bboxes_3d": box.copy(), "points": np.array([[1.0, 2.0, 3.0, 0.7]], np.float32)})
    np.testing.assert_allclose(h["gt_bboxes_3d"], [[1.0, -2.0, 0.5, 4.0, 2.0, 1.0, -0.3, 1.0, -0.5]], atol=1e-6)
    np.testing.assert_allclose(h["points"], [[1.0, -2.0, 3.0, 0.7]])
    np.testing.assert_allclose(h["lidar_aug_matrix"], np.diag([1.0, -1.0, 1.0, 1.0]))
    v = RandomFlip3D(0.0, 1.0)({"gt_bboxes_3d": box.copy()})
    np.testing.assert_allclose(v["gt_bboxes_3d"], [[-1.0, 2.0, 0.5, 4.0, 2.0, 1.0, math.pi - 0.3, -1.0, 0.5]],
                               atol=1e-6)
    # rotate 90 deg, scale 2, translate (1, 0, 0)
    t = GlobalRotScaleTrans.matrix(math.pi / 2, 2.0, (1.0, 0.0, 0.0))
    r = apply_lidar_transform({"gt_bboxes_3d": np.array([[1.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0, 1.0, 0.0]], np.float32),
                               "lidar_aug_matrix": np.diag([1.0, -1.0, 1.0, 1.0]).astype(np.float32)}, t)
    np.testing.assert_allclose(r["gt_bboxes_3d"], [[1.0, 2.0, 0.0, 8.0, 4.0, 2.0, math.pi / 2, 0.0, 2.0]], atol=1e-6)
    np.testing.assert_allclose(r["lidar_aug_matrix"], t @ np.diag([1.0, -1.0, 1.0, 1.0]), atol=1e-6)  # composed


def test_image_aug_test_mode_is_deterministic():
    aug = ImageAug3D(final_dim=(48, 128), resize_lim=(0.75, 0.85), bot_pct_lim=(0.0, 0.2), rot_lim=(-5, 5),
                     rand_flip=True, is_train=False)
    a, b = aug(_scene()), aug(_scene())
    np.testing.assert_array_equal(a["img"], b["img"])
    np.testing.assert_array_equal(a["img_aug_matrix"], b["img_aug_matrix"])
    p = a["img_aug_params"][0]
    assert p["resize"] == pytest.approx(0.8) and p["flip"] is False and p["rotate"] == 0.0
    # resize 0.8 of 160 x 96 -> 128 x 76; crop_y = int((1 - 0.1) * 76) - 48 = 20, crop_x = 0
    assert p["resized"] == (76, 128) and p["crop"] == (0, 20)
    np.testing.assert_allclose(a["img_aug_matrix"][0, :2], [[0.8, 0, 0, 0.5 * 0.8 - 0.5],
                                                            [0, 76 / 96, 0, 0.5 * 76 / 96 - 0.5 - 20]], atol=1e-6)
    assert a["img"].shape == (2, 48, 128, 3) and a["img_shape"].tolist() == [[48, 128]] * 2


def test_normalize_round_trip():
    s = _scene()
    orig = s["img"].copy()
    out = NormalizeImages(mean=(0.4, 0.5, 0.6), std=(0.2, 0.25, 0.3))(s)
    back = out["img"] * out["img_norm_std"] + out["img_norm_mean"]
    np.testing.assert_allclose(back, orig, atol=1e-6)
    np.testing.assert_allclose(out["img"][0, 0, 0], (np.zeros(3) - [0.4, 0.5, 0.6]) / [0.2, 0.25, 0.3], rtol=1e-6)


def test_filters_keep_box_keys_in_step():
    r = {"points": np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.5, 0.99, -1.0]], np.float32),
         "gt_bboxes_3d": np.array([[0.5, 0.5, 0, 1, 1, 1, 0, 0, 0], [1.5, 0, 0, 1, 1, 1, 0, 0, 0],
                                   [-0.5, -0.9, 0, 1, 1, 1, 0, 0, 0]], np.float32),
         "gt_labels_3d": np.array([0, 1, 8]), "gt_names": np.array(["car", "truck", "pedestrian"], dtype=object),
         "gt_num_lidar_pts": np.array([5, 6, 7])}
    geometry = Geometry([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], [0.5, 0.5, 0.5])
    # the dataset hands its geometry to the steps that take one (Compose's context); a step's own wins
    by_context = Compose([dict(type="PointsRangeFilter")], context={"geometry": geometry})(dict(r))
    r = PointsRangeFilter(geometry)(r)
    np.testing.assert_array_equal(r["points"], np.float32([[0, 0, 0], [-1, 0, 0], [0.5, 0.99, -1]]))  # max exclusive
    np.testing.assert_array_equal(by_context["points"], r["points"])
    r = ObjectRangeFilter(geometry.to_dict())(r)
    assert r["gt_labels_3d"].tolist() == [0, 8] and r["gt_num_lidar_pts"].tolist() == [5, 7]
    r = ObjectNameFilter(["pedestrian"])(r)
    assert r["gt_names"].tolist() == ["pedestrian"] and r["gt_bboxes_3d"].shape == (1, 9)


def test_augmentation_after_targets_is_refused():
    s = MakeDepthTargets(geometry=Geometry([-10, -10, -3, 10, 10, 3], [1, 1, 1]))(_scene())
    with pytest.raises(ConfigError, match="RandomFlip3D runs after a step that computed"):
        RandomFlip3D()(s)
    with pytest.raises(ConfigError, match="ImageAug3D runs after MakeDepthTargets"):
        ImageAug3D(final_dim=(32, 32), resize_lim=(1, 1))(s)
    with pytest.raises(ConfigError, match="scale_ratio_range must be 0 < lo <= hi"):
        GlobalRotScaleTrans(scale_ratio_range=(0.0, 1.0))


def test_map_loading_before_or_after_the_augmentations_agrees(tmp_path):
    """LoadMapMasks samples through the current lidar_aug_matrix, so its place in the pipeline does not matter."""
    masks = np.zeros((6, 40, 40), np.uint8)
    masks[0, 5:30, 8:20] = 1
    masks[5, 22, :] = 1
    np.savez_compressed(tmp_path / "m.npz", masks=masks)
    base = {"sample_idx": 0, "sample_token": "t", "map_path": str(tmp_path / "m.npz"), "map_range": (-10, -10, 10, 10),
            "map_resolution": 0.5, "points": np.zeros((0, 4), np.float32),
            "lidar_aug_matrix": np.eye(4, dtype=np.float32)}
    load = LoadMapMasks(geometry=None)
    augs = [GlobalRotScaleTrans(rot_range=(0.7, 0.7), scale_ratio_range=(1.0, 1.0)), RandomFlip3D(1.0, 0.0)]
    first = Compose([load] + augs)(dict(base))
    last = Compose(augs + [load])(dict(base))
    np.testing.assert_allclose(first["lidar_aug_matrix"], last["lidar_aug_matrix"], atol=1e-6)
    # two nearest resamplings vs one: equal except on a few border cells
    assert (first["gt_masks_bev"] != last["gt_masks_bev"]).mean() < 0.01
    assert first["gt_masks_bev"][0].sum() > 200
