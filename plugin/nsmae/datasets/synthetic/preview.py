"""A quick look at a generated frame: the camera images in a grid and a bird's-eye view of the frame.

The BEV panel shows the six map layers (filled colours), the lidar points (coloured
by height, brighter with intensity) and the labelled boxes (class colours,
a line towards the heading), in the lidar frame: x (forward) points up the panel and
y (left) to its left, as a driver reads a map.

    python -m nsmae.datasets.synthetic.preview data/synthetic --split train --index 0 --out preview.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nsmae.fileio import atomic_open
from nsmae.structures import CLASS_COLOURS, CLASSES, MAP_LAYERS

__all__ = ["preview_frame", "main"]

_LAYER_COLOURS = {  # BGR
    "drivable_area": (90, 90, 90), "ped_crossing": (200, 120, 230), "walkway": (60, 150, 200),
    "stop_line": (60, 60, 255), "carpark_area": (120, 160, 90), "divider": (0, 220, 255),
}
_CLASS_COLOURS = {name: rgb[::-1] for name, rgb in CLASS_COLOURS.items()}  # BGR, for OpenCV


def preview_frame(root, info: dict, bev_range: float = 50.0, bev_px: int = 640, sweeps: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 BGR preview of one frame read back from the files under ``root``.

    Args:
        root: the dataset root; info: one entry of an info file's ``data_list``.
        bev_range: the BEV panel covers [-bev_range, bev_range]^2 metres around the lidar.
        bev_px: BEV panel size in pixels.
        sweeps: also draw this many previous sweeps (mapped with their ``sensor2lidar``).
    """
    import cv2

    root = Path(root)
    names = list(info["cameras"])
    images = [cv2.imread(str(root / info["cameras"][n]["path"]), cv2.IMREAD_COLOR) for n in names]
    h, w = images[0].shape[:2]
    cols = min(3, len(images))
    rows = (len(images) + cols - 1) // cols
    grid = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, (name, img) in enumerate(zip(names, images)):
        r, c = divmod(i, cols)
        grid[r * h:(r + 1) * h, c * w:(c + 1) * w] = img
        cv2.putText(grid, name, (c * w + 4, r * h + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                    cv2.LINE_AA)
    scale = bev_px / (2 * bev_range)

    def to_px(x, y):  # x forward -> up, y left -> left
        return (bev_px / 2 - y * scale), (bev_px / 2 - x * scale)

    bev = np.full((bev_px, bev_px, 3), 30, np.uint8)
    if "map" in info:
        with np.load(root / info["map"]["path"], allow_pickle=False) as z:
            masks = z["masks"]
        x_min, y_min, x_max, y_max = info["map"]["range"]
        res = info["map"]["resolution"]
        py, px = np.mgrid[0:bev_px, 0:bev_px]
        x = (bev_px / 2 - py) / scale
        y = (bev_px / 2 - px) / scale
        ci = np.floor((x - x_min) / res).astype(int)
        ri = np.floor((y - y_min) / res).astype(int)
        ok = (ci >= 0) & (ci < masks.shape[2]) & (ri >= 0) & (ri < masks.shape[1])
        for k, name in enumerate(MAP_LAYERS):
            m = np.zeros((bev_px, bev_px), bool)
            m[ok] = masks[k][ri[ok], ci[ok]] > 0
            bev[m] = (0.5 * bev[m] + 0.5 * np.array(_LAYER_COLOURS[name])).astype(np.uint8)
    clouds = [np.fromfile(root / info["lidar"]["path"], "<f4").reshape(-1, info["lidar"]["num_features"])]
    for sw in info.get("sweeps", [])[:sweeps]:
        p = np.fromfile(root / sw["path"], "<f4").reshape(-1, info["lidar"]["num_features"])
        T = np.asarray(sw["sensor2lidar"])
        p = p.copy()
        p[:, :3] = p[:, :3] @ T[:3, :3].T + T[:3, 3]
        clouds.append(p)
    pts = np.concatenate(clouds)
    u, v = to_px(pts[:, 0], pts[:, 1])
    ok = (u >= 0) & (u < bev_px) & (v >= 0) & (v < bev_px)
    # Points: colour by height above the ground (blue low, red high), brightened by intensity.
    z = np.clip((pts[ok, 2] + 1.84) / 4.0, 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]
    col = lut[(60 + z * 195).astype(int)].astype(np.float32) * (0.75 + 0.25 * pts[ok, 3:4])
    pu, pv = u[ok].astype(int), v[ok].astype(int)
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):  # 2 x 2 dots
        bev[np.clip(pv + dv, 0, bev_px - 1), np.clip(pu + du, 0, bev_px - 1)] = col.astype(np.uint8)
    annos = info.get("annos", {})
    for box, name in zip(annos.get("gt_boxes", []), annos.get("gt_names", [])):
        x, y, _, dx, dy, _, yaw = box
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[dx / 2, dy / 2], [-dx / 2, dy / 2], [-dx / 2, -dy / 2], [dx / 2, -dy / 2]])
        cx = x + corners[:, 0] * c - corners[:, 1] * s
        cy = y + corners[:, 0] * s + corners[:, 1] * c
        pu, pv = to_px(cx, cy)
        poly = np.stack([pu, pv], -1).round().astype(np.int32)
        colour = _CLASS_COLOURS.get(name, (255, 255, 255))
        cv2.polylines(bev, [poly], True, colour, 1, cv2.LINE_AA)
        hu, hv = to_px(x + dx / 2 * c, y + dx / 2 * s)
        cu, cv_ = to_px(x, y)
        cv2.line(bev, (int(cu), int(cv_)), (int(hu), int(hv)), colour, 1, cv2.LINE_AA)
    cv2.circle(bev, (bev_px // 2, bev_px // 2), 3, (255, 255, 255), -1)
    # Legend.
    legend = np.full((bev_px, 220, 3), 20, np.uint8)
    y0 = 18
    for name in MAP_LAYERS:
        cv2.rectangle(legend, (8, y0 - 10), (22, y0 + 2), _LAYER_COLOURS[name], -1)
        cv2.putText(legend, name, (28, y0), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
        y0 += 18
    y0 += 10
    counts = {c: annos.get("gt_names", []).count(c) for c in CLASSES}
    for name in CLASSES:
        cv2.rectangle(legend, (8, y0 - 10), (22, y0 + 2), _CLASS_COLOURS[name], 2)
        cv2.putText(legend, f"{name} ({counts[name]})", (28, y0), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1,
                    cv2.LINE_AA)
        y0 += 18
    cv2.putText(legend, f"{len(pts)} points", (8, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1,
                cv2.LINE_AA)
    cv2.putText(legend, info["token"], (8, y0 + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    bottom = np.concatenate([bev, legend], 1)
    width = max(grid.shape[1], bottom.shape[1])
    canvas = np.zeros((grid.shape[0] + bottom.shape[0], width, 3), np.uint8)
    canvas[:grid.shape[0], :grid.shape[1]] = grid
    canvas[grid.shape[0]:, :bottom.shape[1]] = bottom
    return canvas


def main(argv=None) -> None:
    import cv2

    parser = argparse.ArgumentParser(description="Preview one frame of a generated synthetic dataset")
    parser.add_argument("root")
    parser.add_argument("--split", default="train")
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--sweeps", type=int, default=0)
    parser.add_argument("--out", default="synthetic_preview.png")
    args = parser.parse_args(argv)
    doc = json.loads((Path(args.root) / f"infos_{args.split}.json").read_text())
    img = preview_frame(args.root, doc["data_list"][args.index], sweeps=args.sweeps)
    ok, png = cv2.imencode(".png", img)
    with atomic_open(args.out, "wb") as f:
        f.write(png.tobytes())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
