"""Every paper-scale config (docs/method.md, "Results to reproduce") builds, reads the real frames, trains one step.

The configs are the non-``_base_`` files of ``configs/`` whose train data is not the embedded ``data/synthetic``
(BEVFusion / BEVDet / CenterPoint on nuScenes, the label-efficient and ablation rows, VFF-SECOND on KITTI). Each is
pointed at the real sample frames of ``../shared/data``:

- nuScenes (``data/nuscenes``): the mmdetection3d demo keyframe, copied with its six images and its sweep into a
  temporary root and converted with ``convert_mmdet3d_info_json`` as a one-sample ``train`` split (and the same sample
  as ``val``). The demo comes without the nuScenes map expansion, so the converter gives it no map; for the configs
  with a map head the test writes an ALL-ZERO raster (every layer empty, i.e. "no road here") as the sample's
  ``map`` entry. The pipeline's ``LoadMapMasks`` then reads and warps it as it would a real raster, and the focal
  loss against an all-background target is finite and non-zero, which is what one step can check. The demo lists no
  previous sweeps, so the 9-sweep configs load the keyframe alone.
- KITTI (``data/kitti``): ``kitti_object_3frames`` converted with ``convert_kitti`` (one ``train`` split of three).

Fast tests (no training step): the paper's settings read from each config and checked against docs/method.md
("Hyper-parameters") written out here (optimiser, schedule, batch, masking, loss weights, geometry, label ratios
and the iteration count of the label-efficient runs, the heads and metric of each task); each config's model
builds and one item goes through its train pipeline at the paper's tensor sizes; each NS-MAE fine-tune's
``load_from`` names the export path of an existing pre-train config with the same embedding, and that export loads
with only ``decoder.*`` / ``heads.*`` new.

Slow tests (``-m slow``): ONE training step (train pipeline, batch of one, ``model.loss``, backward) per group of
configs that build the same network on the same pipeline: ``load_from``, ``label_ratio``, schedule and evaluator do
not change the step, and a detection config and its segmentation twin (same embedding, decoder and pipeline) share
the step of one model with both heads, whose losses are both checked: 16 steps, about 4 minutes with one thread on
2 cores (7.7 GB peak); peak memory and time per config are in ``benchmarks/bench_paper_configs.py``, not here.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae import register_all_modules
from nsmae.apis import build_dataset, build_model, config_context
from nsmae.config import Config
from nsmae.registry import FUNCTIONS, MODELS
from nsmae.runner.checkpoint import load_weights
from nsmae.structures import MAP_LAYERS, Geometry

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data"
NUSC = DATA / "mmdet3d_demo_nuscenes_sample"
NUSC_INFO = "n015-2018-07-24-11-22-45+0800.pkl.json"
KITTI = DATA / "kitti_object_3frames"
CONFIGS = REPO / "configs"
REAL_ROOTS = ("data/nuscenes", "data/kitti")

register_all_modules()


# ------------------------------------------------------------------------------------------- the configs
@functools.cache
def _load(path: str) -> Config:
    return Config.fromfile(path)


def _cfg(path: Path) -> Config:
    """A private copy of the config (the cached one is never changed)."""
    return copy.deepcopy(_load(str(path)))


def _paper_configs() -> list[Path]:
    out = []
    for p in sorted(CONFIGS.rglob("*.py")):
        if "_base_" in p.relative_to(CONFIGS).parts:
            continue
        ds = (_load(str(p)).get("train_dataloader") or {}).get("dataset") or {}
        # robot-log configs (McapDataset) are not the paper's: tests/datasets/mcap/test_own_recording.py runs them
        if ds and ds.get("data_root") != "data/synthetic" and ds.get("type") != "McapDataset":
            out.append(p)
    return out


PAPER = _paper_configs()
IDS = [str(p.relative_to(CONFIGS)) for p in PAPER]


def _plain(x):
    return x.to_dict() if hasattr(x, "to_dict") else copy.deepcopy(x)


def _data_root(cfg: Config) -> str:
    return cfg.train_dataloader.dataset.data_root


def _steps(cfg: Config, split: str = "train_dataloader") -> list[dict]:
    return [_plain(s) for s in cfg[split]["dataset"]["pipeline"]]


def _step(cfg: Config, kind: str, split: str = "train_dataloader") -> dict | None:
    found = [s for s in _steps(cfg, split) if s["type"] == kind]
    return found[0] if found else None


def _embedding(cfg: Config) -> dict:
    """The embedding network's config, parts set to None left out (they build nothing)."""
    m = _plain(cfg.model)
    emb = m["detector"]["embedding"] if m["type"] == "NSMAEPretrainer" else m["embedding"]
    return {k: v for k, v in emb.items() if v is not None}


def test_the_paper_configs_are_found_and_all_have_real_frames():
    names = {p.name for p in PAPER}
    for expected in ("bevfusion-swint_9sweeps-256x704_20e_nuscenes.py",
                     "bevfusion-swint_1sweep-128x352_20e_nuscenes.py",
                     "bevdet-swint_20e_nuscenes.py", "bevdet-swint_40e_nuscenes.py",
                     "centerpoint_voxel0075_9sweeps_20e_nuscenes.py",
                     "bevfusion-swint_seg_9sweeps-256x704_20e_nuscenes.py",
                     "nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py", "vff-second_kitti.py",
                     "nsmae_vff-second_pretrain_kitti.py", "default_mask_color-depth-per-bev.py"):
        assert expected in names
    assert len([p for p in PAPER if "ablation_paper" in p.parts]) == 7
    assert len([p for p in PAPER if "label_efficient" in p.parts]) == 12
    for p in PAPER:
        root = _data_root(_load(str(p)))
        assert root in REAL_ROOTS, f"{p}: no real sample frames for data_root {root}"


# ------------------------------------------------------------------------------------------- the paper's settings
NUSC_TRAIN_KEYFRAMES = 28130  # nuScenes v1.0-trainval train split
GPUS = 8  # the paper: 8 V100, total batch 16


def _expected_label_ratio(name: str) -> float | None:
    for pct in (1, 5, 10):
        if f"-{pct}pct_" in name:
            return pct / 100
    return None


def _check_optimiser(cfg: Config, lr: float, clip: float):
    opt = cfg.optim_wrapper["optimizer"]
    assert (opt["type"], opt["lr"], opt["weight_decay"]) == ("AdamW", lr, 0.01)
    assert cfg.optim_wrapper["clip_grad"]["max_norm"] == clip
    assert cfg.param_scheduler["type"] == "OneCycleLR" and cfg.param_scheduler["max_lr"] == lr


def _check_pretrain(cfg: Config, path: Path):
    m = cfg.model
    name = path.name
    _check_optimiser(cfg, 1e-4, 35)
    assert cfg.train_cfg["by_epoch"] and cfg.train_cfg["max_epochs"] == 50
    if _data_root(cfg) == "data/nuscenes":
        assert cfg.train_dataloader["batch_size"] * GPUS == 16
    maskers = {k: v for k, v in (m.get("maskers") or {}).items() if v}
    losses = {k: v for k, v in (m.get("losses") or {}).items() if v}
    heads = {k for k, v in (m.get("render_heads") or {}).items() if v}
    if "ablation_paper" in path.parts:  # the row's name says what it has (Table 6)
        # "no mask" rows mask neither images nor voxels; the depth-aware LSS's lidar depth input (the D^PER
        # targets) is 90 % masked in every row
        assert bool({"img", "voxel"} & set(maskers)) == ("nomask" not in name), name
        assert maskers["depth"] == dict(type="DepthPointMasker", ratio=0.9), name
        targets = path.stem.split("_")[-1]  # color / depth-per / depth-bev / depth-per-bev / color-depth-per-bev
        want = {k for k, tag in (("color", "color"), ("depth_per", "per"), ("depth_bev", "bev")) if tag in targets}
        assert set(losses) == want, name
        assert _embedding(cfg) == _embedding(_load(str(CONFIGS / "nsmae" /
                                                     "nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py")))
    if "img" in maskers:
        h = _step(cfg, "ImageAug3D")["final_dim"][0]
        assert maskers["img"]["ratio"] == 0.5 and maskers["img"]["patch_size"] == (4 if h == 128 else 8)
    if _embedding(cfg).get("view_transform") and _embedding(cfg)["view_transform"].get("depth_input"):
        assert maskers["depth"] == dict(type="DepthPointMasker", ratio=0.9), name  # SPEC: 90 % of the depth input
    if "voxel" in maskers:
        assert maskers["voxel"]["type"] in ("VoxelMasker", "RangeAwareVoxelMasker")
        if maskers["voxel"]["type"] == "VoxelMasker":
            assert maskers["voxel"]["ratio"] == 0.9
    p_of = {"color": 2, "depth_per": 1, "depth_bev": 1}
    weight_of = {"color": 1e4, "depth_per": 1e-2, "depth_bev": 1e-2}
    for k, loss in losses.items():
        assert loss["p"] == p_of[k] and loss["modality"] == k
        if _data_root(cfg) == "data/nuscenes":
            assert loss["weight"] == weight_of[k], (k, loss["weight"])
    # what is validated, selected and early-stopped on is a view that is rendered
    evaluators = cfg.val_evaluator if isinstance(cfg.val_evaluator, list) else [cfg.val_evaluator]
    views = {v for e in evaluators for v in e.get("views", ("per",))}
    assert views <= heads
    for key in (cfg.checkpoint.get("save_best"), (cfg.get("early_stopping") or {}).get("monitor")):
        assert key is None or key.split("/")[0] in views


def _check_finetune(cfg: Config, path: Path):
    name = path.name
    m = cfg.model
    heads = {k for k, v in m["heads"].items() if v}
    if _data_root(cfg) == "data/kitti":
        _check_optimiser(cfg, 3e-3, 10)
        assert cfg.train_cfg["max_epochs"] == 80
        assert heads == {"object"} and cfg.val_evaluator["type"] == "KittiMetric"
        return
    _check_optimiser(cfg, 1e-4, 35)
    assert cfg.train_dataloader["dataset"]["type"] == "MultiModalDataset"  # no CBGS wrapper
    assert cfg.train_dataloader["batch_size"] * GPUS == 16
    ratio = _expected_label_ratio(name)
    assert cfg.train_dataloader["dataset"].get("label_ratio") == ratio
    epochs = 40 if "_40e_" in name else 20
    if ratio is None:
        assert cfg.train_cfg["by_epoch"] and cfg.train_cfg["max_epochs"] == epochs
    else:  # the 100 % run's iterations, counted here: a rank gets ceil(n / 8) samples, 2 per batch
        assert cfg.train_dataloader["dataset"]["label_seed"] == 0
        iters = epochs * math.ceil(math.ceil(NUSC_TRAIN_KEYFRAMES / GPUS) / 2)
        assert iters == 35180
        assert not cfg.train_cfg["by_epoch"] and cfg.train_cfg["max_iters"] == iters
    if "_seg_" in name:
        assert heads == {"map"} and cfg.val_evaluator["type"] == "BEVSegMetric"
        assert cfg.checkpoint["save_best"] == "mIoU"
        # the map grid is the geometry's: BEVFusion's [-50, 50] m at 0.5 m, stated once in the dataset base
        geometry = Geometry.build(cfg.geometry)
        assert geometry.map_range == (-50.0, -50.0, 50.0, 50.0) and geometry.map_resolution == 0.5
        assert geometry.map_shape == (200, 200)
        assert not {"output_range", "input_range", "resolution"} & set(m["heads"]["map"])
    else:
        assert heads == {"object"} and cfg.val_evaluator["type"] == "NuScenesMetric"
        assert cfg.checkpoint["save_best"] == "NDS"
    model_type = next(t for tag, t in (("bevdet", "BEVDet"), ("centerpoint", "CenterPoint"), ("bevfusion", "BEVFusion"))
                      if name.startswith(tag))
    assert m["type"] == model_type


def _check_nuscenes_geometry(cfg: Config, path: Path):
    # Table 1's two inputs; the Table 6 rows are all the 1-sweep 128 x 352 one
    small = "1sweep-128x352" in path.name or "ablation_paper" in path.parts
    emb = _embedding(cfg)
    geometry = Geometry.build(cfg.geometry)
    assert geometry.point_cloud_range == (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    assert geometry.voxel_size == (0.075, 0.075, 0.2)
    for split in ("train_dataloader", "val_dataloader"):
        vox = _step(cfg, "Voxelize", split)
        assert "point_cloud_range" not in vox and "voxel_size" not in vox  # the dataset hands the geometry down
        pts = _step(cfg, "LoadPoints", split)
        assert pts["max_sweeps"] == (0 if small else 9)
    if emb.get("pts_middle_encoder"):
        assert "sparse_shape" not in emb["pts_middle_encoder"]
        assert geometry.sparse_shape == (41, 1440, 1440)
    if emb.get("view_transform"):
        size = [128, 352] if small else [256, 704]
        for split in ("train_dataloader", "val_dataloader"):
            assert _step(cfg, "ImageAug3D", split)["final_dim"] == size
        vt = emb["view_transform"]
        assert vt["image_size"] == size and vt["feature_size"] == [size[0] // 8, size[1] // 8]
        assert vt["dbound"] == [1.0, 60.0, 0.5]
        test_resize = _step(cfg, "ImageAug3D", "val_dataloader")["resize_lim"]
        assert test_resize == [0.48 * size[0] / 256] * 2  # 1600 x 900 * 0.48 = 768 x 432, cropped to 704 wide


@pytest.mark.parametrize("path", PAPER, ids=IDS)
def test_paper_settings(path):
    cfg = _cfg(path)
    if cfg.model["type"] == "NSMAEPretrainer":
        _check_pretrain(cfg, path)
    else:
        _check_finetune(cfg, path)
    if _data_root(cfg) == "data/nuscenes":
        _check_nuscenes_geometry(cfg, path)
    load_from = cfg.get("load_from")
    if cfg.model["type"] == "NSMAEPretrainer" or "_nsmae_" not in path.name:
        assert load_from is None
        return
    # an NS-MAE fine-tune reads the export of an existing pre-train config with the same embedding
    assert load_from.startswith("work_dirs/") and load_from.endswith("/embedding.pth"), load_from
    pre = CONFIGS / "nsmae" / f"{Path(load_from).parent.name}.py"
    assert pre.is_file(), f"{path}: load_from {load_from} names no pre-train config ({pre} is missing)"
    pre_cfg = _cfg(pre)
    assert pre_cfg.model["detector"]["type"] == cfg.model["type"]
    assert _embedding(pre_cfg) == _embedding(cfg)
    # ... and sees the input the embedding was pre-trained on
    assert _data_root(pre_cfg) == _data_root(cfg)
    assert _step(pre_cfg, "LoadPoints") == _step(cfg, "LoadPoints")
    if _step(cfg, "ImageAug3D") is not None:
        assert _step(pre_cfg, "ImageAug3D") == _step(cfg, "ImageAug3D")


# ------------------------------------------------------------------------------------------- the real frames
def _zero_map(root: Path, token: str) -> dict:
    """An all-zero BEVFusion-grid raster (six empty layers on [-50, 50] m at 0.5 m) and the info's map entry."""
    rel = f"maps/nsmae/{token}.npz"
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(root / rel, masks=np.zeros((len(MAP_LAYERS), 200, 200), np.uint8))
    return {"path": rel, "range": [-50.0, -50.0, 50.0, 50.0], "resolution": 0.5}


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> dict:
    """Per data_root of the configs: (the folder, {'train': info file, 'val': info file}) of real frames."""
    if not NUSC.is_dir() or not KITTI.is_dir():
        pytest.skip(f"shared data {NUSC} / {KITTI} is not available")
    from nsmae.datasets import write_infos
    from nsmae.datasets.converters.kitti import convert_kitti
    from nsmae.datasets.converters.nuscenes import convert_mmdet3d_info_json

    nus = tmp_path_factory.mktemp("nuscenes_demo")
    for f in NUSC.iterdir():  # the images, the sweep and the JSON info (not the pickle); 1.6 MB
        if f.suffix in (".jpg", ".bin", ".json"):
            shutil.copy(f, nus / f.name)
    infos = convert_mmdet3d_info_json(nus / NUSC_INFO, data_root=nus, split="train")
    sample = infos["data_list"][0]
    assert "map" not in sample  # the demo has no map expansion: the test supplies the (empty) raster
    sample["map"] = _zero_map(nus, sample["token"])
    write_infos(nus / "infos_train.json", infos)
    val = copy.deepcopy(infos)
    val["metainfo"]["split"] = "val"
    write_infos(nus / "infos_val.json", val)

    kitti_root = KITTI.resolve()
    kitti_infos = tmp_path_factory.mktemp("kitti_infos")
    convert_kitti(kitti_root, kitti_infos, progress=False)  # no ImageSets/: the three frames are one 'train' split
    return {
        "data/nuscenes": (nus, {"train": nus / "infos_train.json", "val": nus / "infos_val.json"}),
        "data/kitti": (kitti_root, {"train": kitti_infos / "infos_train.json",
                                    "val": kitti_infos / "infos_train.json"}),
    }


def _on_real_frames(cfg: Config, real: dict) -> Config:
    root, anns = real[_data_root(cfg)]
    for split in ("train_dataloader", "val_dataloader", "test_dataloader"):
        if cfg.get(split) is not None:
            ann = anns["train" if split == "train_dataloader" else "val"]
            cfg.merge_from_dict({f"{split}.dataset.data_root": str(root), f"{split}.dataset.ann_file": str(ann),
                                 f"{split}.num_workers": 0})
    return cfg


def _train_item(cfg: Config) -> tuple:
    np.random.seed(0)
    torch.manual_seed(0)
    ds = build_dataset(cfg, "train")
    return ds, ds[0]


@pytest.mark.parametrize("path", PAPER, ids=IDS)
def test_builds_and_reads_a_real_frame_at_paper_size(path, real):
    nusc = _data_root(_load(str(path))) == "data/nuscenes"
    cfg = _on_real_frames(_cfg(path), real)
    model = build_model(cfg)
    assert sum(p.numel() for p in model.parameters()) > 1_000_000
    del model
    ds, item = _train_item(cfg)
    ratio = cfg.train_dataloader.dataset.get("label_ratio")
    if ratio is not None:
        assert ds.label_ratio == ratio and len(ds) == 1  # round(ratio * 1) -> at least one sample
    emb = _embedding(cfg)
    vox = _step(cfg, "Voxelize")
    features = 5 if nusc else 4  # x, y, z, intensity[, time lag]
    assert 0 < len(item["voxels"]) <= vox["max_voxels"]
    assert tuple(item["voxels"].shape[1:]) == (vox["max_num_points"], features)
    vfe = emb.get("pts_voxel_encoder")
    if vfe:
        assert (vfe.get("voxel_encoder") or vfe)["num_features"] == features
    sparse = emb.get("pts_middle_encoder")
    if sparse:  # (z, y, x) inside the encoder's grid (z padded by one)
        assert sparse["in_channels"] == features
        shape = torch.tensor(Geometry.build(cfg.geometry).sparse_shape)
        assert (item["voxel_coords"] >= 0).all() and (item["voxel_coords"] < shape).all()
    assert len(item["gt_bboxes_3d"]) > 0 and len(item["gt_bboxes_3d"]) == len(item["gt_labels_3d"])
    aug = _step(cfg, "ImageAug3D")
    if aug is not None:
        h, w = aug["final_dim"]
        cams = 6 if nusc else 1
        assert item["img"].shape == (cams, h, w, 3)
        depth = _step(cfg, "MakeDepthTargets")
        if depth is not None:
            k = depth["downsample"]
            assert item["depth_per_valid"].shape == (cams, math.ceil(h / k), math.ceil(w / k))
            assert item["depth_per_valid"].any()
    else:
        assert "img" not in item  # lidar-only pipeline
    heads = (cfg.model.get("heads") or {}) if cfg.model["type"] != "NSMAEPretrainer" else {}
    if heads.get("map"):
        assert item["gt_masks_bev"].shape == (6, 200, 200) and not item["gt_masks_bev"].any()


# ------------------------------------------------------------------------------------------- NS-MAE weights load
def _finetune_pairs() -> list[tuple[Path, Path]]:
    pairs, seen = [], set()
    for p in PAPER:
        load_from = _load(str(p)).get("load_from")
        if load_from:
            pre = CONFIGS / "nsmae" / f"{Path(load_from).parent.name}.py"
            key = (pre, json.dumps(_embedding(_load(str(p))), sort_keys=True), json.dumps(
                _plain(_load(str(p)).model), sort_keys=True))
            if key not in seen:
                seen.add(key)
                pairs.append((pre, p))
    return pairs


PAIRS = _finetune_pairs()


@pytest.mark.parametrize("pre, fine", PAIRS, ids=[f.stem for _, f in PAIRS])
def test_nsmae_export_loads_into_the_finetune_config(pre, fine, tmp_path):
    torch.manual_seed(0)
    pretrainer = build_model(_cfg(pre))
    with torch.no_grad():  # recognisable pre-trained values
        for p in pretrainer.embedding.parameters():
            p.add_(0.5)
    path = tmp_path / "embedding.pth"
    pretrainer.export_embedding(path)
    detector = build_model(_cfg(fine))
    report = load_weights(detector, path)
    assert report["unexpected"] == [] and report["shape_mismatch"] == []
    # the decoder and heads start fresh, and so does the fuser where no pre-training loss reached it (BEV depth
    # rendered from the concatenated branch maps, the paper's protocol)
    fresh = ("decoder.", "heads.", *pretrainer.not_pretrained())
    assert report["missing"] and all(k.startswith(fresh) for k in report["missing"])
    own = detector.state_dict()
    for k, v in pretrainer.embedding_state_dict().items():
        assert torch.equal(own[k], v), k


# ------------------------------------------------------------------------------------------- one step per group
def _step_groups() -> list[dict]:
    """Configs grouped by (network without its task heads, train pipeline, data); a detector group's heads are the
    union of its configs' heads (detection + segmentation twins), pre-trainers are grouped only when identical."""
    groups: list[dict] = []
    for p in PAPER:
        cfg = _load(str(p))
        model = _plain(cfg.model)
        heads = {}
        if model["type"] != "NSMAEPretrainer":
            heads = {k: v for k, v in (model.pop("heads") or {}).items() if v}
        key = json.dumps([model, _steps(cfg), _data_root(cfg)], sort_keys=True)
        for g in groups:
            if g["key"] == key and all(g["heads"].get(k, v) == v for k, v in heads.items()):
                g["configs"].append(p)
                g["heads"].update(heads)
                break
        else:
            groups.append({"key": key, "configs": [p], "heads": dict(heads)})
    return groups


GROUPS = _step_groups()
OBJECT_LOSSES = {
    "TransFusionHead": {"loss_heatmap", "loss_cls", "loss_bbox"},
    "CenterHead": {f"loss_{k}_task{t}" for k in ("heatmap", "bbox") for t in range(6)},
    "AnchorHead3D": {"loss_cls", "loss_bbox", "loss_dir"},
}


def _grad(module: torch.nn.Module) -> float:
    return float(sum(p.grad.abs().sum() for p in module.parameters() if p.grad is not None))


@pytest.mark.slow
@pytest.mark.parametrize("group", GROUPS, ids=[g["configs"][0].stem + (f"+{len(g['configs']) - 1}"
                                                                        if len(g["configs"]) > 1 else "")
                                               for g in GROUPS])
def test_one_training_step_on_real_frames(group, real):
    cfg = _on_real_frames(_cfg(group["configs"][0]), real)
    model_cfg = _plain(cfg.model)
    if model_cfg["type"] != "NSMAEPretrainer":
        model_cfg["heads"] = copy.deepcopy(group["heads"])
    torch.manual_seed(0)
    model = MODELS.build(model_cfg, path="model", context=config_context(cfg)).train()
    _, item = _train_item(cfg)
    batch = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])([item])
    losses = model.loss(batch)
    if model_cfg["type"] == "NSMAEPretrainer":
        want = {f"loss_{k}" for k, v in model_cfg["losses"].items() if v}
        assert {k for k in losses if k.startswith("loss")} == want
    else:
        want = set()
        if "object" in group["heads"]:
            want |= OBJECT_LOSSES[group["heads"]["object"]["type"]]
        if "map" in group["heads"]:
            want |= {f"loss_seg_{name}" for name in MAP_LAYERS}
        assert want <= set(losses), sorted(set(losses))
    for k, v in losses.items():
        assert torch.isfinite(v).all(), k
    total = sum(v for k, v in losses.items() if k.startswith("loss"))
    assert total > 0
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # every trained part of the network that a loss reads gets a gradient from this step
    emb = model.embedding
    camera = [n for n in ("img_backbone", "img_neck", "view_transform") if getattr(emb, n, None) is not None]
    rest = [n for n in ("pts_voxel_encoder", "pts_middle_encoder", "fuser") if getattr(emb, n, None) is not None]
    if model_cfg["type"] == "NSMAEPretrainer":  # PER renders from the camera frustum alone, BEV from the fused map
        parts = camera + rest if "bev" in model.render_heads else camera
        parts_of = {f"render_heads.{k}": h for k, h in model.render_heads.items()}
        if "img" in model.maskers:
            parts_of["maskers.img"] = model.maskers["img"]
    else:
        parts = camera + rest
        parts_of = {"decoder": model.decoder, **{f"heads.{k}": h for k, h in model.heads.items()}}
    parts_of.update({f"embedding.{n}": getattr(model.embedding, n) for n in parts})
    for name, module in parts_of.items():
        if any(True for _ in module.parameters()):
            assert _grad(module) > 0, f"{group['configs'][0].name}: no gradient reaches {name}"
