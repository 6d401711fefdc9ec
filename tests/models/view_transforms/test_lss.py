"""LSSTransform against a hand-made camera (one lit pixel at a known depth lands in a known BEV cell,
with and without image / lidar augmentation), a float64 round trip of the frustum geometry, the
geometry cache, and DepthLSS's sparse depth projection."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae.errors import BuildError, ConfigError, DataError, NsmaeError
from nsmae.models.view_transforms import LSSTransform, project_points_to_depth
from nsmae.registry import MODELS
from nsmae.structures import NUSCENES_CAMERAS, Geometry

NUSCENES = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "mmdet3d_demo_nuscenes_sample"

# The hand-made rig: images 32x48 (after augmentation), features 8x12 (stride 4), a 80x80 grid of
# 0.5 m cells over [-20, 20]^2 (the geometry's 0.0625 m voxels at the default bev_stride of 8: xbound =
# ybound = [-20, 20, 0.5]) and one 6 m height slice, 20 depth bins of 1 m from 2.2 m.
IMAGE, FEAT = (32, 48), (8, 12)
GEOMETRY = Geometry([-20.0, -20.0, -2.0, 20.0, 20.0, 4.0], [0.0625, 0.0625, 0.2])
GRID = dict(geometry=GEOMETRY, zbound=[-2.0, 4.0, 6.0], dbound=[2.2, 22.2, 1.0])
LIT = (3, 9)  # feature pixel (h, w): image pixel u = (9 + 0.5) * 4 - 0.5 = 37.5, v = (3 + 0.5) * 4 - 0.5 = 13.5
BIN = 7  # depth 2.2 + 7 = 9.2 m


def _cam2lidar_forward(height=1.5):
    """A camera at (0, 0, height) looking along +x: camera z -> lidar +x, camera x -> -y, camera y -> -z."""
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    m[2, 3] = height
    return m


def _cam2lidar_backward():
    m = _cam2lidar_forward()
    m[:3, :3] = torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    return m


def _intrinsic(f, cx, cy):
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rig(k3):
    """B=2 samples x N=2 cameras (forward, backward); the lit pixel is in sample 1, camera 0."""
    k = k3.expand(2, 2, 3, 3).clone()
    c2l = torch.stack([_cam2lidar_forward(), _cam2lidar_backward()]).expand(2, 2, 4, 4).clone()
    return k, c2l


def _lss(**kw):
    """An LSS whose depth net is set by hand: channel 0 of the input lights a pixel; the depth logits put
    1000 on bin BIN (so the softmax is exactly one-hot in float64) and the context is (x, 2x)."""
    lss = LSSTransform(in_channels=1, out_channels=2, image_size=IMAGE, feature_size=FEAT, **GRID, **kw).double()
    with torch.no_grad():
        lss.depthnet.weight.zero_()
        lss.depthnet.bias.zero_()
        lss.depthnet.weight[BIN, 0] = 1000.0
        lss.depthnet.weight[lss.D + 0, 0] = 1.0
        lss.depthnet.weight[lss.D + 1, 0] = 2.0
    return lss


def _lit_features():
    x = torch.zeros(2, 2, 1, *FEAT, dtype=torch.float64)
    x[1, 0, 0, LIT[0], LIT[1]] = 1.0
    return x


def _only_cell(bev):
    nz = torch.nonzero(bev.abs().sum(1))
    assert len(nz) == 1, nz
    b, iy, ix = nz[0].tolist()
    return b, iy, ix


def _cell(x, y, z):
    """Grid cell of a lidar point, by hand (floor((coord - min) / step))."""
    return (math.floor((x + 20.0) / 0.5), math.floor((y + 20.0) / 0.5), math.floor((z + 2.0) / 6.0))


def test_lit_pixel_lands_in_the_hand_computed_cell():
    lss = _lss()
    assert lss.D == 20 and lss.bev_size == (80, 80) and lss.bev_channels == 2
    assert lss.xbound == lss.ybound == [-20.0, 20.0, 0.5] and (lss.ny, lss.nx) == (80, 80)
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5))  # 32x48 image, principal point at its centre
    out = lss(_lit_features(), k, c2l)
    # By hand: u = 37.5, v = 13.5, d = 9.2; camera x = (37.5 - 23.5) * 9.2 / 40 = 3.22,
    # camera y = (13.5 - 15.5) * 9.2 / 40 = -0.46, camera z = 9.2 -> lidar (9.2, -3.22, 1.5 + 0.46).
    d = 2.2 + BIN
    xc, yc = (37.5 - 23.5) * d / 40.0, (13.5 - 15.5) * d / 40.0
    ix, iy, iz = _cell(d, -xc, 1.5 - yc)
    assert (ix, iy, iz) == (58, 33, 0)  # floor(29.2 / 0.5), floor(16.78 / 0.5)
    bev = out["e_bev"]
    assert bev.shape == (2, 2, 80, 80)
    assert _only_cell(bev) == (1, iy, ix)  # row = y index, column = x index
    torch.testing.assert_close(bev[1, :, iy, ix], torch.tensor([1.0, 2.0], dtype=torch.float64), rtol=0, atol=1e-12)
    e_per, probs = out["e_per"], out["depth_probs"]
    assert e_per.shape == (2, 2, 2, 20, 8, 12) and probs.shape == (2, 2, 20, 8, 12)
    assert out["depth_logits"].shape == (2, 2, 20, 8, 12)
    torch.testing.assert_close(e_per[1, 0, :, BIN, LIT[0], LIT[1]], torch.tensor([1.0, 2.0], dtype=torch.float64))
    assert e_per.abs().sum().item() == pytest.approx(3.0, abs=1e-12)
    assert probs[1, 0, BIN, LIT[0], LIT[1]].item() == 1.0
    torch.testing.assert_close(probs.sum(2), torch.ones(2, 2, 8, 12, dtype=torch.float64))


def test_image_and_lidar_augmentation_move_the_cell_as_computed_by_hand():
    lss = _lss()
    # The original image is 64x96 (f = 80, principal point at its centre); the augmentation resizes it
    # by 0.5 (pixel centres: u1 = 0.5 u0 - 0.25) and flips it (u2 = 47 - u1).
    k, c2l = _rig(_intrinsic(80.0, 47.5, 31.5))
    ida = torch.tensor([[-0.5, 0.0, 0.0, 47.25], [0.0, 0.5, 0.0, -0.25], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
                       dtype=torch.float64).expand(2, 2, 4, 4)
    # By hand: augmented (37.5, 13.5) -> flipped back u1 = 9.5 -> u0 = 19.5, v0 = 27.5;
    # camera x = (19.5 - 47.5) * 9.2 / 80 = -3.22: the flip mirrors the point to y = +3.22.
    d = 2.2 + BIN
    u0, v0 = (47.0 - 37.5 + 0.25) / 0.5, (13.5 + 0.25) / 0.5
    xc, yc = (u0 - 47.5) * d / 80.0, (v0 - 31.5) * d / 80.0
    lidar = (d, -xc, 1.5 - yc)
    ix, iy, iz = _cell(*lidar)
    assert (ix, iy, iz) == (58, 46, 0)
    bev = lss(_lit_features(), k, c2l, img_aug_matrix=ida)["e_bev"]
    assert _only_cell(bev) == (1, iy, ix)

    # plus a lidar augmentation: rotate 90 degrees counter-clockwise about z, then shift by (0.5, -1.3, 0.3)
    bda = torch.eye(4, dtype=torch.float64)
    bda[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    bda[:3, 3] = torch.tensor([0.5, -1.3, 0.3], dtype=torch.float64)
    x, y, z = lidar
    ix, iy, iz = _cell(-y + 0.5, x - 1.3, z + 0.3)  # (-2.72, 7.9, 2.26)
    assert (ix, iy, iz) == (34, 55, 0)
    bev = lss(_lit_features(), k, c2l, img_aug_matrix=ida, lidar_aug_matrix=bda.expand(2, 4, 4))["e_bev"]
    assert _only_cell(bev) == (1, iy, ix)
    torch.testing.assert_close(bev[1, :, iy, ix], torch.tensor([1.0, 2.0], dtype=torch.float64), rtol=0, atol=1e-12)


def test_intrinsic_3x3_and_4x4_agree_and_5d_or_4d_features():
    lss = _lss()
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5))
    k4 = torch.eye(4, dtype=torch.float64).expand(2, 2, 4, 4).clone()
    k4[..., :3, :3] = k
    a = lss(_lit_features(), k, c2l)["e_bev"]
    b = lss(_lit_features().flatten(0, 1), k4, c2l)["e_bev"]
    assert torch.equal(a, b)


def _random_rotation(g):
    q, r = np.linalg.qr(g.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_geometry_round_trip_through_random_cameras_and_augmentations():
    g = np.random.default_rng(0)
    lss = LSSTransform(4, 3, (40, 64), (10, 16), [-5, 5, 10], [1, 21, 2],
                       geometry=Geometry([-30, -30, -5, 30, 30, 5], [0.0625, 0.0625, 0.25]))
    assert lss.xbound == lss.ybound == [-30.0, 30.0, 0.5]
    B, N = 2, 3
    k = np.zeros((B, N, 3, 3))
    c2l, ida = np.tile(np.eye(4), (B, N, 1, 1)), np.tile(np.eye(4), (B, N, 1, 1))
    bda = np.tile(np.eye(4), (B, 1, 1))
    for b in range(B):
        bda[b, :3, :3] = _random_rotation(g) * g.uniform(0.9, 1.1)  # rotation and global scaling
        bda[b, :3, 3] = g.normal(size=3)
        for n in range(N):
            k[b, n] = [[g.uniform(50, 90), 0, g.uniform(20, 40)], [0, g.uniform(50, 90), g.uniform(10, 30)], [0, 0, 1]]
            c2l[b, n, :3, :3], c2l[b, n, :3, 3] = _random_rotation(g), g.normal(size=3)
            a = g.uniform(-0.3, 0.3)  # image-plane rotation, scale and shift
            ida[b, n, :2, :2] = g.uniform(0.6, 1.4) * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            ida[b, n, :2, 3] = g.normal(scale=5, size=2)
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    geom = lss.get_geometry(t(k), t(c2l), t(ida), t(bda)).numpy()  # (B, N, D, H', W', 3)
    assert geom.shape == (B, N, 10, 10, 16, 3)
    # Project back with the forward model: lidar_aug^-1, lidar2cam, K, then the image augmentation.
    pts = np.concatenate([geom, np.ones(geom.shape[:-1] + (1,))], -1)
    lidar = np.einsum("bij,bndhwj->bndhwi", np.linalg.inv(bda), pts)
    cam = np.einsum("bnij,bndhwj->bndhwi", np.linalg.inv(c2l), lidar)[..., :3]
    depth = cam[..., 2]
    uv = np.einsum("bnij,bndhwj->bndhwi", k, cam)[..., :2] / depth[..., None]
    uv_aug = np.einsum("bnij,bndhwj->bndhwi", ida[..., :2, :2], uv) + ida[:, :, None, None, None, :2, 3]
    us, vs = (np.arange(16) + 0.5) * 4 - 0.5, (np.arange(10) + 0.5) * 4 - 0.5
    np.testing.assert_allclose(uv_aug[..., 0], np.broadcast_to(us, uv_aug.shape[:-1]), atol=1e-9)
    np.testing.assert_allclose(uv_aug[..., 1], np.broadcast_to(vs[:, None], uv_aug.shape[:-1]), atol=1e-9)
    np.testing.assert_allclose(depth, np.broadcast_to((1 + 2 * np.arange(10))[:, None, None], depth.shape), atol=1e-9)


def test_geometry_cache_hits_and_invalidates_on_changed_values():
    lss = _lss(cache_geometry=True)
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5))
    first = lss(_lit_features(), k, c2l)["e_bev"]
    index = lss._cache[1]
    again = lss(_lit_features(), k.clone(), c2l.clone())["e_bev"]  # equal values, new tensors: a hit
    assert (lss.geometry_cache_misses, lss.geometry_cache_hits) == (1, 1)
    assert lss._cache[1] is index and torch.equal(first, again)
    c2l[:, :, 1, 3] += 2.0  # in place: every camera moves 2 m to the left (+y)
    moved = lss(_lit_features(), k, c2l)["e_bev"]
    assert (lss.geometry_cache_misses, lss.geometry_cache_hits) == (2, 1)
    assert _only_cell(moved) == (1, 33 + 4, 58)  # 2 m = 4 cells along y
    bda = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    lss(_lit_features(), k, c2l, lidar_aug_matrix=bda)  # a new key (identity given vs None) recomputes
    assert lss.geometry_cache_misses == 3
    lss.clear_geometry_cache()
    assert lss._cache is None
    no_cache = _lss(cache_geometry=False)
    for _ in range(2):
        assert torch.equal(no_cache(_lit_features(), k, c2l)["e_bev"], moved)
    assert (no_cache.geometry_cache_misses, no_cache.geometry_cache_hits, no_cache._cache) == (0, 0, None)


def test_points_outside_the_grid_are_dropped():
    lss = _lss()
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5))
    c2l[:, :, 0, 3] += 30.0  # every camera 30 m ahead: the lit point is at x = 39.2 > 20
    out = lss(_lit_features(), k, c2l)
    assert out["e_bev"].abs().sum() == 0 and out["e_per"].abs().sum() > 0


def test_downsample_block_and_gradients():
    torch.manual_seed(0)
    # the splat grid stays 0.5 m (16 voxels per BEV cell / 2), the output 1 m cells
    lss = LSSTransform(8, 4, IMAGE, FEAT, **GRID, bev_stride=16, downsample=2)
    assert lss.xbound == [-20.0, 20.0, 0.5] and (lss.ny, lss.nx) == (80, 80)
    assert lss.bev_size == (40, 40) == GEOMETRY.bev_shape(16)
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5).float())
    feats = torch.randn(4, 8, *FEAT, requires_grad=True)
    out = lss(feats, k.float(), c2l.float())
    assert out["e_bev"].shape == (2, 4, 40, 40)
    out["e_bev"].square().mean().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    assert all(p.grad is not None for p in lss.parameters())


def test_half_precision_features_are_lifted_and_splatted_in_float32():
    torch.manual_seed(1)
    lss = LSSTransform(8, 4, IMAGE, FEAT, **GRID).eval()
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5).float())
    feats = torch.randn(4, 8, *FEAT).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = lss(feats, k, c2l)
    assert out["e_bev"].dtype == torch.float32 and out["e_per"].dtype == torch.float32
    ref = lss(feats.float(), k, c2l)
    torch.testing.assert_close(out["e_bev"], ref["e_bev"], rtol=0, atol=0)


# ----------------------------------------------------------------------------- DepthLSS
def _points_case_a():
    return torch.tensor(
        [
            [10.0, -2.1, 0.9, 0.5],  # camera (2.1, 0.6, 10): u = 40 * 0.21 + 23.5 = 31.9, v = 40 * 0.06 + 15.5 = 17.9
            [20.0, -4.2, 0.3, 0.5],  # the same ray at 20 m: the nearer point (10 m) wins
            [-5.0, 0.0, 1.5, 0.5],  # behind the camera
            [10.0, -20.0, 1.5, 0.5],  # u = 103.5: outside the image
            [5.0, 1.1, 1.4, 0.5],  # camera (-1.1, 0.1, 5): u = 14.7, v = 16.3
        ],
        dtype=torch.float64,
    )


def test_project_points_to_depth_hand_worked():
    k = _intrinsic(40.0, 23.5, 15.5).view(1, 1, 3, 3)
    c2l = _cam2lidar_forward().view(1, 1, 4, 4)
    depth = project_points_to_depth([_points_case_a()], k, c2l, None, None, IMAGE)
    assert depth.shape == (1, 1, 1, 32, 48) and depth.dtype == torch.float32
    expected = torch.zeros(32, 48)
    expected[18, 32] = 10.0  # nearest pixel centre of (31.9, 17.9)
    expected[16, 15] = 5.0
    torch.testing.assert_close(depth[0, 0, 0], expected, rtol=0, atol=1e-5)


def test_project_points_to_depth_with_augmentations():
    # the flipped half-size image of the augmentation test, and the lidar augmentation applied to the points
    k = _intrinsic(80.0, 47.5, 31.5).view(1, 1, 3, 3)
    c2l = _cam2lidar_forward().view(1, 1, 4, 4)
    ida = torch.tensor([[-0.5, 0.0, 0.0, 47.25], [0.0, 0.5, 0.0, -0.25], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
                       dtype=torch.float64).view(1, 1, 4, 4)
    bda = torch.eye(4, dtype=torch.float64)
    bda[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    bda[:3, 3] = torch.tensor([0.5, -1.3, 0.3], dtype=torch.float64)
    pts = _points_case_a()
    pts_aug = pts.clone()
    pts_aug[:, :3] = pts[:, :3] @ bda[:3, :3].T + bda[:3, 3]
    depth = project_points_to_depth([pts_aug], k, c2l, ida, bda.view(1, 4, 4), IMAGE)
    # By hand, first point: original pixel (80 * 0.21 + 47.5, 80 * 0.06 + 31.5) = (64.3, 36.3) ->
    # augmented (-0.5 * 64.3 + 47.25, 0.5 * 36.3 - 0.25) = (15.1, 17.9); last point: (29.9, 33.1) -> (32.3, 16.3)
    expected = torch.zeros(32, 48)
    expected[18, 15] = 10.0
    expected[16, 32] = 5.0
    torch.testing.assert_close(depth[0, 0, 0], expected, rtol=0, atol=1e-5)


@pytest.mark.skipif(not NUSCENES.is_dir(), reason="nuScenes demo keyframe not available")
def test_project_real_nuscenes_keyframe_matches_the_source_counts():
    info = json.loads((NUSCENES / "n015-2018-07-24-11-22-45+0800.pkl.json").read_text())["data_list"][0]
    pts = np.fromfile(NUSCENES / info["lidar_points"]["lidar_path"], dtype=np.float32).reshape(-1, 5)
    k = torch.tensor([info["images"][c]["cam2img"] for c in NUSCENES_CAMERAS], dtype=torch.float64)[None]
    lidar2cam = torch.tensor([info["images"][c]["lidar2cam"] for c in NUSCENES_CAMERAS], dtype=torch.float64)[None]
    depth = project_points_to_depth([torch.from_numpy(pts)], k, torch.linalg.inv(lidar2cam), None, None, (900, 1600),
                                    min_depth=1.0)
    # SOURCE.md: points with depth > 1 m inside each 1600x900 image; a pixel holds one point (the nearest)
    source_counts = [3067, 3079, 3704, 4826, 4097, 3379]
    hit = (depth[0, :, 0] > 0).flatten(1).sum(1).tolist()
    for n, (got, want) in enumerate(zip(hit, source_counts)):
        assert abs(got - want) <= 0.01 * want, (NUSCENES_CAMERAS[n], got, want)
    assert depth[depth > 0].min() >= 1.0 and depth.max() < 120.0


def test_depth_lss_forward_points_or_sparse_depth():
    torch.manual_seed(0)
    lss = LSSTransform(6, 4, IMAGE, FEAT, **GRID, depth_input=True).eval()
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5).float())
    feats = torch.randn(2, 2, 6, *FEAT)
    pts = [_points_case_a().float(), _points_case_a()[:2].float()]
    out = lss(feats, k, c2l, points=pts)
    assert out["sparse_depth"].shape == (2, 2, 1, 32, 48)
    assert out["sparse_depth"][0, 0, 0, 18, 32] == pytest.approx(10.0)
    back = out["sparse_depth"][:, 1, 0]  # the backward camera sees the point 5 m behind the rig, dead ahead
    assert torch.nonzero(back[0]).tolist() == [[16, 24]] and back[0, 16, 24] == pytest.approx(5.0)
    assert back[1].abs().sum() == 0  # sample 1 has only the first two points
    again = lss(feats, k, c2l, sparse_depth=out["sparse_depth"].clone())
    assert torch.equal(again["e_bev"], out["e_bev"])
    without = lss(feats, k, c2l, sparse_depth=torch.zeros_like(out["sparse_depth"]))
    assert not torch.allclose(without["e_bev"], out["e_bev"])  # the depth input matters
    lss.train()
    lss(feats, k, c2l, points=pts)["e_bev"].sum().backward()
    assert lss.dtransform[0].weight.grad is not None


def test_errors():
    lss = _lss()
    k, c2l = _rig(_intrinsic(40.0, 23.5, 15.5))
    with pytest.raises(DataError, match=r"img_feats of shape \(2, 2, 1, 8, 10\) do not fit B=2 samples x N=2 cameras"):
        lss(torch.zeros(2, 2, 1, 8, 10, dtype=torch.float64), k, c2l)
    # contract checks on what the calling code hands over: ValueError / TypeError, not a user-data error
    with pytest.raises(ValueError, match=r"cam_intrinsic must have shape \(2, 2, 4, 4\) or \(2, 2, 3, 3\), "
                                         r"got \(2, 3, 3\)") as err:
        lss(_lit_features(), k[:, 0], c2l)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(TypeError, match=r"cam_intrinsic must be a tensor of shape \(2, 2, 4, 4\), got list"):
        project_points_to_depth([torch.zeros(3, 4)] * 2, k.tolist(), c2l, None, None, IMAGE)
    with pytest.raises(ValueError, match=r"lidar_aug_matrix must have shape \(2, 4, 4\), got \(4, 4\)"):
        lss(_lit_features(), k, c2l, lidar_aug_matrix=torch.eye(4))
    with pytest.raises(ValueError, match=r"cam2lidar must have shape \(B, N, 4, 4\), got \(2, 4, 4\)") as err:
        lss(_lit_features(), k, c2l[0])
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(TypeError, match=r"cam2lidar must have shape \(B, N, 4, 4\), got list"):
        lss(_lit_features(), k, c2l.tolist())
    with pytest.raises(ValueError, match="img_feats is an empty sequence"):
        lss([], k, c2l)
    with pytest.raises(ValueError, match=r"img_feats must be \(B, N, C, H', W'\) or \(B\*N, C, H', W'\), got Tensor"):
        lss(torch.zeros(8, 12, dtype=torch.float64), k, c2l)
    with pytest.raises(TypeError, match=r"img_feats must be .* got ndarray"):
        lss(_lit_features().numpy(), k, c2l)
    depth_lss = LSSTransform(1, 2, IMAGE, FEAT, **GRID, depth_input=True)
    with pytest.raises(ValueError, match=r"pass the lidar `points`") as err:
        depth_lss(_lit_features().float(), k, c2l)
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"points must be a list of 2 \(P, F\) tensors, got 1"):
        depth_lss(_lit_features().float(), k, c2l, points=[torch.zeros(3, 4)])
    with pytest.raises(TypeError, match=r"points must be a list of 2 \(P, F\) tensors, got Tensor"):
        depth_lss(_lit_features().float(), k, c2l, points=torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match=r"points\[1\] must be a \(P, F >= 3\) tensor, got \(3, 2\)"):
        depth_lss(_lit_features().float(), k, c2l, points=[torch.zeros(3, 4), torch.zeros(3, 2)])
    with pytest.raises(TypeError, match=r"points\[0\] must be a \(P, F >= 3\) tensor, got list"):
        depth_lss(_lit_features().float(), k, c2l, points=[[[0.0, 0.0, 1.0]], torch.zeros(3, 4)])
    with pytest.raises(ValueError, match=r"sparse_depth must have shape \(2, 2, 1, 32, 48\), got \(2, 2, 1, 8, 12\)"):
        depth_lss(_lit_features().float(), k, c2l, sparse_depth=torch.zeros(2, 2, 1, *FEAT))
    with pytest.raises(BuildError, match=r"dbound = \[1, 60, 0.7\]: \[1, 60\) is 84.2857 cells of 0.7, not a whole "
                                         r"number; use a max of 59.8 or 60.5"):
        MODELS.build(dict(type="LSSTransform", in_channels=1, out_channels=2, image_size=IMAGE, feature_size=FEAT,
                          zbound=GRID["zbound"], dbound=[1, 60, 0.7]), context={"geometry": GEOMETRY})
    with pytest.raises(ConfigError, match="LSSTransform needs a geometry"):
        LSSTransform(1, 2, IMAGE, FEAT, GRID["zbound"], GRID["dbound"])
    with pytest.raises(ConfigError, match=r"the LSS xbound at 3 voxels per cell: \[-20, 20\) is 213.333 cells"):
        LSSTransform(1, 2, IMAGE, FEAT, **GRID, bev_stride=3)
    with pytest.raises(ConfigError, match=r"depth_input needs one whole-number stride"):
        LSSTransform(1, 2, (32, 48), (8, 10), **GRID, depth_input=True)
