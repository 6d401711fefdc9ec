"""Look at one sample of a dataset: camera images with the lidar projected (coloured by depth) and the
3D boxes drawn in, and a bird's-eye view with the points, the boxes (with heading) and the map layers.

    python data_tools/visualize_dataset.py --infos data/synthetic/infos_val.json --index 0 --out panel.png \
        [--data-root DIR] [--max-sweeps 0] [--bev-range 60]
    python data_tools/visualize_dataset.py --config my_log.py [--split val] --index 0 --out panel.png

``--config`` previews the dataset of any config (an info dataset, an MCAP log through ``McapDataset``, ...):
its loading steps only, no augmentation.

``--data-root`` defaults to the folder of the info file. Everything is drawn
from what the dataset and pipeline produce (no augmentation), so the picture
checks the converter's calibration and boxes: points must lie on the objects
in the images and inside the boxes in the BEV.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from nsmae import register_all_modules  # noqa: E402
from nsmae.apis import config_context  # noqa: E402
from nsmae.config import Config  # noqa: E402
from nsmae.datasets import MultiModalDataset  # noqa: E402
from nsmae.errors import NsmaeError  # noqa: E402
from nsmae.fileio import atomic_open  # noqa: E402
from nsmae.pipelines import project_to_images  # noqa: E402
from nsmae.registry import DATASETS  # noqa: E402
from nsmae.structures import CLASSES, MAP_LAYERS, box_corners  # noqa: E402
from nsmae.visualization.detections import _EDGES, _LAYER_COLOURS  # noqa: E402


def _class_colours(labels: np.ndarray) -> np.ndarray:
    cmap = plt.get_cmap("tab10")
    return cmap(labels % 10)


def draw_camera(ax, item: dict, n: int, boxes: np.ndarray, labels: np.ndarray) -> None:
    img = item["img"][n]
    h, w = img.shape[:2]
    ax.imshow(np.clip(img, 0, 1))
    uvd = project_to_images(item["points"][:, :3], item["lidar2img"][n:n + 1], item["img_aug_matrix"][n:n + 1])[0]
    ok = (uvd[:, 2] > 0.5) & (uvd[:, 0] >= 0) & (uvd[:, 0] < w) & (uvd[:, 1] >= 0) & (uvd[:, 1] < h)
    sc = ax.scatter(uvd[ok, 0], uvd[ok, 1], c=uvd[ok, 2], s=1.5, cmap="turbo", vmin=0,
                    vmax=60, linewidths=0)
    if len(boxes):
        corners = box_corners(boxes).reshape(-1, 3)
        cuv = project_to_images(corners, item["lidar2img"][n:n + 1], item["img_aug_matrix"][n:n + 1])[0]
        cuv = cuv.reshape(len(boxes), 8, 3)
        seg = cuv[:, _EDGES]  # (M, 12, 2, 3)
        front = (seg[..., 2] > 0.5).all(axis=-1)  # both ends in front of the camera
        colours = np.repeat(_class_colours(labels)[:, None], 12, axis=1)
        ax.add_collection(LineCollection(seg[front][..., :2], colors=colours[front], linewidths=1.0))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(f"[{n}] {item['cam_names'][n]}: {int(ok.sum())} points", fontsize=9)
    ax.axis("off")
    return sc


def draw_bev(ax, item: dict, boxes: np.ndarray, labels: np.ndarray, extent: float) -> None:
    if "gt_masks_bev" in item:
        masks, (x0, y0, x1, y1) = item["gt_masks_bev"], item["map_bev_range"]
        rgba = np.zeros((*masks.shape[1:], 4))
        for i, name in enumerate(MAP_LAYERS[: len(masks)]):  # a handful of layers
            on = masks[i] > 0
            rgba[on, :3] = _LAYER_COLOURS[name]
            rgba[on, 3] = 0.35
        ax.imshow(rgba, extent=(x0, x1, y0, y1), origin="lower", interpolation="nearest")  # rows along y
        for name in MAP_LAYERS:
            ax.plot([], [], "s", color=_LAYER_COLOURS[name], alpha=0.6, label=name)
    pts = item["points"]
    near = (np.abs(pts[:, 0]) < extent) & (np.abs(pts[:, 1]) < extent)
    ax.scatter(pts[near, 0], pts[near, 1], c=pts[near, 2], s=0.3, cmap="viridis", vmin=-3, vmax=3, linewidths=0)
    if len(boxes):
        corners = box_corners(boxes)[:, :4, :2]  # (M, 4, 2) bottom face
        colours = _class_colours(labels)
        ax.add_collection(PolyCollection(corners, facecolors="none", edgecolors=colours, linewidths=1.0))
        centre, front = boxes[:, :2], corners[:, :2].mean(axis=1)
        ax.add_collection(LineCollection(np.stack([centre, front], 1), colors=colours, linewidths=1.0))
        vel = boxes[:, 7:9] if boxes.shape[1] >= 9 else np.zeros((len(boxes), 2))
        moving = np.hypot(vel[:, 0], vel[:, 1]) > 0.2
        if moving.any():
            ax.quiver(centre[moving, 0], centre[moving, 1], vel[moving, 0], vel[moving, 1], color="red",
                      angles="xy", scale_units="xy", scale=1.0, width=0.003)
    # the camera rig: each optical axis as an arrow from the camera centre
    arrow = extent / 10
    for n in range(len(item.get("cam_names", ()))):
        c2l = np.asarray(item["cam2lidar"][n], np.float64)
        o, z = c2l[:2, 3], c2l[:2, 2]
        ax.annotate("", xy=o + arrow * z, xytext=o, arrowprops=dict(arrowstyle="->", color="black", lw=0.8))
        ax.text(*(o + 1.25 * arrow * z), str(n), fontsize=6, ha="center", va="center")
    for i, name in enumerate(CLASSES):
        if (labels == i).any():
            ax.plot([], [], "-", color=plt.get_cmap("tab10")(i), label=name)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("lidar x [m]")
    ax.set_ylabel("lidar y [m]")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=6, framealpha=0.7)
    ax.set_title(f"BEV: {len(pts)} points, {len(boxes)} boxes" + (", map" if "gt_masks_bev" in item else "")
                 + "; arrows: camera optical axes", fontsize=9)


def render(item: dict, out: Path, extent: float, title: str) -> None:
    n = len(item.get("cam_names", ()))
    boxes = item.get("gt_bboxes_3d", np.zeros((0, 9), np.float32)).astype(np.float64)
    labels = item.get("gt_labels_3d", np.zeros(0, np.int64))
    if n == 0:  # lidar only: the BEV alone
        fig = plt.figure(figsize=(8.0, 8.6))
        draw_bev(fig.add_subplot(1, 1, 1), item, boxes, labels, extent)
        fig.suptitle(title, fontsize=10)
        with atomic_open(out, "wb") as f:
            fig.savefig(f, format="png", dpi=150)
        plt.close(fig)
        return
    cols = min(3, max(1, n))
    rows = max(1, math.ceil(n / cols))
    h, w = item["img"][0].shape[:2] if n else (1, 1)
    cam_w = 5.0  # inches per camera image
    cam_h = cam_w * h / w
    bev_w = max(rows * cam_h, 5.0)
    fig = plt.figure(figsize=(cols * cam_w + bev_w + 1.0, max(rows * cam_h, bev_w) + 1.2))
    outer = fig.add_gridspec(1, 2, width_ratios=[cols * cam_w, bev_w], wspace=0.06, left=0.02, right=0.98,
                             top=0.92, bottom=0.1)
    cam_grid = outer[0].subgridspec(rows, cols, wspace=0.04, hspace=0.12)
    sc = None
    cam_axes = []
    for i in range(n):
        ax = fig.add_subplot(cam_grid[i // cols, i % cols])
        sc = draw_camera(ax, item, i, boxes, labels)
        cam_axes.append(ax)
    draw_bev(fig.add_subplot(outer[1]), item, boxes, labels, extent)
    if sc is not None:
        fig.colorbar(sc, ax=cam_axes, orientation="horizontal", fraction=0.04, pad=0.02, aspect=60,
                     label="lidar depth along the optical axis [m]")
    fig.suptitle(title, fontsize=10)
    with atomic_open(out, "wb") as f:
        fig.savefig(f, format="png", dpi=150)
    plt.close(fig)


def _config_dataset(path: str, split: str, load: list):
    """The config's ``<split>_dataloader`` dataset with only loading steps (McapDataset items come loaded)."""
    cfg = Config.fromfile(path)
    key = f"{split}_dataloader"
    if cfg.get(key) is None:
        raise NsmaeError(f"{path}: the config has no {key}")
    ds_cfg = dict(cfg[key]["dataset"])
    while "dataset" in ds_cfg and "pipeline" not in ds_cfg:  # dataset wrappers (CBGS)
        ds_cfg = dict(ds_cfg["dataset"])
    ds_cfg["pipeline"] = load if ds_cfg.get("type") == "MultiModalDataset" else []
    ds_cfg.setdefault("test_mode", True)
    return DATASETS.build(ds_cfg, path=f"{key}.dataset", context=config_context(cfg))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--infos", help="info file (docs/dataset_format.md)")
    src.add_argument("--config", help="a config whose dataset to preview (any dataset type, MCAP included)")
    ap.add_argument("--split", default="val", choices=["train", "val", "test"], help="the config's dataloader")
    ap.add_argument("--index", type=int, default=0, help="sample index in the file")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--data-root", default=None, help="data root (default: the info file's folder)")
    ap.add_argument("--max-sweeps", type=int, default=0, help="previous sweeps to draw with the keyframe")
    ap.add_argument("--bev-range", type=float, default=60.0, help="half-width of the BEV view in metres")
    args = ap.parse_args(argv)
    load = [dict(type="LoadMultiViewImages"), dict(type="LoadPoints", time_lag=False),
            dict(type="LoadMapMasks", geometry=None)]  # the file's own map grid
    try:
        if args.config:
            ds = _config_dataset(args.config, args.split, load)
        else:
            infos = Path(args.infos).resolve()
            root = Path(args.data_root) if args.data_root else infos.parent
            ds = MultiModalDataset(root, infos, test_mode=True, max_sweeps=args.max_sweeps, pipeline=load)
        if not 0 <= args.index < len(ds):
            raise NsmaeError(f"--index {args.index} is out of range: the dataset has {len(ds)} samples")
        item = ds[args.index]
        meta = getattr(ds, "metainfo", None) or {}
        title = (f"{meta.get('dataset', type(ds).__name__)} {meta.get('split', args.split)} [{args.index}] token "
                 f"{item.get('sample_token')}  scene {item.get('scene_token')} frame {item.get('frame_idx')}")
        render(item, Path(args.out), args.bev_range, title)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    register_all_modules()
    sys.exit(main())
