"""The render visualiser: a fresh tiny NS-MAE pre-trainer on a tiny synthetic dataset, drawn as Figs. 4, 6 and 7.

References are worked out here, independently of the code under test: the masked input shown is the
image with the [MASK] token pasted (de-normalised in float64 here), the colour target is the block
mean of the de-normalised image, the rays drawn are the lidar pixels at the depth quantiles, and the
encoder's lidar input is the points of the voxels the masker kept.
"""

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from nsmae.apis.inference import collect_render, load_pretrainer, load_sample_batch
from nsmae.config import Config
from nsmae.errors import CheckpointError, ConfigError, DataError
from nsmae.visualization.render import pick_rays, plot_rays, plot_render_bev, plot_render_cameras, save_figure

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "nsmae" / "nsmae_bevfusion-tiny_pretrain_synthetic.py"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny tensors: one thread is faster, and far steadier when other jobs hold the machine's cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset

    root = tmp_path_factory.mktemp("syn")
    generate_dataset(root, SyntheticConfig(scenes=2, frames_per_scene=1, cameras=2, val_scenes=1, sweeps=0,
                                           lidar_beams=16, azimuth_res=0.8), workers=1, progress=False)
    return root


def _options(root):
    return [f"train_dataloader.dataset.data_root={root}", f"val_dataloader.dataset.data_root={root}"]


@pytest.fixture(scope="module")
def fresh(data_root, tmp_path_factory):
    """A freshly initialised tiny pre-trainer, its checkpoint, its config and one val batch."""
    torch.manual_seed(0)
    model, cfg = load_pretrainer(CONFIG, None, _options(data_root))
    ckpt = tmp_path_factory.mktemp("ckpt") / "fresh.pth"
    torch.save({"state_dict": model.state_dict(), "meta": {}}, ckpt)
    batch = load_sample_batch(cfg, 0, "val")
    return model, cfg, ckpt, batch


@pytest.fixture(scope="module")
def record(fresh):
    model, _, _, batch = fresh
    return collect_render(model, batch, seed=0)


def _cli():
    spec = importlib.util.spec_from_file_location("visualize_render", REPO / "data_tools" / "visualize_render.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def test_cli_writes_three_decodable_pngs(fresh, data_root, tmp_path, capsys):
    _, _, ckpt, _ = fresh
    out = tmp_path / "vis"
    rc = _cli()([str(CONFIG), str(ckpt), "--index", "0", "--out", str(out), "--cfg-options", *_options(data_root)])
    assert rc == 0
    printed = capsys.readouterr().out
    for name in ("render_cameras.png", "render_bev.png", "rays.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 200, name
        assert str(out / name) in printed
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_figures_have_the_papers_panels(record, tmp_path):
    cams = len(record["cam_names"])
    assert cams == 2
    fig = plot_render_cameras(record)
    images = [ax for ax in fig.axes if ax.images]
    assert len(images) == cams * 5  # five image panels per camera (the colour bar draws no image)
    assert [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel() in record["cam_names"]] == record["cam_names"]
    fig = plot_render_bev(record)
    assert sum(1 for ax in fig.axes if ax.get_title()) == 8
    fig = plot_rays(record, num_rays=3)
    curves = [ax for ax in fig.axes if ax.lines and not ax.images]
    assert len(curves) == 3 * 4  # sigma, T, T sigma and the LSS depth distribution per ray
    # every curve panel marks the lidar target depth with a vertical line at the picked ray's target
    rays = pick_rays(record, 3)
    for r, (c, i, j) in enumerate(rays):
        target = float(record["depth_target"][c, i, j])
        xs = [line.get_xdata() for line in curves[4 * r].lines]
        assert any(len(x) == 2 and np.allclose(x, [target, target]) for x in xs)
    path = save_figure(fig, tmp_path / "rays.png")
    assert cv2.imread(str(path)).shape[2] == 3


def test_masked_input_and_colour_target_match_a_float64_reference(fresh, record):
    model, _, _, batch = fresh
    mean = batch["img_norm_mean"][0].double().view(3, 1, 1)
    std = batch["img_norm_std"][0].double().view(3, 1, 1)
    img = batch["img"][0].double()  # (N, 3, H, W) normalised
    patch = model.maskers["img"].patch_size
    mask = torch.from_numpy(record["img_mask"])  # (N, H/s, W/s)
    assert mask.float().mean().item() == pytest.approx(0.5, abs=1e-3)
    full = mask.repeat_interleave(patch, 1).repeat_interleave(patch, 2)[:, None]  # (N, 1, H, W)
    token = model.maskers["img"].mask_token.detach().double()
    tiled = token.repeat(1, img.shape[-2] // patch, img.shape[-1] // patch)  # (3, H, W)
    expected = ((torch.where(full, tiled, img) * std + mean).clamp(0, 1)).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(record["masked_img"], expected, atol=1e-5)
    clean = (img * std + mean).clamp(0, 1).permute(0, 2, 3, 1).numpy()  # (N, H, W, 3)
    np.testing.assert_allclose(record["input_img"], clean, atol=1e-5)
    n, h, w, _ = clean.shape
    gh, gw = record["color_target"].shape[1:3]
    blocks = clean.reshape(n, gh, h // gh, gw, w // gw, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(record["color_target"], blocks, atol=1e-5)
    # the tiny config renders at stride 4 with 4 x 4 patches: each ray's footprint is one patch
    assert (h // gh, patch) == (4, 4)
    np.testing.assert_array_equal(record["ray_masked"], record["img_mask"].astype(np.float32))


def test_lidar_input_is_the_points_of_the_kept_voxels(fresh, record):
    _, _, _, batch = fresh
    num = batch["num_points"].numpy()
    kept = record["kept_points"]
    ratio = record["voxel_mask_ratio"]
    assert ratio == 0.9
    # fewer points than the sample has, each of them a point of one of the sample's voxels
    vox = batch["voxels"].numpy()
    assert 0 < len(kept) < 0.5 * num.sum()
    rows = {tuple(np.round(p, 5)) for p in vox[np.arange(vox.shape[1])[None] < num[:, None]][:, :3]}
    assert all(tuple(np.round(p, 5)) in rows for p in kept)
    # every lidar point of the sample is drawn, and the record's points are its first three columns
    np.testing.assert_array_equal(record["points"], batch["points"][0][:, :3].numpy())


def test_pick_rays_spans_the_target_depths():
    valid = np.zeros((2, 3, 4), bool)
    depth = np.zeros((2, 3, 4), np.float32)
    pixels = [(0, 0, 0, 5.0), (0, 1, 2, 1.0), (1, 2, 3, 30.0), (1, 0, 1, 12.0), (0, 2, 2, 8.0), (1, 1, 1, 20.0)]
    for c, i, j, d in pixels:
        valid[c, i, j], depth[c, i, j] = True, d
    # sorted by depth: 1, 5, 8, 12, 20, 30 m; quantiles 0.1, 0.367, 0.633, 0.9 of the 5 gaps ->
    # positions 0.5, 1.83, 3.17, 4.5 -> indices 0, 2, 3, 4 (half to even) -> 1, 8, 12, 20 m
    rays = pick_rays({"depth_valid": valid, "depth_target": depth}, 4)
    assert rays.tolist() == [[0, 1, 2], [0, 2, 2], [1, 0, 1], [1, 1, 1]]
    with pytest.raises(DataError, match="no perspective pixel with a lidar target"):
        pick_rays({"depth_valid": np.zeros((1, 2, 2), bool), "depth_target": depth[:1, :2, :2]}, 2)


def test_mask_ratio_override_is_applied_and_restored(fresh):
    model, _, _, batch = fresh
    rec = collect_render(model, batch, mask_ratio=0.25, seed=1)
    assert rec["mask_ratio"] == 0.25 and rec["img_mask"].mean() == pytest.approx(0.25, abs=1e-3)
    assert model.maskers["img"].ratio == 0.5
    rec = collect_render(model, batch, mask=False)
    assert rec["img_mask"] is None and rec["mask_ratio"] is None
    np.testing.assert_array_equal(rec["masked_img"], rec["input_img"])
    with pytest.raises(ConfigError, match="mask_ratio must be a number in"):
        collect_render(model, batch, mask_ratio=1.5)


def test_errors_name_the_problem(fresh, data_root, tmp_path, capsys):
    _, cfg, ckpt, _ = fresh
    missing = tmp_path / "nope.pth"
    with pytest.raises(CheckpointError, match=r"nope\.pth does not exist"):
        load_pretrainer(CONFIG, missing, _options(data_root))
    rc = _cli()([str(CONFIG), str(missing), "--out", str(tmp_path / "o"), "--cfg-options", *_options(data_root)])
    assert rc == 2 and "nope.pth does not exist" in capsys.readouterr().err
    detector = Config(dict(cfg), filename="detector.py")
    detector["model"] = dict(cfg["model"]["detector"]["embedding"])
    with pytest.raises(ConfigError, match=r"detector.py: model.type is 'EmbeddingNetwork', not an NSMAEPretrainer"):
        load_pretrainer(detector, ckpt)
    # a checkpoint that does not fit the model is refused by the strict load
    partial = tmp_path / "partial.pth"
    sd = torch.load(ckpt, weights_only=True)["state_dict"]
    torch.save({"state_dict": {k: v for k, v in sd.items() if not k.startswith("render_heads.")}}, partial)
    with pytest.raises(CheckpointError, match=r"\(strict\): missing: render_heads\."):
        load_pretrainer(CONFIG, partial, _options(data_root))
    with pytest.raises(DataError, match="index 7 is out of range"):
        load_sample_batch(cfg, 7, "val")
