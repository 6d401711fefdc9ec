"""VoxelImageFusion: image features sampled at projected voxel centres, fused into a VFE's output.

Hand-worked pinhole geometry: a camera at the lidar origin looking along +x (camera x = -lidar y,
camera y = -lidar z, camera z = lidar x) with fx = fy = 9, cx = 7, cy = 3 on a 16 x 8 image; the voxel
grid [-4, 8] x [-4, 4] x [-2, 2] with 1 m voxels has centres at half-integers, so voxel (z=1, y=2, x=8)
(centre (4.5, -1.5, -0.5)) projects to u = 9 * 1.5 / 4.5 + 7 = 10, v = 9 * 0.5 / 4.5 + 3 = 4.
"""

from __future__ import annotations

import math

import pytest
import torch

from nsmae.errors import ConfigError, DataError, NsmaeError
from nsmae.models.lidar.voxel_image_fusion import VoxelImageFusion
from nsmae.registry import MODELS
from nsmae.structures import Geometry

PCR = [-4.0, -4.0, -2.0, 8.0, 4.0, 2.0]
VOXEL = [1.0, 1.0, 1.0]
GEOMETRY = Geometry(PCR, VOXEL)
H, W = 8, 16


def _lidar2cam(yaw: float = 0.0) -> torch.Tensor:
    """Camera at the origin looking along lidar direction (cos yaw, sin yaw, 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    forward, right, down = [c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]
    m = torch.eye(4)
    m[:3, :3] = torch.tensor([right, down, forward])
    return m


K = torch.tensor([[9.0, 0, 7.0, 0], [0, 9.0, 3.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _batch(cams=(0.0,), img_aug=None, lidar_aug=None, samples=1) -> dict:
    l2c = torch.stack([_lidar2cam(y) for y in cams])
    batch = {"lidar2img": (K @ l2c)[None].expand(samples, -1, -1, -1).clone()}
    if img_aug is not None:
        batch["img_aug_matrix"] = img_aug[None, None].expand(samples, len(cams), 4, 4).clone()
    if lidar_aug is not None:
        batch["lidar_aug_matrix"] = lidar_aug[None].expand(samples, 4, 4).clone()
    return batch


def _module(image_size=(H, W), img_channels=3, **kw) -> VoxelImageFusion:
    torch.manual_seed(0)
    return VoxelImageFusion(voxel_encoder={"type": "HardSimpleVFE", "num_features": 4}, geometry=GEOMETRY,
                            image_size=image_size, img_channels=img_channels, **kw)


def _coords(*zyx, b=0) -> torch.Tensor:
    return torch.tensor([[b, *c] for c in zyx], dtype=torch.long)


def test_pinhole_sample_at_a_pixel_centre_hand_worked():
    feats = torch.randn(1, 3, H, W)  # stride 1: feature pixel (v, u) is image pixel (v, u)
    m = _module()
    assert m.voxel_centers(_coords((1, 2, 8)))[0].tolist() == [4.5, -1.5, -0.5]
    out, count = m.sample_image_features(_coords((1, 2, 8)), feats, _batch())
    assert count.tolist() == [1]
    assert torch.allclose(out[0], feats[0, :, 4, 10], atol=1e-6)


def test_pinhole_bilinear_at_stride_two_hand_worked():
    feats = torch.randn(1, 3, H // 2, W // 2)
    # pixel (u, v) = (10, 4) on a stride-2 map: feature coordinates ((10 - 0.5) / 2, (4 - 0.5) / 2) = (4.75, 1.75)
    expected = (0.25 * 0.25 * feats[0, :, 1, 4] + 0.25 * 0.75 * feats[0, :, 1, 5]
                + 0.75 * 0.25 * feats[0, :, 2, 4] + 0.75 * 0.75 * feats[0, :, 2, 5])
    out, _ = _module().sample_image_features(_coords((1, 2, 8)), [feats], _batch())
    assert torch.allclose(out[0], expected, atol=1e-6)


def test_invisible_voxels_get_zeros():
    feats = torch.randn(1, 3, H, W)
    coords = _coords(
        (1, 2, 8),  # visible (u, v) = (10, 4)
        (1, 2, 1),  # centre x = -2.5: behind the camera
        (1, 0, 8),  # centre (4.5, -3.5, -0.5): u = 9 * 3.5 / 4.5 + 7 = 14 -> still inside (W = 16)
        (1, 0, 5),  # centre (1.5, -3.5, -0.5): u = 9 * 3.5 / 1.5 + 7 = 28 -> right of the image
        (3, 2, 5),  # centre (1.5, -1.5, 1.5): v = -9 * 1.5 / 1.5 + 3 = -6 -> above the image
    )
    out, count = _module().sample_image_features(coords, feats, _batch())
    assert count.tolist() == [1, 0, 1, 0, 0]
    assert torch.allclose(out[2], feats[0, :, 4, 14], atol=1e-6)
    assert out[[1, 3, 4]].abs().max().item() == 0


def test_average_over_the_cameras_that_see_a_voxel():
    feats = torch.randn(2, 3, H, W)  # camera 0 forward, camera 1 the same pose; camera 2 looks backward
    batch = _batch(cams=(0.0, 0.0, math.pi))
    feats3 = torch.cat([feats, torch.randn(1, 3, H, W)])
    out, count = _module().sample_image_features(_coords((1, 2, 8), (1, 2, 1)), feats3, batch)
    assert count.tolist() == [2, 1]
    assert torch.allclose(out[0], 0.5 * (feats[0, :, 4, 10] + feats[1, :, 4, 10]), atol=1e-6)
    # centre (-2.5, -1.5, -0.5) seen only by the backward camera: u = 9 * (-1.5) / 2.5 + 7 = 1.6, v = 4.8
    u, v = 7 - 9 * 1.5 / 2.5, 3 + 9 * 0.5 / 2.5
    u0, v0 = math.floor(u), math.floor(v)
    fu, fv = u - u0, v - v0
    f = feats3[2]
    expected = ((1 - fu) * (1 - fv) * f[:, v0, u0] + fu * (1 - fv) * f[:, v0, u0 + 1]
                + (1 - fu) * fv * f[:, v0 + 1, u0] + fu * fv * f[:, v0 + 1, u0 + 1])
    assert torch.allclose(out[1], expected, atol=1e-5)


def test_gradients_flow_into_the_image_features():
    feats = torch.randn(1, 3, H, W, requires_grad=True)
    out, _ = _module().sample_image_features(_coords((1, 2, 8), (1, 2, 1)), feats, _batch())
    out.sum().backward()
    grad = feats.grad[0]
    assert torch.allclose(grad[:, 4, 10], torch.ones(3)) and grad.abs().sum().item() == pytest.approx(3.0)


def test_image_augmentation_gives_the_same_samples():
    feats = torch.randn(1, 3, H, W)
    coords = _coords((1, 2, 8), (1, 0, 8), (2, 1, 9), (0, 3, 11), (1, 2, 1))
    base, base_count = _module().sample_image_features(coords, feats, _batch())
    # horizontal flip of the 16-px-wide image: u' = 15 - u; its feature map is the flipped map
    flip = torch.eye(4)
    flip[0, 0], flip[0, 3] = -1.0, W - 1.0
    flipped, flipped_count = _module().sample_image_features(coords, feats.flip(-1), _batch(img_aug=flip))
    assert torch.equal(base_count, flipped_count) and torch.allclose(base, flipped, atol=1e-5)
    # resize by 2 (pixel centres: u' = 2 u + 0.5) into a 32 x 16 image; the feature map covers it the same way
    resize = torch.diag(torch.tensor([2.0, 2.0, 1.0, 1.0]))
    resize[0, 3] = resize[1, 3] = 0.5
    resized, resized_count = _module(image_size=(2 * H, 2 * W)).sample_image_features(
        coords, feats, _batch(img_aug=resize))
    assert torch.equal(base_count, resized_count) and torch.allclose(base, resized, atol=1e-5)


def test_lidar_augmentation_is_undone():
    feats = torch.randn(1, 3, H, W)
    coords = _coords((1, 2, 8), (1, 0, 8), (2, 1, 9), (0, 3, 11))
    base, _ = _module().sample_image_features(coords, feats, _batch())
    # flip along y (p_aug = diag(1, -1, 1) p): the grid [-4, 4] is symmetric, so voxel row y becomes 7 - y
    flip_y = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0]))
    aug_coords = coords.clone()
    aug_coords[:, 2] = 7 - coords[:, 2]
    aug, _ = _module().sample_image_features(aug_coords, feats, _batch(lidar_aug=flip_y))
    assert torch.allclose(base, aug, atol=1e-5)


def test_forward_concat_and_sum_fusion():
    feats = torch.randn(2, 5, H, W)  # two samples, one camera each
    coords = torch.tensor([[0, 1, 2, 8], [1, 1, 2, 8], [1, 1, 2, 1]])
    voxels = torch.randn(3, 4, 4)
    num_points = torch.tensor([4, 2, 1])
    mean = torch.stack([voxels[i, : int(n)].mean(0) for i, n in enumerate(num_points)])
    sampled = torch.stack([feats[0, :, 4, 10], feats[1, :, 4, 10], torch.zeros(5)])

    m = MODELS.build({"type": "VoxelImageFusion", "voxel_encoder": {"type": "HardSimpleVFE"}, "image_size": [H, W],
                      "img_channels": 5, "reduced_channels": 6, "out_channels": 8},
                     context={"geometry": dict(point_cloud_range=PCR, voxel_size=VOXEL)})
    assert m.geometry == GEOMETRY
    out = m(voxels, num_points, coords, img_feats=(feats,), batch=_batch(samples=2))
    img = sampled @ m.img_reduce.weight.T + m.img_reduce.bias
    ref = torch.cat([mean, img], 1) @ m.fuse.weight.T + m.fuse.bias
    assert out.shape == (3, 8) and torch.allclose(out, ref, atol=1e-5)
    out.sum().backward()
    assert all(p.grad is not None for p in m.parameters())

    s = _module(img_channels=5, fusion="sum")
    assert s.out_channels == 4 and s.fuse is None
    out = s(voxels, num_points, coords, img_feats=feats, batch=_batch(samples=2))
    assert torch.allclose(out, mean + sampled @ s.img_reduce.weight.T + s.img_reduce.bias, atol=1e-5)

    # the wrapped VFE gets the same geometry (a pillar encoder needs it for its pillar centres)
    p = VoxelImageFusion(voxel_encoder={"type": "PillarFeatureNet", "feat_channels": [8]}, geometry=GEOMETRY,
                         image_size=(H, W), img_channels=5)
    assert p.vfe.voxel_size.tolist() == VOXEL and p.vfe.origin.tolist() == [-3.5, -3.5, -1.5]


def test_matrices_from_intrinsics_and_cam2lidar():
    feats = torch.randn(1, 3, H, W)
    l2c = _lidar2cam()
    batch = {"cam_intrinsic": K[:3, :3][None, None], "cam2lidar": torch.linalg.inv(l2c)[None, None]}
    out, _ = _module().sample_image_features(_coords((1, 2, 8)), feats, batch)
    assert torch.allclose(out[0], feats[0, :, 4, 10], atol=1e-5)


def test_errors():
    m = _module()
    voxels, num_points = torch.randn(1, 4, 4), torch.tensor([1])
    with pytest.raises(DataError, match="do not fit B=1"):
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(2, 3, H, W), _batch())
    with pytest.raises(DataError, match="needs lidar2img"):
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(1, 3, H, W), {})
    # contract checks on what the calling code hands over: ValueError / TypeError, not a user-data error
    with pytest.raises(ValueError, match="needs img_feats") as err:
        m(voxels, num_points, _coords((1, 2, 8)))
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match="batch indices") as err:
        m.sample_image_features(_coords((1, 2, 8), b=1), torch.randn(1, 3, H, W), _batch())
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(ValueError, match=r"voxel_coords must be \(V, 4\) \(b, z, y, x\), got \(1, 3\)"):
        m.sample_image_features(_coords((1, 2, 8))[:, 1:], torch.randn(1, 3, H, W), _batch())
    with pytest.raises(TypeError, match=r"voxel_coords must be \(V, 4\) \(b, z, y, x\), got list"):
        m.sample_image_features([[0, 1, 2, 8]], torch.randn(1, 3, H, W), _batch())
    with pytest.raises(ValueError, match=r"img_feats must be \(B\*N, C, H', W'\) or \(B, N, C, H', W'\), got \(3, 8\)"):
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(3, H), _batch())
    with pytest.raises(TypeError, match=r"img_feats must be .* got str"):
        m.sample_image_features(_coords((1, 2, 8)), "feats", _batch())
    with pytest.raises(TypeError, match=r"batch must be the batch dict, got list") as err:
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(1, 3, H, W), [])
    assert not isinstance(err.value, NsmaeError)
    with pytest.raises(TypeError, match=r"batch\['cam_intrinsic'\] must be a tensor of shape \(1, 1, 4, 4\), got list"):
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(1, 3, H, W),
                                {"cam_intrinsic": K.tolist(), "lidar2cam": torch.eye(4)[None, None]})
    with pytest.raises(ValueError, match=r"batch\['img_aug_matrix'\] must have shape \(1, 1, 4, 4\), got \(4, 4\)"):
        m.sample_image_features(_coords((1, 2, 8)), torch.randn(1, 3, H, W),
                                {**_batch(), "img_aug_matrix": torch.eye(4)})
    vfe_3 = _module(vfe_channels=3)  # the wrapped VFE returns 4 channels, not the 3 said
    with pytest.raises(ValueError, match=r"the voxel encoder returned \(1, 4\), expected \(V, 3\)"):
        vfe_3(voxels, num_points, _coords((1, 2, 8)), img_feats=torch.randn(1, 3, H, W), batch=_batch())
    with pytest.raises(ConfigError, match="fusion must be"):
        _module(fusion="max")
    with pytest.raises(ConfigError, match="keeps the VFE"):
        _module(fusion="sum", out_channels=8)
