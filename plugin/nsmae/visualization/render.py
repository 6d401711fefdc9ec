"""What a pre-trained NS-MAE model renders, drawn as the paper's figures.

Three figures of one sample, drawn from its *record* (the plain dict of NumPy arrays that
:func:`nsmae.apis.inference.collect_render` makes of :meth:`NSMAEPretrainer.render` on the (masked)
inputs of a dataset item; keys listed there):

- :func:`plot_render_cameras` (the paper's Fig. 4): per camera the masked input,
  the rendered colour, the colour target, the rendered perspective depth and the
  sparse lidar depth target (same colour map and range);
- :func:`plot_render_bev` (Fig. 7): the BEV depth rendered straight down and its
  target, both also as a height map ``z_max - depth`` (the dense occupancy the
  BEV render completes), the render's opacity, the encoder's masked lidar input
  and every lidar point seen from above;
- :func:`plot_rays` (Fig. 6): density sigma(t), transmittance T(t) and their
  product T(t) sigma(t) along a few perspective rays that have a lidar target,
  with the target depth marked.

The plotting functions read only the record and return a ``matplotlib.figure.Figure`` (no pyplot
state, no backend switch), which :func:`save_figure` writes atomically. Loading a model and a batch
and rendering it is :mod:`nsmae.apis.inference` (:func:`~nsmae.apis.inference.visualize_render` does
all of it, the ``data_tools/visualize_render.py`` command line).

Conventions: BEV maps are (Y, X), rows along y, columns along x, cell (0, 0) at
(x_min, y_min), drawn with x to the right and y up; perspective depth is camera
z in metres; BEV depth is metres below ``z_max``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from nsmae.errors import DataError
from nsmae.fileio import atomic_open

__all__ = [
    "plot_render_cameras",
    "plot_render_bev",
    "plot_rays",
    "pick_rays",
    "save_figure",
]

_DEPTH_CMAP = "turbo"
_HEIGHT_CMAP = "viridis"
_MISSING = (0.12, 0.12, 0.12)  # background of pixels / cells without a target


def _figure(width: float, height: float) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


def _cmap(name: str):
    return matplotlib.colormaps[name].with_extremes(bad=_MISSING)


def _need(record: Mapping, keys: Sequence[str], what: str) -> None:
    missing = [k for k in keys if k not in record]
    if missing:
        raise DataError(f"{what}: the render record has no {missing}; the model needs the matching render head "
                        f"and the batch the matching targets (MakeDepthTargets)")


def _abs_rel(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> float:
    v = valid & (target > 0)
    return float(np.mean(np.abs(pred[v] - target[v]) / target[v])) if v.any() else float("nan")


def _psnr(pred: np.ndarray, target: np.ndarray, where: np.ndarray | None = None) -> float:
    err = (pred - target) ** 2
    if where is not None:
        if not where.any():
            return float("nan")
        err = err[where]
    mse = float(np.mean(err))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def plot_render_cameras(record: Mapping) -> Figure:
    """The paper's Fig. 4: one row per camera, five panels per row.

    Masked input (what the encoder saw: the learnt [MASK] token pasted into the masked patches),
    rendered colour (PSNR over the rays whose footprint is mostly masked / visible),
    colour target, rendered depth (AbsRel over the lidar pixels) and the sparse lidar
    depth target, both depths on one colour map over the depth bins' range; pixels
    without a target are dark grey.
    """
    _need(record, ("color_pred", "color_target", "depth_pred", "depth_target", "depth_valid"), "plot_render_cameras")
    names = record["cam_names"]
    n = len(names)
    h, w = record["masked_img"].shape[1:3]
    gh, gw = record["depth_pred"].shape[1:]
    d_min, d_max = record["dbound"][0], record["dbound"][1]
    cmap = _cmap(_DEPTH_CMAP)
    panel_w = 2.9
    fig = _figure(5 * panel_w + 0.6, n * (panel_w * h / w + 0.32) + 1.3)
    axes = fig.subplots(n, 5, squeeze=False)
    cols = ["masked input", "rendered colour", "colour target", "rendered depth", "lidar depth target"]
    ratio = record.get("mask_ratio")
    if ratio is not None:
        cols[0] = f"masked input ({ratio:.0%} of patches)"
    im = None
    for i in range(n):
        row = axes[i]
        row[0].imshow(record["masked_img"][i], interpolation="nearest")
        masked_rays = record["ray_masked"][i] > 0.5
        psnr_m = _psnr(record["color_pred"][i], record["color_target"][i], masked_rays)
        psnr_v = _psnr(record["color_pred"][i], record["color_target"][i], ~masked_rays)
        row[1].imshow(np.clip(record["color_pred"][i], 0, 1), interpolation="nearest")
        row[1].set_title(f"PSNR masked {psnr_m:.1f} / visible {psnr_v:.1f} dB", fontsize=7)
        row[2].imshow(record["color_target"][i], interpolation="nearest")
        valid = record["depth_valid"][i]
        rel = _abs_rel(record["depth_pred"][i], record["depth_target"][i], valid)
        im = row[3].imshow(record["depth_pred"][i], cmap=cmap, vmin=d_min, vmax=d_max, interpolation="nearest")
        row[3].set_title(f"AbsRel {rel:.3f} over {int(valid.sum())} lidar pixels", fontsize=7)
        row[4].imshow(np.ma.masked_where(~valid, record["depth_target"][i]), cmap=cmap, vmin=d_min, vmax=d_max,
                      interpolation="nearest")
        for j, ax in enumerate(row):
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j] + ("\n" + ax.get_title() if ax.get_title() else ""), fontsize=8)
        row[0].set_ylabel(names[i], fontsize=8)
    fig.colorbar(im, ax=axes[:, 3:].ravel().tolist(), location="bottom", shrink=0.6, aspect=40,
                 label="depth along the optical axis [m]")
    fig.suptitle(f"NS-MAE perspective renders of sample {record['sample_token']} (input {h}x{w}, "
                 f"render grid {gh}x{gw})", fontsize=9)
    return fig


def plot_render_bev(record: Mapping) -> Figure:
    """The paper's Fig. 7: the BEV render seen from above, 2 x 4 panels.

    Top: rendered BEV depth, its target (distance below z_max of the highest occupied
    voxel; cells without one dark grey), the absolute error on the target cells, and the
    points of the voxels the encoder saw (after voxel masking). Bottom: the same
    two depth maps as height maps ``z_max - depth`` (the dense occupancy map),
    the render's opacity (sum of the weights) and every lidar point of the
    sample, coloured by z. x to the right, y up, metres in the lidar frame.
    """
    _need(record, ("bev_depth_pred", "bev_depth_target", "bev_valid", "point_cloud_range"), "plot_render_bev")
    x0, y0, z0, x1, y1, z1 = (float(v) for v in record["point_cloud_range"])
    extent = (x0, x1, y0, y1)
    pred, target, valid = record["bev_depth_pred"], record["bev_depth_target"], record["bev_valid"]
    depth_range, span = (0.0, z1 - z0), z1 - z0
    dcmap, hcmap = _cmap(_DEPTH_CMAP), _cmap(_HEIGHT_CMAP)
    fig = _figure(17.0, 9.2)
    axes = fig.subplots(2, 4, squeeze=False)
    target_m = np.ma.masked_where(~valid, target)
    err = np.abs(pred - target)
    mae = float(err[valid].mean()) if valid.any() else float("nan")

    def show(ax, img, cmap, vrange, title):
        h = ax.imshow(img, cmap=cmap, vmin=vrange[0], vmax=vrange[1], origin="lower", extent=extent,
                      interpolation="nearest")
        ax.set_title(title, fontsize=9)
        return h

    def points(ax, pts, title, size):
        if len(pts):
            h = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=size, cmap=hcmap, vmin=z0, vmax=z1, linewidths=0)
        else:
            h = None
        ax.set_facecolor(_MISSING)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_title(title, fontsize=9)
        return h

    hd = show(axes[0, 0], pred, dcmap, depth_range, "rendered BEV depth")
    show(axes[0, 1], target_m, dcmap, depth_range, f"BEV depth target ({int(valid.sum())} of {valid.size} cells)")
    he = show(axes[0, 2], np.ma.masked_where(~valid, err), _cmap("magma"), (0.0, span / 2),
              f"|rendered - target| on target cells, mean {mae:.2f} m")
    kept = record.get("kept_points", record.get("points", np.zeros((0, 3), np.float32)))
    ratio = record.get("voxel_mask_ratio")
    hz = points(axes[0, 3], kept, "encoder's lidar input" + (f" ({ratio:.0%} of voxels masked)" if ratio else "")
                + f": {len(kept)} points", 1.0)
    hh = show(axes[1, 0], z1 - pred, hcmap, (z0, z1), "rendered occupancy: height z_max - depth")
    show(axes[1, 1], np.ma.masked_where(~valid, z1 - target), hcmap, (z0, z1), "target height z_max - depth")
    pts = record.get("points", np.zeros((0, 3), np.float32))
    points(axes[1, 2], pts, f"all lidar points from above: {len(pts)}", 0.3)
    ha = show(axes[1, 3], record["bev_acc"], "gray", (0.0, 1.0), "rendered opacity (sum of weights)")
    for ax in axes.ravel():
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in axes[1]:
        ax.set_xlabel("x [m]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("y [m]", fontsize=8)
    bar = dict(location="bottom", aspect=30, pad=0.02)
    fig.colorbar(hd, ax=axes[0, :2].tolist(), shrink=0.6, label="depth below z_max [m]", **bar)
    fig.colorbar(he, ax=axes[0, 2], shrink=0.9, label="error [m]", **bar)
    if hz is not None:
        fig.colorbar(hz, ax=axes[0, 3], shrink=0.9, label="point z [m]", **bar)
    fig.colorbar(hh, ax=axes[1, :3].tolist(), shrink=0.5, label="z [m]", **bar)
    fig.colorbar(ha, ax=axes[1, 3], shrink=0.9, label="opacity", **bar)
    fig.suptitle(f"NS-MAE BEV render of sample {record['sample_token']}: rays straight down from z_max = {z1:g} m",
                 fontsize=10)
    return fig


def pick_rays(record: Mapping, num_rays: int = 4) -> np.ndarray:
    """(R, 3) int ``(camera, row, col)`` of ``num_rays`` render rays with a lidar target.

    Deterministic: the lidar pixels sorted by target depth, taken at evenly spaced
    quantiles, so the picked rays span near to far.
    """
    _need(record, ("depth_valid", "depth_target"), "pick_rays")
    cam, row, col = np.nonzero(record["depth_valid"])
    if cam.size == 0:
        raise DataError("pick_rays: the sample has no perspective pixel with a lidar target")
    order = np.argsort(record["depth_target"][cam, row, col], kind="stable")
    k = min(int(num_rays), order.size)
    pick = order[np.round(np.linspace(0.1, 0.9, k) * (order.size - 1)).astype(int)]
    return np.stack([cam[pick], row[pick], col[pick]], axis=1)


def plot_rays(record: Mapping, num_rays: int = 4) -> Figure:
    """The paper's Fig. 6: sigma(t), T(t) and T(t) sigma(t) along ``num_rays`` perspective rays.

    One row per ray (picked by :func:`pick_rays`): the camera image with the ray's
    pixel marked, then the three curves over the sample depths t (m) and, when the
    embedding has a view transform, its depth probability p(d) at the ray's feature
    cell (the factor LSS scaled the frustum features by: a render head can only
    sharpen sigma where the embedding tells depths apart). The solid vertical line
    is the lidar target depth, the dashed one the rendered depth. The T sigma panel
    also draws ``w / delta`` (the discrete weight per metre), which equals T sigma
    where sigma delta is small.
    """
    _need(record, ("sigma", "transmittance", "weights", "sample_depths"), "plot_rays")
    rays = pick_rays(record, num_rays)
    t, deltas = record["sample_depths"], record["deltas"]
    gh, gw = record["depth_pred"].shape[1:]
    probs = record.get("depth_probs")
    cols = 4 if probs is None else 5
    fig = _figure(3.5 * cols + 1.0, 2.3 * len(rays) + 0.8)
    axes = fig.subplots(len(rays), cols, squeeze=False, width_ratios=[1.4] + [1] * (cols - 1))
    for r, (c, i, j) in enumerate(rays):
        sigma = record["sigma"][c, :, i, j]
        trans = record["transmittance"][c, :, i, j]
        weights = record["weights"][c, :, i, j]
        target, rendered = float(record["depth_target"][c, i, j]), float(record["depth_pred"][c, i, j])
        masked = record["ray_masked"][c, i, j] > 0.5
        ax = axes[r, 0]
        ax.imshow(record["input_img"][c], extent=(0, gw, gh, 0), interpolation="nearest")
        ax.plot([j + 0.5], [i + 0.5], marker="o", ms=9, mfc="none", mec="red", mew=1.5)
        ax.plot([j + 0.5], [i + 0.5], marker="+", ms=9, color="red")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{record['cam_names'][c]} ray (row {i}, col {j}) of {gh}x{gw}: "
                     f"{'masked' if masked else 'visible'} patch, opacity {float(record['acc'][c, i, j]):.2f}",
                     fontsize=8)
        curves = [(axes[r, 1], sigma, "sigma(t) [1/m]", "tab:blue"),
                  (axes[r, 2], trans, "T(t)", "tab:green"),
                  (axes[r, 3], trans * sigma, "T(t) sigma(t) [1/m]", "tab:red")]
        if probs is not None:  # the feature-grid cell the ray's pixel lies in
            fi, fj = i * probs.shape[2] // gh, j * probs.shape[3] // gw
            curves.append((axes[r, 4], probs[c, :, fi, fj], "LSS depth probability (embedding)", "tab:purple"))
        for ax, y, label, colour in curves:
            ax.plot(t, y, color=colour, lw=1.2, label=label)
            ax.axvline(target, color="black", lw=1.0, label=f"lidar {target:.1f} m")
            ax.axvline(rendered, color="black", lw=1.0, ls="--", label=f"rendered {rendered:.1f} m")
            ax.set_xlim(float(t[0]), float(t[-1] + deltas[-1]))
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(label, fontsize=9)
            if r == len(rays) - 1:
                ax.set_xlabel("t: depth along the optical axis [m]", fontsize=8)
        axes[r, 2].set_ylim(-0.03, 1.03)
        axes[r, 3].plot(t, weights / deltas, color="tab:orange", lw=0.9, ls=":", label="w / delta")
        axes[r, 3].legend(fontsize=6, loc="upper right")
    fig.suptitle(f"NS-MAE radiance terms along {len(rays)} perspective rays of sample {record['sample_token']} "
                 f"(rays with a lidar target, near to far)", fontsize=10)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 130) -> Path:
    """Write ``fig`` as a PNG atomically and release it."""
    path = Path(path)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    fig.clear()
    return path
