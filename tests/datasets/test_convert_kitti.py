"""The KITTI converter on real KITTI frames, checked against the calibration files, mmdetection3d's own infos
(``mmdet3d_demo_kitti_000008``'s ``.pkl.json``: boxes, point counts, difficulty, lidar2img) and the data folders'
recorded numbers."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from nsmae.datasets import MultiModalDataset
from nsmae.datasets.converters.kitti import convert_kitti, crop_to_image, kitti_difficulty, read_kitti_calib
from nsmae.datasets.infos import load_infos
from nsmae.errors import DataError
from nsmae.evaluation.kitti import KittiMetric
from nsmae.pipelines import LoadMultiViewImages, LoadPoints
from nsmae.structures import (
    KITTI_CLASSES,
    kitti_anno_from_info,
    kitti_camera_geometry,
    lidar_to_kitti_camera_boxes,
    read_kitti_label,
)

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / ".." / "shared" / "data"
KITTI = DATA / "kitti_object_3frames"
DEMO = DATA / "mmdet3d_demo_kitti_000008"
FRAMES = ("000000", "000001", "000002")


def _need(path: Path) -> Path:
    if not path.is_dir():
        pytest.skip(f"shared data {path} is not available")
    return path


def _calib_by_hand(path: Path) -> dict[str, np.ndarray]:
    """An independent parse of a KITTI calib file: 4x4 P2, R0_rect and Tr_velo_to_cam."""
    vals = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            vals[k] = np.array(v.split(), dtype=np.float64)
    out = {}
    for k, shape in (("P2", (3, 4)), ("R0_rect", (3, 3)), ("Tr_velo_to_cam", (3, 4))):
        m = np.eye(4)
        m[: shape[0], : shape[1]] = vals[k].reshape(shape)
        out[k] = m
    return out


def _mmdet3d_lidar_boxes(loc, lhw, ry, r0_rect, velo2cam):
    """mmdetection3d's CAM -> LIDAR conversion (``Box3DMode.convert``, default ``correct_yaw=False``), float64.

    mmdet3d stores camera boxes (x, y, z, l, h, w, ry) with the bottom centre; its LiDAR box keeps the
    BOTTOM centre as z: ``xyz = inv(R0_rect @ Tr_velo_to_cam) @ loc``, sizes (l, w, h), ``yaw = -ry - pi/2``.
    """
    rect2lidar = np.linalg.inv(np.asarray(r0_rect) @ np.asarray(velo2cam))
    bottom = np.asarray(loc) @ rect2lidar[:3, :3].T + rect2lidar[:3, 3]
    length, h, w = (np.asarray(lhw)[:, i] for i in range(3))
    yaw = -np.asarray(ry) - math.pi / 2
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return np.stack([bottom[:, 0], bottom[:, 1], bottom[:, 2], length, w, h, yaw], axis=1)


def _cli():
    spec = importlib.util.spec_from_file_location("convert_kitti_cli", REPO / "data_tools" / "convert_kitti.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def kitti_infos(tmp_path_factory):
    """The three KITTI frames converted by the command line (no ImageSets: one 'train' split)."""
    root = _need(KITTI)
    out = tmp_path_factory.mktemp("kitti_infos")
    rc = _cli().main(["--root", str(root), "--out", str(out), "--no-progress"])
    assert rc == 0
    return root, out / "infos_train.json"


def _demo_layout(root: Path) -> dict:
    """Rebuild the KITTI files of frame 000008 (calib, label_2) from mmdet3d's info; return that info."""
    info = json.loads((DEMO / "000008.pkl.json").read_text())["data_list"][0]
    tr = root / "training"
    for d in ("image_2", "velodyne", "calib", "label_2"):
        (tr / d).mkdir(parents=True)
    shutil.copy(DEMO / "000008.png", tr / "image_2" / "000008.png")
    shutil.copy(DEMO / "000008.bin", tr / "velodyne" / "000008.bin")
    im, lp = info["images"], info["lidar_points"]

    def flat(m, rows, cols):
        return " ".join(repr(float(v)) for v in np.asarray(m)[:rows, :cols].ravel())

    lines = [f"P{i}: {flat(im[f'CAM{i}']['cam2img'], 3, 4)}" for i in range(4)]
    lines += [f"R0_rect: {flat(im['R0_rect'], 3, 3)}", f"Tr_velo_to_cam: {flat(lp['Tr_velo_to_cam'], 3, 4)}",
              f"Tr_imu_to_velo: {flat(lp['Tr_imu_to_velo'], 3, 4)}"]
    (tr / "calib" / "000008.txt").write_text("\n".join(lines) + "\n")
    names = {0: "Pedestrian", 1: "Cyclist", 2: "Car", -1: "DontCare"}  # mmdet3d's KITTI label order
    rows = []
    for o in info["instances"]:
        x, y, z, length, h, w, ry = o["bbox_3d"]  # mmdet3d camera box: (l, h, w); label_2 stores (h, w, l)
        vals = [o["truncated"], o["occluded"], o["alpha"], *o["bbox"], h, w, length, x, y, z, ry]
        rows.append(" ".join([names[o["bbox_label_3d"]]] + [repr(v) for v in vals]))
    (tr / "label_2" / "000008.txt").write_text("\n".join(rows) + "\n")
    return info


# ---------------------------------------------------------------------------------------------- camera
def test_camera_reproduces_p2_r0_tr_projection(kitti_infos):
    root, info_file = kitti_infos
    infos = load_infos(info_file)
    assert infos["metainfo"]["cameras"] == ["CAM2"]
    for s in infos["data_list"]:
        ref = _calib_by_hand(root / "training" / "calib" / f"{s['token']}.txt")
        projection = ref["P2"] @ ref["R0_rect"] @ ref["Tr_velo_to_cam"]
        cam = s["cameras"]["CAM2"]
        k4 = np.eye(4)
        k4[:3, :3] = cam["cam_intrinsic"]
        lidar2cam = np.linalg.inv(np.asarray(cam["cam2lidar"]))
        np.testing.assert_allclose(k4 @ lidar2cam, projection, rtol=0, atol=1e-6)
        # project the frame's real points both ways: the same pixels
        pts = np.fromfile(root / s["lidar"]["path"], "<f4").reshape(-1, 4)[:, :3].astype(np.float64)
        homog = np.c_[pts, np.ones(len(pts))]
        a, b = homog @ projection.T, homog @ (k4 @ lidar2cam).T
        front = a[:, 2] > 1.0
        np.testing.assert_allclose(a[front, :2] / a[front, 2:3], b[front, :2] / b[front, 2:3], rtol=0, atol=1e-6)
        # camera 2 sits on the stereo baseline: t = K^-1 P2[:, 3], about 6 cm left of camera 0 (x = +0.06)
        shift = np.linalg.solve(ref["P2"][:3, :3], ref["P2"][:3, 3])
        np.testing.assert_allclose(lidar2cam[:3, 3], (ref["R0_rect"] @ ref["Tr_velo_to_cam"])[:3, 3] + shift,
                                   atol=1e-12)
        assert 0.05 < shift[0] < 0.07
        # OpenCV axes: the optical axis (camera z) looks along lidar +x, camera y points down (-z)
        assert np.asarray(cam["cam2lidar"])[0, 2] > 0.999 and np.asarray(cam["cam2lidar"])[2, 1] < -0.999
        assert cam["cam2ego"] == cam["cam2lidar"]


def test_camera_matches_mmdet3d_lidar2img(tmp_path):
    _need(DEMO)
    info = _demo_layout(tmp_path)
    geo = kitti_camera_geometry(read_kitti_calib(tmp_path / "training" / "calib" / "000008.txt"))
    # mmdet3d multiplied R0_rect @ Tr_velo_to_cam in float32: agreement to float32 precision
    np.testing.assert_allclose(geo["lidar2img"], info["images"]["CAM2"]["lidar2img"], rtol=1e-6, atol=1e-6)
    # its CAM2 'lidar2cam' is the rectified camera-0 frame (the P2 shift sits in its cam2img); ours is camera 2's
    np.testing.assert_allclose(np.linalg.inv(geo["rect2lidar"]), info["images"]["CAM2"]["lidar2cam"], atol=1e-6)
    assert geo["cam_intrinsic"].tolist() == np.asarray(info["images"]["CAM2"]["cam2img"])[:3, :3].tolist()


# ----------------------------------------------------------------------------------------------- infos
def test_kitti_infos_fields_and_boxes(kitti_infos):
    root, info_file = kitti_infos
    infos = load_infos(info_file)
    meta = infos["metainfo"]
    assert meta["dataset"] == "kitti" and meta["classes"] == ["Car", "Pedestrian", "Cyclist"]
    assert meta["point_features"] == ["x", "y", "z", "intensity"] and meta["intensity_range"] == [0.0, 1.0]
    assert meta["split"] == "train"
    by_token = {s["token"]: s for s in infos["data_list"]}
    assert sorted(by_token) == list(FRAMES)
    assert [by_token[f]["sample_idx"] for f in FRAMES] == [0, 1, 2]
    sizes = {f: (by_token[f]["cameras"]["CAM2"]["width"], by_token[f]["cameras"]["CAM2"]["height"]) for f in FRAMES}
    assert sizes == {"000000": (1224, 370), "000001": (1242, 375), "000002": (1242, 375)}  # SOURCE.md
    s0 = by_token["000000"]
    assert s0["lidar"]["path"] == "training/velodyne/000000.bin" and s0["lidar"]["num_features"] == 4
    assert s0["cameras"]["CAM2"]["path"] == "training/image_2/000000.png"
    np.testing.assert_array_equal(s0["lidar"]["sensor2lidar"], np.eye(4))

    # names: KITTI's own; gt_* holds the three classes, annos.kitti every label line
    assert by_token["000001"]["annos"]["gt_names"] == ["Car", "Cyclist"]  # the Truck is not a class
    assert by_token["000002"]["annos"]["gt_names"] == ["Car"]  # nor is Misc
    for f in FRAMES:
        a = by_token[f]["annos"]
        assert all(v == [None, None] for v in a["gt_velocity"])  # KITTI has no velocities: unknown
        assert a["gt_attrs"] == [""] * len(a["gt_names"])
        label = read_kitti_label(root / "training" / "label_2" / f"{f}.txt")
        anno = kitti_anno_from_info(by_token[f])
        assert anno["name"].tolist() == label["name"].tolist()
        for k in ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y"):
            np.testing.assert_array_equal(anno[k], label[k])
        rows = np.flatnonzero(np.asarray(a["kitti"]["box_index"]) >= 0)
        assert label["name"][rows].tolist() == a["gt_names"]
        ref = _calib_by_hand(root / "training" / "calib" / f"{f}.txt")
        lhw = label["dimensions"][rows][:, [2, 0, 1]]
        mm = _mmdet3d_lidar_boxes(label["location"][rows], lhw, label["rotation_y"][rows], ref["R0_rect"],
                                  ref["Tr_velo_to_cam"])
        mm[:, 2] += mm[:, 5] / 2  # mmdet3d's bottom centre -> our geometric centre
        np.testing.assert_allclose(a["gt_boxes"], mm, rtol=0, atol=1e-9)

    # the famous single pedestrian of 000000: 8.41 m ahead, 1.84 m right, 1.89 m tall, standing on the road
    box = np.asarray(s0["annos"]["gt_boxes"][0])
    # (the Velodyne is 0.33 m behind camera 0: Tr_velo_to_cam's z translation -0.332)
    assert box[0] == pytest.approx(8.41 + 0.33, abs=0.05) and box[1] == pytest.approx(-1.84, abs=0.05)
    assert box[3:6].tolist() == [1.20, 0.48, 1.89]
    assert box[2] - box[5] / 2 == pytest.approx(-1.47 - 0.08, abs=0.05)  # feet: 1.47 m below camera 0, lidar 8 cm up
    assert s0["annos"]["num_lidar_pts"][0] > 100

    # difficulty by hand: height > 40 / 25 px, occlusion <= 0 / 1, truncation <= 0.15 / 0.3
    assert by_token["000000"]["annos"]["kitti"]["difficulty"] == [0]  # 164.9 px, visible
    assert by_token["000001"]["annos"]["kitti"]["difficulty"] == [1, -1, -1, -1, -1, -1, -1]  # 32.9 / 21.6 px / occ 3
    assert by_token["000002"]["annos"]["kitti"]["difficulty"] == [0, 1]  # 160.6 px; 33.3 px


def test_infos_feed_the_kitti_metric(kitti_infos):
    """The dataset's items carry what KittiMetric reads; the infos' lidar-frame boxes, predicted back, come out
    as the label lines they were converted from."""
    root, info_file = kitti_infos
    ds = MultiModalDataset(root, info_file, classes=KITTI_CLASSES)
    items = [ds.get_data_info(i) for i in range(len(ds))]
    batch = {"gt_kitti_anno": [it["gt_kitti_anno"] for it in items],
             "sample_token": [it["sample_token"] for it in items]}
    for key in ("kitti_lidar2rect", "kitti_P2", "img_sizes"):
        batch[key] = torch.as_tensor(np.stack([it[key] for it in items]))
    annos = [s["annos"] for s in load_infos(info_file)["data_list"]]
    preds = [{"boxes_3d": torch.as_tensor(np.asarray(a["gt_boxes"], np.float64)),
              "scores_3d": torch.ones(len(a["gt_names"])),
              "labels_3d": torch.as_tensor([KITTI_CLASSES.index(n) for n in a["gt_names"]])} for a in annos]
    metric = KittiMetric()
    metric.process(batch, preds)
    out = metric.compute_metrics(metric.results)
    assert set(out) >= {"Car_3d_moderate", "Pedestrian_bev_easy", "Cyclist_bbox_hard"}
    for r, g, a in zip(metric.results, batch["gt_kitti_anno"], annos):
        rows = np.asarray(a["kitti"]["box_index"]) >= 0  # the label lines that became boxes
        assert r["dt"]["name"].tolist() == g["name"][rows].tolist()
        np.testing.assert_allclose(r["dt"]["location"], g["location"][rows], atol=1e-9)
        np.testing.assert_allclose(r["dt"]["dimensions"], g["dimensions"][rows], atol=1e-9)
    with pytest.raises(DataError, match="has no annos.kitti"):
        kitti_anno_from_info({"token": "x"})


def test_dataset_reads_the_kitti_infos(kitti_infos):
    root, info_file = kitti_infos
    ds = MultiModalDataset(root, info_file, pipeline=[LoadMultiViewImages(), LoadPoints(time_lag=False)],
                           classes=KITTI_CLASSES)
    item = ds[0]
    assert item["sample_token"] == "000000" and item["img"].shape == (1, 370, 1224, 3)
    raw = np.fromfile(root / "training" / "velodyne" / "000000.bin", "<f4").reshape(-1, 4)
    np.testing.assert_array_equal(item["points"], raw)  # identity sensor2lidar: the scan as it is
    np.testing.assert_array_equal(item["lidar_sensor2lidar"], np.eye(4))
    ref = _calib_by_hand(root / "training" / "calib" / "000000.txt")
    np.testing.assert_allclose(item["lidar2img"][0], ref["P2"] @ ref["R0_rect"] @ ref["Tr_velo_to_cam"],
                               rtol=1e-6, atol=1e-4)  # float32 matrices in the sample
    assert item["gt_labels_3d"].tolist() == [1]  # Pedestrian
    assert item["gt_bboxes_3d"].shape == (1, 9) and item["gt_bboxes_3d"][0, 7:].tolist() == [0.0, 0.0]


# ------------------------------------------------------------------------------- mmdetection3d's infos
def test_demo_000008_matches_mmdet3d_infos(tmp_path):
    _need(DEMO)
    info = _demo_layout(tmp_path)
    summary = convert_kitti(tmp_path, tmp_path / "infos", reduced=True, progress=False)
    assert summary["splits"]["train"]["boxes"] == {"Car": 6, "Pedestrian": 0, "Cyclist": 0}
    s = load_infos(tmp_path / "infos" / "infos_train.json")["data_list"][0]
    assert s["token"] == "000008" and s["sample_idx"] == 8
    inst = [o for o in info["instances"] if o["bbox_label_3d"] >= 0]
    cam = np.array([o["bbox_3d"] for o in inst])  # (x, y, z, l, h, w, ry), camera frame, bottom centre
    mm = _mmdet3d_lidar_boxes(cam[:, :3], cam[:, 3:6], cam[:, 6], info["images"]["R0_rect"],
                              info["lidar_points"]["Tr_velo_to_cam"])
    ours = np.asarray(s["annos"]["gt_boxes"])
    # mmdet3d's lidar z is the bottom; ours the geometric centre, h/2 higher. Everything else equal.
    np.testing.assert_allclose(ours[:, 2] - ours[:, 5] / 2, mm[:, 2], rtol=0, atol=1e-4)
    np.testing.assert_allclose(ours[:, [0, 1, 3, 4, 5, 6]], mm[:, [0, 1, 3, 4, 5, 6]], rtol=0, atol=1e-4)
    # mmdet3d's point counts (in the FOV-reduced scan) and difficulties, DontCare included
    assert s["annos"]["num_lidar_pts"] == [o["num_lidar_pts"] for o in inst]
    assert s["annos"]["kitti"]["difficulty"] == [o["difficulty"] for o in info["instances"]]
    # the demo scan is already cropped to image_2 (SOURCE.md): the reduced file keeps all 17238 points
    assert s["lidar"]["path"] == "training/velodyne_reduced/000008.bin"
    reduced = np.fromfile(tmp_path / s["lidar"]["path"], "<f4").reshape(-1, 4)
    np.testing.assert_array_equal(reduced, np.fromfile(DEMO / "000008.bin", "<f4").reshape(-1, 4))
    assert len(reduced) == 17238
    # exporting back to label_2 boxes inverts the conversion
    geo = kitti_camera_geometry(s["kitti_calib"])
    loc, dims, ry = lidar_to_kitti_camera_boxes(ours, geo["rect2lidar"])
    np.testing.assert_allclose(loc, cam[:, :3], atol=1e-9)
    np.testing.assert_allclose(dims, cam[:, [4, 5, 3]], atol=1e-12)
    np.testing.assert_allclose(np.cos(ry - cam[:, 6]), 1.0, atol=1e-12)


# ------------------------------------------------------------------------------------ reduced, splits
def test_crop_to_image_counts_recorded_in_source(tmp_path):
    root = _need(KITTI)
    recorded = {"000000": 20285, "000001": 18630, "000002": 20210}  # SOURCE.md: depth > 0.5 m, inside the image
    for f, n in recorded.items():
        geo = kitti_camera_geometry(read_kitti_calib(root / "training" / "calib" / f"{f}.txt"))
        pts = np.fromfile(root / "training" / "velodyne" / f"{f}.bin", "<f4").reshape(-1, 4)
        w, h = (1224, 370) if f == "000000" else (1242, 375)
        assert int(crop_to_image(pts, geo["lidar2img"], w, h, min_depth=0.5).sum()) == n


def test_reduced_point_files(tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(_need(KITTI), root)
    convert_kitti(root, tmp_path / "full", progress=False)
    convert_kitti(root, tmp_path / "red", reduced=True, progress=False)
    full = {s["token"]: s for s in load_infos(tmp_path / "full" / "infos_train.json")["data_list"]}
    red = load_infos(tmp_path / "red" / "infos_train.json")
    assert red["metainfo"]["reduced"] is True
    for s in red["data_list"]:
        f = s["token"]
        assert s["lidar"]["path"] == f"training/velodyne_reduced/{f}.bin"
        raw = np.fromfile(root / "training" / "velodyne" / f"{f}.bin", "<f4").reshape(-1, 4)
        ref = _calib_by_hand(root / "training" / "calib" / f"{f}.txt")
        uvw = np.c_[raw[:, :3].astype(np.float64), np.ones(len(raw))] @ (ref["P2"] @ ref["R0_rect"]
                                                                          @ ref["Tr_velo_to_cam"])[:3].T
        w, h = s["cameras"]["CAM2"]["width"], s["cameras"]["CAM2"]["height"]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        keep = (uvw[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        np.testing.assert_array_equal(np.fromfile(root / s["lidar"]["path"], "<f4").reshape(-1, 4), raw[keep])
        counts, counts_full = s["annos"]["num_lidar_pts"], full[f]["annos"]["num_lidar_pts"]
        assert all(a <= b for a, b in zip(counts, counts_full))
    # the pedestrian of 000000 is in full view: every one of its points is in the image
    assert red["data_list"][0]["annos"]["num_lidar_pts"] == full["000000"]["annos"]["num_lidar_pts"]


def _linked_root(tmp_path: Path) -> Path:
    root = tmp_path / "kitti"
    root.mkdir()
    (root / "training").symlink_to(_need(KITTI).resolve() / "training")
    return root


def test_official_split_files(tmp_path, capsys):
    root = _linked_root(tmp_path)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n000002\n")
    (root / "ImageSets" / "val.txt").write_text("000001\n\n")
    (root / "ImageSets" / "test.txt").write_text("000000\n")
    assert _cli().main(["--root", str(root), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "test split but" in printed and "skipped" in printed  # there is no testing/ folder
    train = load_infos(tmp_path / "out" / "infos_train.json")
    val = load_infos(tmp_path / "out" / "infos_val.json")
    assert [s["token"] for s in train["data_list"]] == ["000000", "000002"]
    assert [s["token"] for s in val["data_list"]] == ["000001"] and val["metainfo"]["split"] == "val"
    assert not (tmp_path / "out" / "infos_test.json").exists()


def test_single_split_named_by_the_user(tmp_path, capsys):
    root = _linked_root(tmp_path)
    assert _cli().main(["--root", str(root / "training"), "--out", str(tmp_path / "o"), "--split", "trainval",
                        "--no-progress", "--classes", "Car", "Van", "Truck"]) == 0
    assert "all 3 frames" in capsys.readouterr().out
    infos = load_infos(tmp_path / "o" / "infos_trainval.json")
    assert infos["metainfo"]["classes"] == ["Car", "Van", "Truck"]
    s = {x["token"]: x for x in infos["data_list"]}
    assert s["000001"]["lidar"]["path"] == "velodyne/000001.bin"  # the root is the training folder itself
    assert s["000001"]["annos"]["gt_names"] == ["Truck", "Car"]


# --------------------------------------------------------------------------------------------- errors
def test_bad_inputs_are_named(tmp_path, capsys):
    assert _cli().main(["--root", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "nope is not a directory" in err and err.count("\n") == 1

    root = tmp_path / "k"
    shutil.copytree(_need(KITTI), root, ignore=shutil.ignore_patterns("*.png", "*.bin"))
    calib = root / "training" / "calib" / "000001.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("R0_rect")))
    with pytest.raises(DataError, match=r"000001\.txt: KITTI calibration lacks \['R0_rect'\]"):
        read_kitti_calib(calib)
    calib.write_text("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 0 0 0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"000001\.txt:1: P2 must hold 12 finite numbers"):
        read_kitti_calib(calib)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n../etc\n")
    with pytest.raises(DataError, match=r"train\.txt:2: '\.\./etc' is not a KITTI frame id"):
        convert_kitti(root, tmp_path / "o", progress=False)
    (root / "ImageSets" / "train.txt").write_text("000000\n")
    with pytest.raises(DataError, match=r"KITTI image .*image_2/000000\.png does not exist"):
        convert_kitti(root, tmp_path / "o", progress=False)
    (root / "training" / "image_2" / "000000.png").write_bytes((KITTI / "training" / "image_2" / "000000.png")
                                                               .read_bytes()[:64])
    (root / "training" / "velodyne" / "000000.bin").write_bytes(np.zeros((2, 4), "<f4").tobytes())
    (root / "training" / "label_2" / "000000.txt").unlink()
    with pytest.raises(DataError, match=r"KITTI label file .*label_2/000000\.txt does not exist \(frame '000000'"):
        convert_kitti(root, tmp_path / "o", progress=False)


def test_zero_sized_box_and_short_point_file(tmp_path):
    root = tmp_path / "k"
    shutil.copytree(_need(KITTI), root)
    label = root / "training" / "label_2" / "000000.txt"
    label.write_text(label.read_text().replace("1.89 0.48 1.20", "1.89 0.00 1.20"))
    with pytest.raises(DataError, match=r"000000\.txt: object 0 \(Pedestrian\) has dimensions .* sizes > 0"):
        convert_kitti(root, tmp_path / "o", progress=False)
    velo = root / "training" / "velodyne" / "000001.bin"
    velo.write_bytes(velo.read_bytes()[:-4])
    label.write_text("")
    with pytest.raises(DataError, match=r"000001\.bin has 1924284 bytes, not a multiple of 16"):
        convert_kitti(root, tmp_path / "o", progress=False)
    assert not (tmp_path / "o" / "infos_train.json").exists()  # nothing written on failure


def test_difficulty_by_hand():
    bbox = np.array([[0, 0, 10, 50], [0, 0, 10, 40], [0, 0, 10, 30], [0, 0, 10, 30], [0, 0, 10, 100],
                     [0, 0, 10, 25.5]])
    occluded = np.array([0, 0, 1, 2, 3, 2])
    truncated = np.array([0.15, 0.0, 0.3, 0.5, 0.0, 0.51])
    # 50 px visible -> easy; exactly 40 px is not above 40 -> moderate; occ 1 -> moderate; occ 2 / trunc 0.5 -> hard;
    # occ 3 -> none; truncation 0.51 -> none
    assert kitti_difficulty(bbox, occluded, truncated).tolist() == [0, 1, 1, 2, -1, -1]
