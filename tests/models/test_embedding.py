"""EmbeddingNetwork composed by config: branches, output keys and shapes, masked inputs as keyword arguments,
a custom encoder through ``custom_imports``, grid mismatches, missing parts, and the paper-size config.

Compositions come from the tiny base config (``configs/_base_/models/bevfusion_tiny.py``: 64 x 176 images,
0.25 m voxels in [-32, 32]^2 x [-3, 5], 64 x 64 BEV of 1 m cells). Expected shapes are worked out by hand from the
config values; the paper-size parameter counts from the published Swin-T size and per-layer formulas.
"""

from __future__ import annotations

import copy
import textwrap
import uuid
from pathlib import Path

import pytest
import torch

import nsmae.models  # noqa: F401  (registers every part)
from nsmae.apis import config_context
from nsmae.config import Config
from nsmae.errors import BuildError, ConfigError
from nsmae.models.embedding import EmbeddingNetwork
from nsmae.models.view_transforms.lss import project_points_to_depth
from nsmae.ops.voxelize import voxelize
from nsmae.registry import MODELS

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "_base_" / "models" / "bevfusion_tiny.py"
PAPER = REPO / "configs" / "_base_" / "models" / "bevfusion_paper.py"
B, N = 2, 2  # samples, cameras
CAMERA_KEYS = {"e_per", "depth_probs", "e_img_bev"}
LIDAR_KEYS = {"e_lidar_bev"}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread for these tiny tensors: on a shared 2-core machine, every one of the thousands of
    small parallel ops of a sparse encoder forward can otherwise wait for a descheduled second thread
    (measured here: the same forward in 1 s or in 25 s). Restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny():
    return Config.fromfile(str(TINY))


def _parts(cfg, *names, **changes) -> dict:
    """The tiny embedding config restricted to ``names`` (plus ``type``), with ``changes`` applied."""
    emb = copy.deepcopy(cfg.model.embedding)
    out = {"type": "EmbeddingNetwork", **{k: emb[k] for k in names}}
    out.update(changes)
    return out


def _build(cfg_dict) -> EmbeddingNetwork:
    """Built as a detector builds its embedding: with the tiny config's geometry handed down."""
    torch.manual_seed(0)
    model = MODELS.build(cfg_dict, context=config_context(Config.fromfile(str(TINY))))
    return model.eval()  # eval: BatchNorm uses its running statistics, samples are independent


@pytest.fixture(scope="module")
def batch(tiny):
    """Two samples, two cameras (facing +x and -x, 1.5 m up) at the tiny image size, random lidar points."""
    h, w = tiny.image_size
    g = torch.Generator().manual_seed(0)
    k = torch.tensor([[w / 2, 0.0, (w - 1) / 2], [0.0, w / 2, (h - 1) / 2], [0.0, 0.0, 1.0]])
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera -> lidar axes
    c2l = torch.eye(4).repeat(B, N, 1, 1)
    for n in range(N):
        yaw = torch.diag(torch.tensor([1.0 - 2 * n, 1.0 - 2 * n, 1.0]))  # 0 or 180 degrees about z
        c2l[:, n, :3, :3] = yaw @ base
        c2l[:, n, :3, 3] = torch.tensor([0.0, 0.0, 1.5])
    aug = torch.eye(4).repeat(B, N, 1, 1)
    aug[..., 0, 3] = 0.5  # a small pixel shift: the image augmentation matrix is read
    pcr, voxel_size = tiny.geometry.point_cloud_range, tiny.geometry.voxel_size
    lo, hi = torch.tensor(pcr[:3]), torch.tensor(pcr[3:])
    points, voxels, coords, counts = [], [], [], []
    for b in range(B):
        xyz = lo + (hi - lo) * torch.rand(800, 3, generator=g)
        pts = torch.cat([xyz, torch.rand(800, 1, generator=g)], 1)  # (P, 4) x, y, z, intensity
        v, c, m = voxelize(pts, voxel_size, pcr, 10)
        points.append(pts)
        voxels.append(v)
        coords.append(torch.cat([torch.full((len(c), 1), b), c], 1))  # (V_b, 4) b, z, y, x
        counts.append(m)
    return {
        "sample_idx": torch.arange(B),
        "img": torch.randn(B, N, 3, h, w, generator=g),
        "cam_intrinsic": k.expand(B, N, 3, 3).clone(),
        "cam2lidar": c2l,
        "img_aug_matrix": aug,
        "lidar_aug_matrix": torch.eye(4).repeat(B, 1, 1),
        "points": points,
        "voxels": torch.cat(voxels),
        "voxel_coords": torch.cat(coords),
        "num_points": torch.cat(counts),
    }


ALL_PARTS = ("img_backbone", "img_neck", "view_transform", "pts_voxel_encoder", "pts_middle_encoder", "fuser")


@pytest.fixture(scope="module")
def fused(tiny, batch):
    """The tiny camera + lidar + ConvFuser embedding and its outputs on the batch."""
    model = _build(_parts(tiny, *ALL_PARTS))
    with torch.no_grad():
        return model, model(batch)


def _clone(batch: dict) -> dict:
    return {k: [t.clone() for t in v] if isinstance(v, list) else v.clone() for k, v in batch.items()}


def _assert_same_batch(batch: dict, ref: dict) -> None:
    assert batch.keys() == ref.keys()
    for k, v in ref.items():
        got = batch[k]
        if isinstance(v, list):
            assert len(got) == len(v) and all(torch.equal(a, r) for a, r in zip(got, v)), k
        else:
            assert torch.equal(got, v), k


# Shapes from the tiny config by hand: image features at stride 8 -> 8 x 22; dbound [1, 49, 1] -> 48 bins;
# C = 32 per height slice, one 20 m slice; LSS cells of 1 m over 64 m -> 64 x 64; voxel grid 41 x 256 x 256
# -> stride 4 in x, y (three stages) -> 64 x 64, z 41 -> 21 -> 10 -> 4 slices x 16 channels = 64; ConvFuser -> 64.
SHAPES = {
    "e_per": (B, N, 32, 48, 8, 22),
    "depth_probs": (B, N, 48, 8, 22),
    "e_img_bev": (B, 32, 64, 64),
    "e_lidar_bev": (B, 64, 64, 64),
}


def test_camera_only_outputs_camera_keys_and_its_bev(tiny, batch):
    vt = dict(copy.deepcopy(tiny.model.embedding.view_transform), depth_input=False)  # camera only: no lidar depth
    model = _build(_parts(tiny, "img_backbone", "img_neck", view_transform=vt))
    assert model.has_camera and not model.has_lidar
    camera_keys = ("sample_idx", "img", "cam_intrinsic", "cam2lidar", "img_aug_matrix", "lidar_aug_matrix")
    with torch.no_grad():
        out = model({k: batch[k] for k in camera_keys})  # no lidar keys needed
    assert set(out) == CAMERA_KEYS | {"img_feats", "bev"}
    for k in CAMERA_KEYS:
        assert tuple(out[k].shape) == SHAPES[k], k
    assert out["bev"] is out["e_img_bev"]  # no fuser, one branch: its map is the fused map
    assert torch.allclose(out["depth_probs"].sum(2), torch.ones(B, N, 8, 22), atol=1e-5)


def test_lidar_only_outputs_lidar_keys_and_its_bev(tiny, batch):
    model = _build(_parts(tiny, "pts_voxel_encoder", "pts_middle_encoder"))
    assert model.has_lidar and not model.has_camera
    ref = _clone(batch)
    with torch.no_grad():
        out = model({k: batch[k] for k in ("sample_idx", "voxels", "voxel_coords", "num_points")})  # no camera keys
    assert set(out) == LIDAR_KEYS | {"bev"}
    assert tuple(out["e_lidar_bev"].shape) == SHAPES["e_lidar_bev"]
    assert out["bev"] is out["e_lidar_bev"]
    # a BEV cell is the column of 4 x 4 voxels above it: nearly every cell holding a voxel has a non-zero
    # feature (ReLU may zero all 64 channels of a few), and the two samples' maps differ
    occupied = torch.zeros(B, 64, 64, dtype=torch.bool)
    vc = batch["voxel_coords"]
    occupied[vc[:, 0], vc[:, 2] // 4, vc[:, 3] // 4] = True
    active = out["e_lidar_bev"].abs().sum(1) > 0  # (B, Y, X)
    assert occupied.float().mean() > 0.1 and active[occupied].float().mean() > 0.95  # 18 % of the 1 m cells
    assert not torch.allclose(out["e_lidar_bev"][0], out["e_lidar_bev"][1])
    _assert_same_batch(batch, ref)


def test_camera_lidar_with_fuser_and_without(tiny, batch, fused):
    model, out = fused
    assert set(out) == CAMERA_KEYS | LIDAR_KEYS | {"img_feats", "bev"}
    for k, shape in SHAPES.items():
        assert tuple(out[k].shape) == shape, k
    assert tuple(out["bev"].shape) == (B, 64, 64, 64)
    # the fuser is BEVFusion's: concat [e_I^BEV; e_L^BEV] -> 3x3 conv -> BN -> ReLU; reference in float64
    f = model.fuser
    x = torch.cat([out["e_img_bev"], out["e_lidar_bev"]], 1).double()  # (B, 32 + 64, Y, X), camera first
    conv = torch.nn.functional.conv2d(x, f.conv.weight.double(), padding=1)
    mean, var = f.bn.running_mean.double()[:, None, None], f.bn.running_var.double()[:, None, None]
    weight, bias = f.bn.weight.double()[:, None, None], f.bn.bias.double()[:, None, None]
    ref = (conv - mean) / (var + f.bn.eps).sqrt() * weight + bias
    ref = ref.clamp(min=0)
    assert torch.allclose(out["bev"].double(), ref, atol=1e-4)

    plain = _build(_parts(tiny, *ALL_PARTS[:-1]))
    with torch.no_grad():
        out2 = plain(batch)
    assert torch.equal(out2["bev"], torch.cat([out2["e_img_bev"], out2["e_lidar_bev"]], 1))  # (B, 32 + 64, Y, X)


def test_masked_inputs_as_keywords_are_used_and_the_batch_is_untouched(batch, fused):
    model, full = fused
    ref = _clone(batch)
    with torch.no_grad():
        img = batch["img"].clone()
        img[0, 1] = 0.0  # mask out camera 1 of sample 0 entirely
        masked_img = model(batch, img=img)
        keep = batch["voxel_coords"][:, 0] == 0  # drop every voxel of sample 1
        masked_vox = model(batch, voxels=batch["voxels"][keep], num_points=batch["num_points"][keep],
                           voxel_coords=batch["voxel_coords"][keep])
        # the reference: the same inputs put into a copy of the batch
        swapped = model({**batch, "img": img})
    _assert_same_batch(batch, ref)

    for k in full:
        a, b = masked_img[k], swapped[k]
        assert all(torch.equal(x, y) for x, y in zip(a, b)) if isinstance(a, list) else torch.equal(a, b), k
    # the zeroed camera changes sample 0's image embedding, nothing of sample 1, and nothing of the lidar branch
    assert not torch.allclose(masked_img["e_img_bev"][0], full["e_img_bev"][0])
    assert not torch.allclose(masked_img["e_per"][0, 1], full["e_per"][0, 1])
    assert torch.allclose(masked_img["e_per"][0, 0], full["e_per"][0, 0], atol=1e-6)  # camera 0 is its own
    assert torch.allclose(masked_img["e_img_bev"][1], full["e_img_bev"][1], atol=1e-6)
    assert torch.equal(masked_img["e_lidar_bev"], full["e_lidar_bev"])

    # without sample 1's voxels its lidar map is empty (no active site anywhere: exactly zero), sample 0's is
    # unchanged, and the camera branch does not see the change
    assert torch.equal(masked_vox["e_lidar_bev"][1], torch.zeros_like(full["e_lidar_bev"][1]))
    assert torch.allclose(masked_vox["e_lidar_bev"][0], full["e_lidar_bev"][0], atol=1e-5)
    assert torch.equal(masked_vox["e_img_bev"], full["e_img_bev"])


def test_sparse_depth_keyword_replaces_the_batch_points(tiny, batch):
    vt = dict(copy.deepcopy(tiny.model.embedding.view_transform), depth_input=True)
    model = _build(_parts(tiny, "img_backbone", "img_neck", view_transform=vt))
    ref = _clone(batch)
    with torch.no_grad():
        from_points = model(batch)
        depth = project_points_to_depth(batch["points"], batch["cam_intrinsic"], batch["cam2lidar"],
                                        batch["img_aug_matrix"], batch["lidar_aug_matrix"], tiny.image_size)
        assert (depth > 0).sum() > 100  # the random points do reach the cameras
        given = model(batch, sparse_depth=depth)
        empty = model(batch, sparse_depth=torch.zeros_like(depth))
        no_points = model({**batch, "points": [p[:0] for p in batch["points"]]})
    _assert_same_batch(batch, ref)
    assert torch.allclose(given["e_img_bev"], from_points["e_img_bev"], atol=1e-6)
    assert torch.allclose(empty["e_img_bev"], no_points["e_img_bev"], atol=1e-6)
    assert not torch.allclose(empty["e_img_bev"], from_points["e_img_bev"])


def test_custom_encoder_through_custom_imports_composes(tiny, batch, tmp_path):
    """A user's encoder in a plugin module, made visible by ``custom_imports`` and swapped in by a config
    that inherits the tiny model: the registry's custom-encoder path, end to end through the embedding."""
    name = f"UserEncoder_{uuid.uuid4().hex[:8]}"
    module = f"user_encoders_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(f"""
        from torch import nn
        from nsmae.registry import MODELS

        @MODELS.register_module(name="{name}")
        class UserEncoder(nn.Module):
            def __init__(self, widths=(32, 64)):
                super().__init__()
                self.s8 = nn.Conv2d(3, widths[0], 8, stride=8)  # stride 8
                self.s16 = nn.Conv2d(widths[0], widths[1], 2, stride=2)  # stride 16

            def forward(self, x):
                a = self.s8(x)
                return a, self.s16(a)
    """))
    (tmp_path / "cfg.py").write_text(textwrap.dedent(f"""
        _base_ = [{str(TINY)!r}]
        custom_imports = dict(imports=[{module!r}], allow_failed_imports=False)
        model = dict(embedding=dict(img_backbone=dict(_delete_=True, type={name!r}, widths=[32, 64])))
    """))
    cfg = Config.fromfile(str(tmp_path / "cfg.py"))
    model = _build(cfg.model.embedding).train()
    assert type(model.img_backbone).__name__ == "UserEncoder" and MODELS.get(name) is type(model.img_backbone)
    out = model(batch)
    for k, shape in SHAPES.items():
        assert tuple(out[k].shape) == shape, k
    out["bev"].square().mean().backward()
    grad = model.img_backbone.s8.weight.grad
    assert grad is not None and grad.abs().sum() > 0  # the gradient reaches the user's weights through LSS


def test_bev_grid_mismatch_names_both_shapes(tiny):
    vt = copy.deepcopy(tiny.model.embedding.view_transform)
    # its own geometry of 0.5 m voxels along x: 2 m cells at bev_stride 4, 32 along x; the lidar grid has 64
    vt["geometry"] = dict(tiny.geometry, voxel_size=[0.5, 0.25, 0.2])
    # Caught when the model is built, before any data is loaded...
    with pytest.raises(BuildError, match=r"camera BEV map is \(64, 32\) \(Y, X\) but the lidar BEV map is \(64, 64\)"):
        _build(_parts(tiny, *ALL_PARTS[:-1], view_transform=vt))
    # ... and (same check) at forward, for custom parts that do not state their grid.
    with pytest.raises(ConfigError, match=r"camera BEV map is \(32, 32\) \(Y, X\) but the lidar BEV map is \(32, 16\)"):
        EmbeddingNetwork._check_grids((32, 32), (32, 16))


def test_missing_parts_are_named(tiny):
    with pytest.raises(ConfigError, match="img_backbone is set but view_transform is not"):
        EmbeddingNetwork(**{k: v for k, v in _parts(tiny, "img_backbone", "img_neck").items() if k != "type"})
    with pytest.raises(ConfigError, match="pts_middle_encoder is set but pts_voxel_encoder is not"):
        EmbeddingNetwork(pts_middle_encoder=copy.deepcopy(tiny.model.embedding.pts_middle_encoder))
    with pytest.raises(ConfigError, match="needs a camera branch .* a lidar branch"):
        EmbeddingNetwork(fuser=copy.deepcopy(tiny.model.embedding.fuser))
    # through the registry the ConfigError is kept as the cause, with the config path added
    with pytest.raises(BuildError, match=r"EmbeddingNetwork at config path model.embedding .*view_transform") as info:
        MODELS.build(_parts(tiny, "img_backbone"), path="model.embedding")
    assert isinstance(info.value.__cause__, ConfigError)


def _swin_t_without_head() -> int:
    """Swin-T's published size (28,288,354 parameters with its ImageNet-1k head) less the 768 -> 1000 head and
    the final LayerNorm, plus the LayerNorms on the three returned stages (192, 384, 768 channels)."""
    return 28_288_354 - (768 * 1000 + 1000) - 2 * 768 + 2 * (192 + 384 + 768)


def _conv_bn(c_in: int, c_out: int, k: int) -> int:
    """A bias-free k x k conv + BN (weight, bias)."""
    return c_in * c_out * k * k + 2 * c_out


def _sparse_encoder() -> int:
    """BEVFusion's SparseEncoder: subm 5 -> 16, stages of 2 basic blocks (2 x 3x3x3 conv + BN) and a strided
    3x3x3 conv (16-32-64-128), conv_out (3, 1, 1) 128 -> 128, all convs bias-free, 27 kernel offsets."""
    block = lambda c: 2 * (27 * c * c + 2 * c)  # noqa: E731
    down = lambda a, b: 27 * a * b + 2 * b  # noqa: E731
    return (27 * 5 * 16 + 2 * 16 + 2 * block(16) + down(16, 32) + 2 * block(32) + down(32, 64)
            + 2 * block(64) + down(64, 128) + 2 * block(128) + 3 * 128 * 128 + 2 * 128)


def test_paper_config_builds_with_matching_180x180_grids():
    cfg = Config.fromfile(str(PAPER))
    assert cfg.model.type == "BEVFusion" and cfg.model.embedding == cfg.embedding
    model = MODELS.build(cfg.model.embedding, context=config_context(cfg))
    assert model.view_transform.xbound == [-54.0, 54.0, 0.3]  # the geometry's 0.075 m voxels at 8 / 2 per cell
    assert model.view_transform.bev_size == (180, 180)  # 0.3 m cells over 108 m, downsampled by 2
    assert tuple(model.pts_middle_encoder.output_shape) == (2, 180, 180)  # 1440 / 8, z 41 -> 2
    assert model.view_transform.D == 118 and model.view_transform.feature_size == (32, 88)
    assert model.view_transform.bev_channels == 80 and model.pts_middle_encoder.out_channels == 256
    counts = {name: sum(p.numel() for p in getattr(model, name).parameters())
              for name in ("img_backbone", "img_neck", "view_transform", "pts_voxel_encoder", "pts_middle_encoder",
                           "fuser")}
    assert counts == {
        "img_backbone": _swin_t_without_head(),
        # two levels: 1x1 on [finer; upsampled coarser] (192 + 256, 384 + 768 channels) and a 3x3 256 -> 256
        "img_neck": _conv_bn(192 + 256, 256, 1) + _conv_bn(384 + 768, 256, 1) + 2 * _conv_bn(256, 256, 3),
        # BEVFusion's DepthLSSTransform: the depth input's 1x1 1 -> 8, 5x5 8 -> 32, 5x5 32 -> 64 conv-BN-ReLUs; the
        # depth net's 3x3 (256 + 64) -> 256, 3x3 256 -> 256 conv-BN-ReLUs and 1x1 256 -> 118 + 80 with bias; three
        # 3x3 conv-BN-ReLU 80 -> 80 downsampling
        "view_transform": _conv_bn(1, 8, 1) + _conv_bn(8, 32, 5) + _conv_bn(32, 64, 5) + _conv_bn(256 + 64, 256, 3)
        + _conv_bn(256, 256, 3) + 256 * 198 + 198 + 3 * _conv_bn(80, 80, 3),
        "pts_voxel_encoder": 0,
        "pts_middle_encoder": _sparse_encoder(),
        "fuser": _conv_bn(80 + 256, 256, 3),
    }
    assert 30e6 < sum(counts.values()) < 36e6  # about 33 M, as BEVFusion's camera + lidar embedding
