"""The camera branch composed by config: encoder -> neck -> LSS, with a custom registered encoder and a
reduced-size version of the paper's Swin-T + GeneralizedLSSFPN + LSS setting."""

from __future__ import annotations

import uuid

import torch
import torch.nn as nn

import nsmae.models.encoders
import nsmae.models.necks
import nsmae.models.view_transforms  # noqa: F401  (the imports register the parts)
from nsmae.registry import MODELS
from nsmae.structures import Geometry

#: BEVFusion's nuScenes geometry (0.075 m voxels over [-54, 54]^2); at bev_stride 16 / downsample 1 (or 32 / 2)
#: the LSS splats onto 1.2 m cells: xbound = ybound = [-54, 54, 1.2].
GEOMETRY = Geometry([-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], [0.075, 0.075, 0.2])
GRID = dict(zbound=[-10.0, 10.0, 20.0], dbound=[1.0, 59.0, 2.0])


def _rig(batch, cams, image_size):
    """``cams`` cameras at 1.5 m height around the vehicle, yaw 360 / cams apart, principal point centred."""
    h, w = image_size
    k = torch.tensor([[w / 2, 0.0, (w - 1) / 2], [0.0, w / 2, (h - 1) / 2], [0.0, 0.0, 1.0]]).expand(batch, cams, 3, 3)
    c2l = torch.zeros(batch, cams, 4, 4)
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for n in range(cams):
        a = torch.tensor(2 * torch.pi * n / cams)
        yaw = torch.tensor([[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]])
        c2l[:, n, :3, :3] = yaw @ base
        c2l[:, n, :3, 3] = torch.tensor([0.0, 0.0, 1.5])
        c2l[:, n, 3, 3] = 1.0
    return k, c2l


def _camera_branch(cfg_backbone, cfg_neck, cfg_vt, images, k, c2l, **kw):
    backbone, neck, vt = (MODELS.build(c, context={"geometry": GEOMETRY}) for c in (cfg_backbone, cfg_neck, cfg_vt))
    assert vt.xbound == vt.ybound == [-54.0, 54.0, 1.2]
    feats = neck(backbone(images.flatten(0, 1)))  # tuple of (B*N, C, H', W')
    return vt(feats, k, c2l, **kw), (backbone, neck, vt)


def test_custom_registered_encoder_composes_with_neck_and_lss():
    name = f"TestEncoder_{uuid.uuid4().hex}"

    @MODELS.register_module(name=name)
    class TestEncoder(nn.Module):
        """Two strided convs: strides 4 and 8."""

        def __init__(self, width: int = 6):
            super().__init__()
            self.a = nn.Conv2d(3, width, 4, stride=4)
            self.b = nn.Conv2d(width, 2 * width, 2, stride=2)
            self.out_channels = [width, 2 * width]

        def forward(self, x):
            a = self.a(x)
            return a, self.b(a)

    images = torch.randn(1, 2, 3, 32, 88)
    k, c2l = _rig(1, 2, (32, 88))
    out, (enc, neck, vt) = _camera_branch(
        dict(type=name, width=6),
        dict(type="FPN", in_channels=[6, 12], out_channels=8, num_outs=2),
        dict(type="LSSTransform", in_channels=8, out_channels=5, image_size=(32, 88), feature_size=(8, 22),
             bev_stride=16, **GRID),
        images, k, c2l,
    )
    assert isinstance(enc, TestEncoder)
    assert out["e_bev"].shape == (1, 5, 90, 90)
    assert out["e_per"].shape == (1, 2, 5, 29, 8, 22)
    out["e_bev"].sum().backward()
    assert enc.a.weight.grad is not None and enc.a.weight.grad.abs().sum() > 0


def test_reduced_paper_camera_branch_forward_backward():
    """Swin (narrow, same 4-stage layout) + GeneralizedLSSFPN + LSS with the BEVFusion grid at 1.2 m cells and
    downsampling: the full-size version runs in benchmarks/bench_camera_encoder.py."""
    torch.manual_seed(0)
    images = torch.randn(1, 3, 3, 64, 176)
    k, c2l = _rig(1, 3, (64, 176))
    out, (enc, neck, vt) = _camera_branch(
        dict(type="SwinTransformer", embed_dims=24, depths=(2, 2, 2, 2), num_heads=(1, 2, 4, 8),
             out_indices=(1, 2, 3)),
        dict(type="GeneralizedLSSFPN", in_channels=[48, 96, 192], out_channels=32, num_outs=3),
        dict(type="LSSTransform", in_channels=32, out_channels=8, image_size=(64, 176), feature_size=(8, 22),
             bev_stride=32, downsample=2, **GRID),
        images, k, c2l,
    )
    assert out["e_per"].shape == (1, 3, 8, 29, 8, 22)
    assert out["depth_probs"].shape == (1, 3, 29, 8, 22)
    assert out["e_bev"].shape == (1, 8, 45, 45)
    loss = out["e_bev"].square().mean() + out["e_per"].mean()
    loss.backward()
    assert torch.isfinite(loss)
    for module in (enc, neck, vt):
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in module.parameters())
