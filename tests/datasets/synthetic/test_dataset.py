"""The written synthetic dataset: info schema, labels, sweeps, calibration, determinism, CLI and reruns."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from nsmae import fileio
from nsmae.datasets.synthetic import (
    ATTRIBUTE_NAMES,
    Actors,
    EgoRoute,
    Road,
    Scene,
    SyntheticConfig,
    World,
    generate_dataset,
    render_frame,
)
from nsmae.datasets.synthetic.objects import PARTS
from nsmae.errors import ConfigError
from nsmae.ops import box_overlap_bev
from nsmae.structures import ATTRIBUTES, CLASSES, MAP_LAYERS, NUSCENES_CAMERAS

REPO = Path(__file__).resolve().parents[3]
TINY = dict(scenes=2, frames_per_scene=2, cameras=2, image_size=(32, 88), sweeps=2, val_scenes=1)


def _load_cli():
    spec = importlib.util.spec_from_file_location("create_synthetic", REPO / "data_tools" / "create_synthetic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    cfg = SyntheticConfig(seed=11, **TINY)
    summary = generate_dataset(root, cfg, workers=1, progress=False)
    docs = {s: json.loads((root / f"infos_{s}.json").read_text()) for s in ("train", "val")}
    return root, cfg, summary, docs


def _files(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _mat(m, shape):
    a = np.asarray(m, np.float64)
    assert a.shape == shape
    return a


# ------------------------------------------------------------------------------------------- schema
def test_info_files_follow_the_format(dataset):
    root, cfg, summary, docs = dataset
    assert summary["frames"] == {"train": 2, "val": 2}
    for split, doc in docs.items():
        meta = doc["metainfo"]
        assert meta["version"] == "1.0" and meta["dataset"] == "nsmae-synthetic" and meta["split"] == split
        assert meta["classes"] == list(CLASSES) and meta["map_layers"] == list(MAP_LAYERS)
        assert meta["point_features"] == ["x", "y", "z", "intensity", "ring"] and meta["intensity_range"] == [0.0, 1.0]
        assert meta["cameras"] == list(NUSCENES_CAMERAS[:2]) and isinstance(meta["conventions"], str)
        assert [s["sample_idx"] for s in doc["data_list"]] == list(range(len(doc["data_list"])))
        for s in doc["data_list"]:
            assert set(s) >= {"sample_idx", "token", "scene_token", "frame_idx", "timestamp", "ego2global", "lidar",
                              "sweeps", "cameras", "annos", "map"}
            assert s["token"] == f"{s['scene_token']}_f{s['frame_idx']:04d}"
            assert s["timestamp"] == pytest.approx(s["frame_idx"] * 0.5)
            _mat(s["ego2global"], (4, 4))
            lidar = s["lidar"]
            assert lidar["num_features"] == 5 and lidar["path"] == f"samples/LIDAR_TOP/{s['token']}.bin"
            np.testing.assert_allclose(_mat(lidar["lidar2ego"], (4, 4)),
                                       [[1, 0, 0, 0.94], [0, 1, 0, 0], [0, 0, 1, 1.84],
                                                                         [0, 0, 0, 1]])
            pts = np.fromfile(root / lidar["path"], "<f4").reshape(-1, 5)
            assert len(pts) > 1000 and (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
            assert set(np.unique(pts[:, 4])) <= set(range(32))
            assert len(s["sweeps"]) == 2
            for k, sw in enumerate(s["sweeps"]):
                assert sw["timestamp"] == pytest.approx(s["timestamp"] - 0.05 * (k + 1))  # newest first, 20 Hz
                _mat(sw["sensor2lidar"], (4, 4))
                assert (root / sw["path"]).is_file() and sw["path"].startswith("sweeps/LIDAR_TOP/")
            assert list(s["cameras"]) == meta["cameras"]
            for name, cam in s["cameras"].items():
                assert cam["path"] == f"samples/{name}/{s['token']}.png" and (cam["height"], cam["width"]) == (32, 88)
                K = _mat(cam["cam_intrinsic"], (3, 3))
                assert K[0, 0] > 0 and K[1, 1] > 0 and list(K[2]) == [0, 0, 1]
                cam2lidar = np.linalg.inv(_mat(lidar["lidar2ego"], (4, 4))) @ _mat(cam["cam2ego"], (4, 4))
                np.testing.assert_allclose(cam2lidar,
                                           _mat(cam["cam2lidar"], (4, 4)), atol=1e-12)
                img = cv2.imread(str(root / cam["path"]), cv2.IMREAD_UNCHANGED)
                assert img.shape == (32, 88, 3) and img.dtype == np.uint8 and cam["timestamp"] == s["timestamp"]
            annos = s["annos"]
            M = len(annos["gt_names"])
            assert M > 5
            assert np.asarray(annos["gt_boxes"]).shape == (M, 7) and np.asarray(annos["gt_velocity"]).shape == (M, 2)
            assert all(len(annos[k]) == M for k in ("gt_attrs", "num_lidar_pts", "instance_ids"))
            assert len(set(annos["instance_ids"])) == M
            boxes = np.asarray(annos["gt_boxes"])
            assert (boxes[:, 3:6] > 0).all() and (boxes[:, 6] >= -math.pi).all() and (boxes[:, 6] < math.pi).all()
            mp = s["map"]
            assert mp["range"] == [-50.0, -50.0, 50.0, 50.0] and mp["resolution"] == 0.5
            with np.load(root / mp["path"], allow_pickle=False) as z:
                masks = z["masks"]
            assert masks.shape == (6, 200, 200) and masks.dtype == np.uint8 and set(np.unique(masks)) <= {0, 1}
            assert masks[0].mean() > 0.05  # the ego stands on a road


def test_info_files_pass_the_loader(dataset):
    infos = pytest.importorskip("nsmae.datasets.infos")
    root = dataset[0]
    for split in ("train", "val"):
        infos.load_infos(root / f"infos_{split}.json")


# ------------------------------------------------------------------------------------------- labels
def _to_box_frame(pts, box):
    c, s = math.cos(box[6]), math.sin(box[6])
    d = pts[:, :3].astype(np.float64) - np.asarray(box[:3])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)


def test_labels_are_consistent(dataset):
    root, cfg, _, docs = dataset
    margin = docs["train"]["metainfo"]["num_lidar_pts_margin"]
    frames = docs["train"]["data_list"] + docs["val"]["data_list"]
    total = 0
    for s in frames:
        annos = s["annos"]
        pts = np.fromfile(root / s["lidar"]["path"], "<f4").reshape(-1, 5)
        boxes = np.asarray(annos["gt_boxes"])
        for k, box in enumerate(boxes):  # an independent count, box by box
            inside = np.all(np.abs(_to_box_frame(pts, box)) <= np.asarray(box[3:6]) / 2 + margin, axis=1)
            assert annos["num_lidar_pts"][k] == int(inside.sum())
        total += sum(annos["num_lidar_pts"])
        inter = box_overlap_bev(torch.from_numpy(boxes), torch.from_numpy(boxes), mode="intersection").numpy()
        np.fill_diagonal(inter, 0)
        assert inter.max() == 0
        assert set(annos["gt_names"]) <= set(CLASSES)
        for name, attr in zip(annos["gt_names"], annos["gt_attrs"]):
            assert attr in ATTRIBUTES or attr == ""
            assert (attr == "") == (name in ("barrier", "traffic_cone"))
        assert np.all(np.hypot(boxes[:, 0], boxes[:, 1]) <= cfg.label_range)
    assert total > 500


def test_velocities_match_displacements(dataset):
    _, cfg, _, docs = dataset
    by_scene = {}
    for s in docs["train"]["data_list"] + docs["val"]["data_list"]:
        by_scene.setdefault(s["scene_token"], []).append(s)
    checked = 0
    for frames in by_scene.values():
        frames.sort(key=lambda s: s["frame_idx"])
        for a, b in zip(frames[:-1], frames[1:]):
            dt = b["timestamp"] - a["timestamp"]
            la = np.asarray(a["ego2global"]) @ np.asarray(a["lidar"]["lidar2ego"])
            lb = np.asarray(b["ego2global"]) @ np.asarray(b["lidar"]["lidar2ego"])
            ida = {i: k for k, i in enumerate(a["annos"]["instance_ids"])}
            for kb, inst in enumerate(b["annos"]["instance_ids"]):
                if inst not in ida:
                    continue
                ka = ida[inst]
                pa = la @ np.append(a["annos"]["gt_boxes"][ka][:3], 1.0)
                pb = lb @ np.append(b["annos"]["gt_boxes"][kb][:3], 1.0)
                v_global = (pb - pa)[:2] / dt
                v_lidar = np.linalg.inv(la)[:2, :2] @ v_global  # velocities live in the frame's lidar axes
                np.testing.assert_allclose(v_lidar, a["annos"]["gt_velocity"][ka], atol=1e-4)
                checked += 1
    assert checked > 20


# --------------------------------------------------------------------- hand-built scene: sweeps, camera
def _hand_scene(label="car", size=(4.5, 1.9, 1.6)):
    road = Road(origin=(0.0, 0.0), angle=0.3, lanes=2, lane_width=3.5, sidewalk_right=3.0, sidewalk_left=3.0)
    route = EgoRoute(road=0, u=-1.75, s0=0.0, speed=8.0, lane=0)
    ahead = road.point(25.0, -1.75)  # parked in the ego's lane, 25 m ahead at t = 0
    actors = Actors.make(labels=[CLASSES.index(label)], sizes=[size], p0=ahead[None], yaws=[road.angle],
                         attrs=[ATTRIBUTE_NAMES.index("vehicle.parked")], colours=(0.7, 0.1, 0.1))
    return Scene(index=3, world=World(roads=(road,)), route=route, actors=actors)


def test_sweeps_map_static_points_onto_the_keyframe(tmp_path):
    cfg = SyntheticConfig(scenes=1, frames_per_scene=2, cameras=1, image_size=(32, 88), sweeps=3, noise=False)
    info, _ = render_frame(cfg, _hand_scene("bus", (11.0, 2.9, 3.4)), 1, tmp_path)  # a body and a roof unit
    box = np.asarray(info["annos"]["gt_boxes"][0])
    assert len(info["sweeps"]) == 3
    for k, sw in enumerate(info["sweeps"]):
        assert sw["timestamp"] == pytest.approx(info["timestamp"] - 0.05 * (k + 1))
        pts = np.fromfile(tmp_path / sw["path"], "<f4").reshape(-1, 5).astype(np.float64)
        T = np.asarray(sw["sensor2lidar"])
        mapped = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
        local = _to_box_frame(mapped, box)
        near = np.all(np.abs(local) <= box[3:6] / 2 + 0.3, axis=1) & (local[:, 2] > -box[5] / 2 + 0.05)
        assert near.sum() > 20
        # On the surface of one of the parked bus's parts (PARTS: fractions of its box) in the keyframe's lidar
        # frame (the ego moved 0.4 m per sweep): the part's box-relative |offset| peaks at 1 on some axis.
        p = local[near] + np.array([0.0, 0.0, box[5] / 2])  # z from the bottom
        on_surface = np.zeros(len(p), bool)
        for _, x0, x1, y0, y1, z0, z1 in PARTS["bus"]:
            lo, hi = box[3:6] * [x0, y0, z0], box[3:6] * [x1, y1, z1]
            rel = np.abs(p - (lo + hi) / 2) / ((hi - lo) / 2)
            on_surface |= np.abs(rel.max(axis=1) - 1.0) <= 2e-4
        assert on_surface.all(), f"{(~on_surface).sum()} of {len(p)} points are on no part's surface"


def test_known_point_projects_onto_its_object(tmp_path):
    cfg = SyntheticConfig(scenes=1, frames_per_scene=1, cameras=1, image_size=(96, 256), sweeps=0, noise=False)
    info, arrays = render_frame(cfg, _hand_scene(), 0, tmp_path, return_arrays=True)
    cam = info["cameras"]["CAM_FRONT"]
    box = np.asarray(info["annos"]["gt_boxes"][0])
    c, s = math.cos(box[6]), math.sin(box[6])
    back = box[:3] - np.array([c, s, 0.0]) * box[3] / 2  # centre of the back face, lidar frame
    lidar2cam = np.linalg.inv(np.asarray(cam["cam2lidar"]))
    q = lidar2cam @ np.append(back, 1.0)
    uv = np.asarray(cam["cam_intrinsic"]) @ q[:3] / q[2]
    u, v = int(round(uv[0])), int(round(uv[1]))
    out = arrays["CAM_FRONT"]
    hit = out["hit"][v, u]
    assert hit >= 0 and arrays["solids"].owners[hit] == 0
    np.testing.assert_allclose(out["depth"][v, u], q[2], atol=1e-3)  # the face is square to the optical axis
    # The lidar sees the same car, and its returns land inside the labelled box.
    pts = arrays["lidar"]["points"]
    on_car = arrays["solids"].owners[np.maximum(arrays["lidar"]["hit"], 0)] == 0
    on_car &= arrays["lidar"]["hit"] >= 0
    assert on_car.sum() > 20 and info["annos"]["num_lidar_pts"][0] >= on_car.sum()
    assert np.all(np.abs(_to_box_frame(pts[on_car], box)) <= box[3:6] / 2 + 1e-4)


# ------------------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_any_workers_different_seed_differs(tmp_path):
    cfg = SyntheticConfig(seed=7, **dict(TINY, scenes=1, val_scenes=0))
    generate_dataset(tmp_path / "a", cfg, workers=2, progress=False)
    generate_dataset(tmp_path / "b", cfg, workers=1, progress=False)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) > 10
    assert all(a[k] == b[k] for k in a)
    generate_dataset(tmp_path / "c", SyntheticConfig(seed=8, **dict(TINY, scenes=1, val_scenes=0)), workers=1,
                     progress=False)
    c = _files(tmp_path / "c")
    assert a["infos_train.json"] != c["infos_train.json"]
    assert a["samples/CAM_FRONT/s0000_f0000.png"] != c["samples/CAM_FRONT/s0000_f0000.png"]


def test_rerun_replaces_and_interruption_keeps_old_infos(tmp_path, monkeypatch):
    cfg2 = SyntheticConfig(seed=1, **TINY)
    generate_dataset(tmp_path, cfg2, workers=1, progress=False)
    assert (tmp_path / "samples/CAM_FRONT/s0001_f0001.png").is_file()
    cfg1 = SyntheticConfig(seed=1, **dict(TINY, scenes=1, val_scenes=0))
    generate_dataset(tmp_path, cfg1, workers=1, progress=False)
    names = {p.name for p in tmp_path.rglob("*") if p.is_file()}
    assert not any(n.startswith("s0001") for n in names)  # files of the earlier, larger run are gone
    assert not any(n.endswith(".tmp") for n in names)
    before = (tmp_path / "infos_train.json").read_bytes()

    real = fileio._replace

    def crash(src, dst):
        if Path(dst).name.startswith("infos_"):
            raise KeyboardInterrupt("interrupted")
        real(src, dst)

    monkeypatch.setattr(fileio, "_replace", crash)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path, SyntheticConfig(seed=2, **dict(TINY, scenes=1, val_scenes=0)), workers=1,
                         progress=False)
    assert (tmp_path / "infos_train.json").read_bytes() == before
    json.loads(before)


# ---------------------------------------------------------------------------------------- CLI, errors
def test_cli_writes_and_reports(tmp_path, capsys):
    cli = _load_cli()
    rc = cli.main(["--out", str(tmp_path / "d"), "--scenes", "1", "--frames-per-scene", "1", "--cameras", "1",
                   "--image-size", "24", "64", "--sweeps", "0", "--seed", "3", "--no-progress", "--no-noise"])
    assert rc == 0
    out = capsys.readouterr().out
    assert f"wrote 1 frames (1 train, 0 val) to {tmp_path / 'd'}" in out and "boxes per class: car" in out
    doc = json.loads((tmp_path / "d" / "infos_train.json").read_text())
    assert doc["data_list"][0]["sweeps"] == [] and doc["metainfo"]["generator"]["noise"] is False
    rc = cli.main(["--out", str(tmp_path / "e"), "--cameras", "7", "--no-progress"])
    assert rc == 2
    assert "cameras: expected a count in [1, 6]" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, match", [
    (dict(lidar_hz=20.0, keyframe_hz=3.0), "lidar_hz / keyframe_hz must be a whole number"),
    (dict(scenes=0), "scenes must be at least 1"),
    (dict(scenes=2, val_scenes=3), r"val_scenes must be in \[0, scenes=2\]"),
    (dict(azimuth_res=0.0), "azimuth_res must be in"),
    (dict(cameras=0), "cameras: expected a count"),
])
def test_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SyntheticConfig(**kwargs)


def test_preview_renders_a_frame(dataset):
    from nsmae.datasets.synthetic.preview import preview_frame

    root, _, _, docs = dataset
    img = preview_frame(root, docs["train"]["data_list"][0], bev_px=200, sweeps=2)
    assert img.dtype == np.uint8 and img.shape[2] == 3
    assert img.shape[0] == 32 + 200 and img.shape[1] >= 2 * 88  # 2 cameras in a row above the BEV panel
    assert img[32:].std() > 10  # the BEV panel is not blank


def test_custom_rig_sets_intrinsics_and_extrinsics(tmp_path):
    from nsmae.datasets.synthetic import CameraSpec

    spec = CameraSpec("CAM_SIDE", 90.0, (1.0, 0.5, 1.6), hfov_deg=90.0)
    cfg = SyntheticConfig(scenes=1, frames_per_scene=1, image_size=(40, 100), sweeps=0, rig=(spec,), principal_y=0.5)
    info, _ = render_frame(cfg, _hand_scene(), 0, tmp_path)
    cam = info["cameras"]["CAM_SIDE"]
    np.testing.assert_allclose(cam["cam_intrinsic"], [[50.0, 0, 49.5], [0, 50.0, 19.5], [0, 0, 1]], atol=1e-12)
    c2e = np.asarray(cam["cam2ego"])
    np.testing.assert_allclose(c2e[:3, 2], [0, 1, 0], atol=1e-12)  # optical axis to the left (+y)
    np.testing.assert_allclose(c2e[:3, 3], [1.0, 0.5, 1.6])
    assert (tmp_path / cam["path"]).is_file()
    with pytest.raises(ConfigError, match="unique names"):
        SyntheticConfig(rig=(spec, spec))
