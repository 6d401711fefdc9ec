"""Convert MCAP logs into the nsmae info format (docs/dataset_format.md), for users who prefer files on disk.

    python data_tools/convert_mcap.py FILE [FILE ...] --config topics.py --out DIR [--split train]

``topics.py`` is a Python config defining ``mcap_topics``: the :class:`~nsmae.datasets.mcap.McapDataset`
arguments that pick the topics and frames (``lidar``, ``cameras``, ``ego_frame``, ``global_frame``, ``tolerance``,
``max_sweeps``, ...; ``configs/_base_/datasets/mcap_example.py`` documents them, and
``data_tools/inspect_mcap.py FILE`` prints a starting one). Each sample the dataset gives is written as

- ``samples/LIDAR_TOP/<token>.bin``: the keyframe points, float32 (P, F) in the lidar frame, columns
  ``lidar.features`` (invalid points already dropped, as the dataset does);
- ``sweeps/LIDAR_TOP/<scene>_<log time>.bin``: each previous sweep (``max_sweeps``), in its own lidar frame;
- ``samples/<CAMERA>/<token>.jpg|png|webp``: the image as recorded for compressed topics (no re-encoding), PNG
  for raw images;
- ``infos_<split>.json``: calibration (``cam_intrinsic``, ``cam2lidar``, ``cam2ego``), ``lidar2ego``,
  ``ego2global`` and timestamps from the TF tree; no ``annos`` (logs are unlabelled).

The result loads with ``MultiModalDataset(data_root=DIR, ann_file='infos_<split>.json', test_mode=True)`` and its
usual ``LoadMultiViewImages`` / ``LoadPoints`` pipeline, giving the same arrays as ``McapDataset``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from nsmae.errors import ConfigError, NsmaeError

_EXT = {"jpeg": ".jpg", "png": ".png", "webp": ".webp"}


def _topics_config(path: str) -> dict:
    from nsmae.config import Config

    cfg = Config.fromfile(path).to_dict()
    if "mcap_topics" not in cfg:
        raise ConfigError(f"{path} defines no 'mcap_topics' (a dict of McapDataset arguments: lidar=dict(topic=...), "
                          f"cameras=..., ego_frame=..., ...); it defines {sorted(cfg)}")
    topics = dict(cfg["mcap_topics"])
    bad = {"files", "pipeline", "data_root"} & set(topics)
    if bad:
        raise ConfigError(f"{path}: mcap_topics must not set {sorted(bad)} (the files come from the command line)")
    return topics


def convert(files: list[str], topics: dict, out: str | Path, split: str = "train") -> dict:
    """Write the info-format dataset of ``files``; returns ``{"samples", "skipped", "infos", "out"}``."""
    import cv2

    from nsmae.datasets.infos import write_infos
    from nsmae.datasets.mcap import McapDataset

    out = Path(out)
    lidar = dict(topics["lidar"]) if isinstance(topics["lidar"], dict) else {"topic": topics["lidar"]}
    lidar["time_lag"] = False  # LoadPoints adds the time-lag column from the sweeps' timestamps
    ds = McapDataset(files, **{**topics, "lidar": lidar, "to_float32": False}, data_root=Path.cwd())
    feats = list(ds.lidar.features)
    irange = [0.0, 1.0] if ds.lidar.normalize_intensity else list(ds.lidar.intensity_range)
    written_sweeps: set[str] = set()
    data_list = []
    i_col = feats.index("intensity") if "intensity" in feats else None
    seen = [np.inf, -np.inf]  # the intensities written, checked against the declared range at the end

    def _seen(points: np.ndarray) -> None:
        if i_col is not None and len(points):
            col = points[:, i_col]
            col = col[np.isfinite(col)]
            if len(col):
                seen[0], seen[1] = min(seen[0], float(col.min())), max(seen[1], float(col.max()))

    for i in range(len(ds)):
        fr = ds.load_frame(i, raw_images=True)
        f, rank = fr["file"], fr["rank"]
        token = f"{f.scene}_{rank:06d}"
        rel = f"samples/LIDAR_TOP/{token}.bin"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        fr["cloud"].astype("<f4").tofile(out / rel)
        _seen(fr["cloud"])
        sweeps = []
        for sw in fr["sweeps"]:
            srel = f"sweeps/LIDAR_TOP/{f.scene}_{sw['log_time']}.bin"
            if srel not in written_sweeps:
                (out / srel).parent.mkdir(parents=True, exist_ok=True)
                sw["points"].astype("<f4").tofile(out / srel)
                written_sweeps.add(srel)
                _seen(sw["points"])
            sweeps.append({"path": srel, "timestamp": sw["stamp_ns"] / 1e9, "sensor2lidar": sw["sensor2lidar"],
                           "num_points": int(len(sw["points"]))})
        cams = {}
        for cam in fr["cameras"]:
            name = cam["name"]
            if "raw" in cam:
                data, _ = cam["raw"]
                kind = "jpeg" if data[:3] == b"\xff\xd8\xff" else ("png" if data[:4] == b"\x89PNG" else "webp")
                crel = f"samples/{name}/{token}{_EXT[kind]}"
                (out / crel).parent.mkdir(parents=True, exist_ok=True)
                (out / crel).write_bytes(data)
            else:
                crel = f"samples/{name}/{token}.png"
                (out / crel).parent.mkdir(parents=True, exist_ok=True)
                img = cam["image"]
                if not cv2.imwrite(str(out / crel), np.ascontiguousarray(img[..., ::-1])):
                    raise NsmaeError(f"convert_mcap: cannot write {out / crel}")
            h, w = cam["image"].shape[:2]
            cams[name] = {"path": crel, "width": int(w), "height": int(h), "cam_intrinsic": cam["K"],
                          "cam2lidar": cam["cam2lidar"], "cam2ego": cam["cam2ego"], "timestamp": cam["stamp_ns"] / 1e9}
        data_list.append({
            "sample_idx": i, "token": token, "scene_token": f.scene, "frame_idx": rank,
            "timestamp": fr["stamp_ns"] / 1e9, "ego2global": fr["ego2global"],
            "lidar": {"path": rel, "num_features": len(feats), "num_points": int(len(fr["cloud"])),
                      "lidar2ego": fr["lidar2ego"]},
            "sweeps": sweeps, "cameras": cams,
        })
    if np.isfinite(seen[0]) and not irange[0] <= seen[0] <= seen[1] <= irange[1]:
        # LoadPoints refuses intensities outside the declared range: say so now, not at the first training step.
        raise NsmaeError(
            f"convert_mcap: the intensities of {ds.lidar.topic} span [{seen[0]:g}, {seen[1]:g}], outside the "
            f"declared lidar.intensity_range {irange}; set mcap_topics['lidar']['intensity_range'] to the sensor's "
            f"range (e.g. [0, {2 ** int(np.ceil(np.log2(max(seen[1], 1.0) + 1))) - 1}]) or normalize_intensity="
            f"True (data_tools/inspect_mcap.py --config-out measures it)")
    from nsmae.structures import CLASSES, MAP_LAYERS

    infos = {
        "metainfo": {
            "version": "1.0", "dataset": "mcap", "classes": list(CLASSES), "map_layers": list(MAP_LAYERS),
            "point_features": feats, "intensity_range": irange,
            "conventions": "lidar frame x forward, y left, z up; boxes (x, y, z, dx, dy, dz, yaw) geometric centre, "
                           "yaw ccw about +z from +x; a2b maps frame a into frame b",
            "cameras": list(ds.cam_names), "split": split,
            "source": {"files": [str(p) for p in ds.files_paths], "lidar_topic": ds.lidar.topic,
                       "camera_topics": {c.name: c.image_topic for c in ds.cameras}},
        },
        "data_list": data_list,
    }
    path = out / f"infos_{split}.json"
    write_infos(path, infos)
    return {"samples": len(data_list), "skipped": ds.num_sweeps_total - len(ds), "skip_summary": ds.skip_summary,
            "infos": str(path), "out": str(out)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", help="MCAP files (one scene each)")
    p.add_argument("--config", required=True, help="Python config defining mcap_topics")
    p.add_argument("--out", required=True, help="output data root")
    p.add_argument("--split", default="train", help="split name: writes infos_<split>.json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    start = time.perf_counter()
    try:
        r = convert(args.files, _topics_config(args.config), args.out, args.split)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {r['samples']} samples ({r['skipped']} sweeps skipped) to {r['out']} in "
          f"{time.perf_counter() - start:.1f} s; infos: {r['infos']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
