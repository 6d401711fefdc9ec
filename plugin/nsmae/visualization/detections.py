"""Predicted and ground-truth 3D boxes drawn on every camera and in a bird's-eye view (``test.py --show-dir``).

Everything is drawn in the sample's ORIGINAL lidar frame (the detectors un-augment their boxes; the ground
truth and the points of the batch are mapped back through ``inv(lidar_aug_matrix)``), projected with the
batch's ``lidar2img`` and ``img_aug_matrix`` onto the images the network saw. Ground truth is green and
dashed, predictions are drawn in their class colour with the score; a predicted map (``masks_bev``) is shown
under the BEV boxes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from nsmae.fileio import atomic_open
from nsmae.structures import (
    CLASSES,
    MAP_LAYERS,
    box_corners,
    project_to_images,
    to_numpy,
    transform_boxes,
    transform_points,
)

__all__ = ["box_corners", "detection_record", "plot_detections", "save_detections"]

# the 12 edges of a box as pairs of corner indices (corners: bottom 0-3, top 4-7, counter-clockwise)
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
_GT_COLOUR = (0.1, 0.85, 0.2)
_LAYER_COLOURS = {"drivable_area": (0.55, 0.55, 0.55), "ped_crossing": (0.9, 0.6, 0.1), "walkway": (0.2, 0.6, 0.9),
                  "stop_line": (0.9, 0.1, 0.1), "carpark_area": (0.6, 0.3, 0.8), "divider": (1.0, 0.9, 0.0)}


def detection_record(batch: Mapping, predictions: Sequence[Mapping], i: int, classes: Sequence[str] = CLASSES,
                     score_thr: float = 0.3) -> dict:
    """What :func:`plot_detections` draws for sample ``i`` of an evaluation batch, as NumPy arrays."""
    aug = to_numpy(batch["lidar_aug_matrix"][i]) if "lidar_aug_matrix" in batch else np.eye(4)
    inv = np.linalg.inv(aug)
    rec: dict = {"name": str(batch["sample_token"][i]) if "sample_token" in batch else str(i), "classes": list(classes)}
    if "points" in batch:
        rec["points"] = transform_points(to_numpy(batch["points"][i])[:, :3], inv)
    if "gt_bboxes_3d" in batch:
        gt = to_numpy(batch["gt_bboxes_3d"][i])
        rec["gt_boxes"] = transform_boxes(gt, inv) if len(gt) else gt.reshape(0, max(gt.shape[-1:] or [9]))
        rec["gt_labels"] = to_numpy(batch["gt_labels_3d"][i], np.int64)
    pred = predictions[i]
    if "boxes_3d" in pred:
        keep = to_numpy(pred["scores_3d"]) >= score_thr
        rec["pred_boxes"] = to_numpy(pred["boxes_3d"])[keep]
        rec["pred_scores"] = to_numpy(pred["scores_3d"])[keep]
        rec["pred_labels"] = to_numpy(pred["labels_3d"], np.int64)[keep]
    if "masks_bev" in pred:
        rec["masks_bev"] = to_numpy(pred["masks_bev"])
    if "img" in batch:
        img = batch["img"][i]  # (N, 3, H, W), normalised
        mean = to_numpy(batch["img_norm_mean"][i]) if "img_norm_mean" in batch else np.zeros(3)
        std = to_numpy(batch["img_norm_std"][i]) if "img_norm_std" in batch else np.ones(3)
        scale = 255.0 if mean.max() > 1 else 1.0
        rec["images"] = np.clip((to_numpy(img).transpose(0, 2, 3, 1) * std + mean) / scale, 0, 1)
        rec["lidar2img"] = to_numpy(batch["lidar2img"][i])
        rec["img_aug_matrix"] = to_numpy(batch["img_aug_matrix"][i]) if "img_aug_matrix" in batch else None
        rec["cam_names"] = list(batch["cam_names"][i]) if "cam_names" in batch else [str(n) for n in range(len(img))]
    return rec


def _draw_boxes_on_camera(ax, boxes, colours, lidar2img, img_aug, dashed: bool) -> None:
    if not len(boxes):
        return
    cuv = project_to_images(box_corners(boxes).reshape(-1, 3), lidar2img[None],
                            None if img_aug is None else img_aug[None])[0].reshape(len(boxes), 8, 3)
    seg = cuv[:, _EDGES]  # (M, 12, 2, 3)
    front = (seg[..., 2] > 0.5).all(axis=-1)
    col = np.repeat(np.asarray(colours)[:, None], 12, axis=1)
    ax.add_collection(LineCollection(seg[front][..., :2], colors=col[front], linewidths=1.0,
                                     linestyles="dashed" if dashed else "solid"))


def _class_colours(labels: np.ndarray) -> np.ndarray:
    return matplotlib.colormaps["tab10"](np.asarray(labels) % 10)


def plot_detections(rec: Mapping, extent: float | None = None) -> Figure:
    """A matplotlib figure (no pyplot state): the cameras (if any) and the BEV with GT (green, dashed) and
    predictions."""
    n = len(rec.get("images", []))
    gt = rec.get("gt_boxes", np.zeros((0, 9)))
    pred = rec.get("pred_boxes", np.zeros((0, 9)))
    labels = rec.get("pred_labels", np.zeros(0, np.int64))
    classes = rec["classes"]
    pts = rec.get("points", np.zeros((0, 3)))
    if extent is None:  # the range the detector saw (its points are range-filtered), else the boxes'
        seen = pts[:, :2] if len(pts) else np.concatenate([gt[:, :2], pred[:, :2]]).reshape(-1, 2)
        extent = float(max(10.0, np.ceil(np.abs(seen).max()) + 1 if len(seen) else 10.0))
    cols = min(3, n) if n else 0
    rows = math.ceil(n / cols) if n else 0
    h, w = rec["images"][0].shape[:2] if n else (1, 1)
    cam_w = 4.5
    cam_h = cam_w * h / w
    bev_w = max(rows * cam_h, 6.0)
    fig = Figure(figsize=(cols * cam_w + bev_w + 0.8, max(rows * cam_h, bev_w) + 1.0))
    outer = fig.add_gridspec(1, 2 if n else 1, width_ratios=[cols * cam_w, bev_w] if n else [1], wspace=0.05,
                             left=0.02, right=0.98, top=0.92, bottom=0.06)
    if n:
        grid = outer[0].subgridspec(rows, cols, wspace=0.03, hspace=0.1)
        for k in range(n):
            ax = fig.add_subplot(grid[k // cols, k % cols])
            ax.imshow(rec["images"][k])
            aug = None if rec.get("img_aug_matrix") is None else rec["img_aug_matrix"][k]
            _draw_boxes_on_camera(ax, gt, [_GT_COLOUR] * len(gt), rec["lidar2img"][k], aug, dashed=True)
            _draw_boxes_on_camera(ax, pred, _class_colours(labels), rec["lidar2img"][k], aug, dashed=False)
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
            ax.set_title(rec["cam_names"][k], fontsize=8)
            ax.axis("off")
    ax = fig.add_subplot(outer[-1])
    if "masks_bev" in rec:
        masks = rec["masks_bev"]
        rgba = np.zeros((*masks.shape[1:], 4))
        for c, name in enumerate(MAP_LAYERS[: len(masks)]):
            on = masks[c] >= 0.5
            rgba[on, :3] = _LAYER_COLOURS[name]
            rgba[on, 3] = 0.35
        r = rec.get("map_range", [-extent, -extent, extent, extent])
        ax.imshow(rgba, extent=(r[0], r[2], r[1], r[3]), origin="lower", interpolation="nearest")
    near = (np.abs(pts[:, 0]) < extent) & (np.abs(pts[:, 1]) < extent)
    ax.scatter(pts[near, 0], pts[near, 1], s=0.2, c="0.45", linewidths=0)
    if len(gt):
        ax.add_collection(PolyCollection(box_corners(gt)[:, :4, :2], facecolors="none", edgecolors=[_GT_COLOUR],
                                         linewidths=1.2, linestyles="dashed"))
    if len(pred):
        corners = box_corners(pred)[:, :4, :2]
        colours = _class_colours(labels)
        ax.add_collection(PolyCollection(corners, facecolors="none", edgecolors=colours, linewidths=1.0))
        ax.add_collection(LineCollection(np.stack([pred[:, :2], corners[:, :2].mean(axis=1)], 1), colors=colours,
                                         linewidths=1.0))
        for b, s in zip(pred, rec["pred_scores"]):
            if abs(b[0]) < extent and abs(b[1]) < extent:
                ax.text(b[0], b[1], f"{s:.2f}", fontsize=5, ha="center", va="center")
    ax.plot([], [], "--", color=_GT_COLOUR, label="ground truth")
    for c in sorted(set(labels.tolist())):
        ax.plot([], [], "-", color=matplotlib.colormaps["tab10"](c % 10), label=f"pred {classes[c]}")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("lidar x [m]")
    ax.set_ylabel("lidar y [m]")
    ax.legend(loc="upper right", fontsize=6, framealpha=0.7)
    ax.set_title(f"BEV: {len(gt)} GT, {len(pred)} predictions", fontsize=9)
    fig.suptitle(f"sample {rec['name']}", fontsize=10)
    return fig


def save_detections(rec: Mapping, path: str | os.PathLike, extent: float | None = None, dpi: int = 110) -> Path:
    """Plot :func:`plot_detections` and write it atomically as a PNG."""
    fig = plot_detections(rec, extent)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    fig.clear()
    return path
