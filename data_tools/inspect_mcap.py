"""List what an MCAP log holds, to write the topic config of an ``McapDataset``.

    python data_tools/inspect_mcap.py FILE [--json] [--no-decode] [--verify] [--config-out my_log.py]

Prints the file's profile and writer library, whether it has a summary (or where it is truncated), every topic
with its schema, message encoding, message count, rate and log-time span, the layout of the first message of each
sensor topic (point cloud fields, frame, image encoding and size, camera-info frame), the TF tree (static and
dynamic transforms with their rates), and a starting ``mcap_topics`` config (the lidar topic with the most
messages; each image topic paired with the camera-info topic of its namespace) to edit and pass to
``McapDataset`` or ``data_tools/convert_mcap.py --config``, with notes on what it chose and could not tell: the
sensor body frame when the clouds' frame is a rotated child of it in the TF tree, the intensity scale measured on
the first cloud, only the features the shipped models read, and a range and voxel size from the points' extent.
``--json`` prints the same as one JSON object; ``--config-out`` writes a pre-training config for the file.
A damaged file (index records, corrupt chunks: :class:`~nsmae.datasets.mcap.reader.DamageReport`) is reported with
what it lost per topic; ``--verify`` decompresses every chunk and checks its CRC instead of trusting the summary.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import pprint
import re
import sys
from pathlib import Path

import numpy as np

from nsmae.errors import NsmaeError


def _time(ns: int | None) -> str:
    if ns is None:
        return "-"
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _first_layout(index, topic: str) -> dict:
    """A decoded look at the first message of a sensor topic."""
    from nsmae.datasets.mcap.decoders import ChannelDecoder

    pos = int(index.topic_positions(topic)[0])
    schema, ch = index.schema_of(pos)
    dec = ChannelDecoder(schema, ch, f"{index.path}: topic {topic!r}")
    data = index.read(pos)
    if dec.kind == "pointcloud":
        c = dec.pointcloud(data)
        out = {"frame_id": c.frame_id, "points": c.num_points, "height": c.height, "width": c.width,
               "point_step": c.point_step, "is_bigendian": c.is_bigendian,
               "fields": [{"name": n, "offset": o, "type": t, "count": k} for n, o, t, k in c.fields]}
        name = next((n for n in _INTENSITY_NAMES if n in c.field_names()), None)
        cols = ["x", "y", "z"] + ([name] if name else [])
        pts = c.columns(cols, f"{index.path}: topic {topic!r}").astype(np.float64)
        hit = np.isfinite(pts).all(1) & (np.abs(pts[:, :3]).sum(1) > 0)  # all-zero points are no return
        if hit.any():
            out["extent"] = {"xyz": pts[hit, :3][:: max(1, int(hit.sum()) // 20000)].round(3).tolist()}
            if name is not None:  # the intensity scale, measured on the returns
                v = pts[hit, 3]
                out["intensity"] = {"field": name, "min": float(v.min()), "max": float(v.max()),
                                    "p99": float(np.percentile(v, 99)), "returns": int(hit.sum())}
        return out
    if dec.kind in ("image", "compressed_image"):
        m = dec.image(data)
        if m.compressed:
            return {"frame_id": m.frame_id, "format": m.format, "bytes": len(m.data)}
        return {"frame_id": m.frame_id, "encoding": m.encoding, "width": m.width, "height": m.height}
    if dec.kind == "camera_info":
        m = dec.camera_info(data)
        return {"frame_id": m.frame_id, "width": m.width, "height": m.height,
                "distortion_model": m.distortion_model, "K": m.K.round(3).tolist()}
    return {}


_INTENSITY_NAMES = ("intensity", "i", "reflectivity")


def _nice_ceiling(v: float) -> float:
    """The full-scale value a raw intensity maximum suggests: 1, 255, 65535, else ``v`` rounded up (2 digits)."""
    for full in (1.0, 255.0, 65535.0):
        if v <= full * 1.000001 and v > full / 4:
            return full
    digits = 10 ** max(0, int(np.floor(np.log10(max(v, 1e-9)))) - 1)
    return float(np.ceil(v / digits) * digits)


def _sensor_frame(tree, frame: str) -> tuple[str, str | None]:
    """The frame to read points in: ``frame``, or the static parent it is a rotated copy of (same sensor).

    Drivers such as Ouster's publish points in a frame turned about z (``os1_lidar``: 180 degrees) under the
    sensor's body frame (``os1_sensor``, x forward by REP 103). A parent that is linked to ``frame`` by a
    static transform, shares its name stem (``os1_``) and is rotated relative to it is suggested instead.
    """
    link = tree.static_parent(frame) if tree is not None else None
    if link is None or not link[0].startswith(re.split(r"[_/]", frame)[0]):
        return frame, None
    parent, m = link  # child -> parent
    angle = float(np.degrees(np.arccos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1.0, 1.0))))
    if angle < 1.0:
        return frame, None
    yaw = float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))
    return parent, (f"the clouds' frame {frame!r} is turned {angle:.0f} degrees (yaw {yaw:.0f}) relative to "
                    f"its static parent {parent!r}, the sensor's body frame: points are read in {parent!r} "
                    f"(x forward, y left, z up); set lidar.frame=None to keep {frame!r}")


#: voxel sizes a suggested grid picks from (m), and the tiny configs' grid: about 256 cells a side, 40 z layers
_VOXELS = (0.05, 0.1, 0.125, 0.2, 0.25, 0.4, 0.5)
_CELLS, _Z_LAYERS, _VZ = 256, 40, 0.2


def _suggest_geometry(xyz: np.ndarray) -> tuple[dict, str]:
    """A square range covering 99 % of the returns, about 256 voxels a side, 8 m of z at 0.2 m (the tiny
    sparse encoder's 40 layers), every side a whole number of 8-voxel blocks (strides 4 and 8 divide it)."""
    r99 = float(np.percentile(np.hypot(xyz[:, 0], xyz[:, 1]), 99))
    vxy = min(_VOXELS, key=lambda v: abs(2 * r99 / v - _CELLS))
    block = 8 * vxy
    half = max(block, float(np.ceil(r99 / block) * block))
    zlo, zhi = (float(v) for v in np.percentile(xyz[:, 2], [0.5, 99.5]))
    span = _Z_LAYERS * _VZ
    zmin = -3.0  # the configs' default window [-3, 5] m when the returns fit in it with 0.5 m to spare
    if zlo - 0.5 < zmin or zhi + 0.5 > zmin + span:
        zmin = float(np.floor((zlo - 0.5) / _VZ) * _VZ)
    rng = [-half, -half, round(zmin, 3), half, half, round(zmin + span, 3)]
    note = (f"range from the first cloud: 99 % of the returns within {r99:.1f} m horizontally, z {zlo:.1f} .. "
            f"{zhi:.1f} m: point_cloud_range {rng} at voxel_size [{vxy}, {vxy}, {_VZ}] "
            f"({int(round(2 * half / vxy))} x {int(round(2 * half / vxy))} x {_Z_LAYERS} voxels)")
    return {"point_cloud_range": rng, "voxel_size": [vxy, vxy, _VZ]}, note


def _suggest(topics: list[dict], layouts: dict, tree=None, model_features: int = 4) -> dict:
    """A starting McapDataset topic config and the notes a user must read (``cfg['notes']``)."""
    lidar = [t for t in topics if t["kind"] == "pointcloud"]
    infos = [t["topic"] for t in topics if t["kind"] == "camera_info"]
    cfg: dict = {}
    notes: list[str] = []
    if lidar:
        best = max(lidar, key=lambda t: t["count"])
        lay = layouts.get(best["topic"], {})
        names = [f["name"] for f in lay.get("fields", [])]
        lid: dict = {"topic": best["topic"]}
        frame, why = _sensor_frame(tree, lay.get("frame_id", "")) if lay.get("frame_id") else ("", None)
        if why:
            lid["frame"] = frame
            notes.append(why)
        # Only what the model reads: x, y, z and intensity (the configs' 4-feature voxel encoders).
        inten = next((n for n in _INTENSITY_NAMES if n in names), None)
        feats = ["x", "y", "z"] + (["intensity"] if inten else [])
        lid["features"] = feats[:model_features]
        if inten and inten != "intensity":
            lid["fields"] = {"intensity": inten}
        unused = [n for n in ("ring", "channel", "laser_id", "line", "t", "time") if n in names]
        if unused:
            notes.append(f"fields {unused} are not read: the voxel encoders of the shipped configs take "
                         f"{model_features} features (x, y, z, intensity); to use one, add it to lidar.features and "
                         f"raise the encoder's num_features / in_channels")
        stats = lay.get("intensity")
        if stats:
            full = _nice_ceiling(stats["max"])
            lid["intensity_range"] = [0.0, full]
            lid["normalize_intensity"] = True
            notes.append(f"intensity ({stats['field']!r}) measured on the first cloud: {stats['min']:g} .. "
                         f"{stats['max']:g} (99th percentile {stats['p99']:g}, {stats['returns']} returns); "
                         f"intensity_range [0, {full:g}] maps it to [0, 1]. Check it on a longer stretch of the log: "
                         f"brighter returns elsewhere would map above 1")
        elif not inten:
            notes.append("the clouds have no intensity field: use 3 features (x, y, z) and a 3-feature voxel encoder")
        lid["drop_invalid"] = True
        cfg["lidar"] = lid
        if "extent" in lay:
            xyz = np.asarray(lay.pop("extent")["xyz"], dtype=np.float64)
            if why:  # the points as McapDataset returns them, in the chosen frame
                m = tree.static_parent(lay["frame_id"])[1]
                xyz = xyz @ m[:3, :3].T + m[:3, 3]
            geo, note = _suggest_geometry(xyz)
            cfg["geometry"] = geo
            notes.append(note)
    cams = {}
    for t in topics:  # an image topic and the camera-info topic of its namespace make a camera
        if t["kind"] not in ("image", "compressed_image"):
            continue
        info = max(infos, key=lambda i: len(_common(i, t["topic"])), default=None)
        ns = _common(info, t["topic"]).strip("/") if info else ""
        if not ns:
            continue
        name = re.sub(r"[^A-Za-z0-9]+", "_", ns).upper()
        cams.setdefault(name, {"image_topic": t["topic"], "info_topic": info})
    cfg["cameras"] = cams
    if not cams:
        notes.append("no camera: no image topic has a camera-info topic in its namespace (give cam_intrinsic "
                     "instead)")
    cfg["notes"] = notes
    return cfg


def _common(a: str, b: str) -> str:
    pa, pb = a.split("/"), b.split("/")
    out = []
    for x, y in zip(pa, pb):
        if x != y:
            break
        out.append(x)
    return "/".join(out)


def check_path(path: str) -> None:
    """Raise an NsmaeError that says what ``path`` is when it is no file: missing, or a directory (listing the
    ``.mcap`` files in it, to pass one of them)."""
    p = Path(path)
    if p.is_file():
        return
    if not p.is_dir():
        raise NsmaeError(f"{path} does not exist")
    logs = sorted(q.name for q in p.iterdir() if q.suffix == ".mcap" and q.is_file())
    if not logs:
        raise NsmaeError(f"{path} is a directory with no .mcap file in it; give the path of an .mcap file")
    shown = ", ".join(logs[:5]) + (f" and {len(logs) - 5} more" if len(logs) > 5 else "")
    raise NsmaeError(f"{path} is a directory, not an MCAP file; it holds {len(logs)} .mcap file"
                     f"{'s' if len(logs) > 1 else ''} ({shown}): pass one, e.g. "
                     f"python data_tools/inspect_mcap.py {p / logs[0]}")


def inspect(path: str, decode: bool = True, verify: bool = False) -> dict:
    """Everything ``inspect_mcap.py`` prints, as a dict."""
    from nsmae.datasets.mcap.decoders import schema_kind
    from nsmae.datasets.mcap.reader import McapIndex
    from nsmae.datasets.mcap.tf_tree import read_tf_tree

    check_path(path)
    ix = McapIndex(path, cache="beside", verify=verify)
    topics = ix.topic_summary()
    for t in topics:
        t["kind"] = schema_kind(t["schema"]) if t["schema"] else None
    layouts, tree_text, frames, tree = {}, "", [], None
    if decode:
        for t in topics:
            if t["kind"] in ("pointcloud", "image", "compressed_image", "camera_info") and t["count"]:
                try:
                    layouts[t["topic"]] = _first_layout(ix, t["topic"])
                except NsmaeError as e:
                    layouts[t["topic"]] = {"error": str(e)}
        tf_dyn = [t["topic"] for t in topics if t["kind"] == "tf" and "static" not in t["topic"]]
        tf_sta = [t["topic"] for t in topics if t["kind"] == "tf" and "static" in t["topic"]]
        tree = read_tf_tree(ix, tf_dyn, tf_sta)
        tree_text, frames = tree.describe(), tree.frames()
    return {
        "file": str(path), "bytes": ix.size, "profile": ix.profile, "library": ix.library,
        "summary": ix.has_summary, "chunks": int(len(ix.chunk_start)),
        "compression": sorted(set(ix.chunk_compression.tolist())), "messages": len(ix),
        "start": int(ix.msg_log_time.min()) if len(ix) else None,
        "end": int(ix.msg_log_time.max()) if len(ix) else None,
        "truncation": str(ix.truncation) if ix.truncation else None,
        "damage": str(ix.damage) if ix.damage else None,
        "lost_by_topic": dict(ix.damage.lost_by_topic) if ix.damage else {}, "topics": topics, "layouts": layouts,
        "tf_tree": tree_text, "frames": frames, "suggested_config": _suggest(topics, layouts, tree),
    }


def render(r: dict) -> str:
    """The human-readable report of :func:`inspect`'s dict."""
    comp = ", ".join(c or "uncompressed" for c in r["compression"])
    span = f" ({(r['end'] - r['start']) / 1e9:.3f} s)" if r["start"] is not None else ""
    how = "yes (indexed from it)" if r["summary"] else "no (indexed by a scan, cached beside the file)"
    lines = [f"{r['file']}: {r['bytes'] / 2 ** 20:.1f} MiB, profile {r['profile'] or '(none)'!r}, written by "
             f"{r['library']!r}",
             f"  {r['messages']} messages in {r['chunks']} chunks ({comp}), log time {_time(r['start'])} .. "
             f"{_time(r['end'])} UTC{span}",
             f"  summary section: {how}"]
    if r.get("damage"):
        lines.append(f"  DAMAGED: {r['damage']}")
    if r["truncation"]:
        lines.append(f"  TRUNCATED: {r['truncation']}")
    lines.append("")
    w = max([len(t["topic"]) for t in r["topics"]] + [5])
    sw = max([len(t["schema"]) for t in r["topics"]] + [6])
    lines.append(f"{'topic':<{w}}  {'schema':<{sw}}  {'encoding':<8}  {'count':>7}  {'rate Hz':>9}")
    for t in r["topics"]:
        lines.append(f"{t['topic']:<{w}}  {t['schema']:<{sw}}  {t['message_encoding']:<8}  {t['count']:>7}  "
                     f"{t['rate_hz']:>9.2f}")
    if r["layouts"]:
        lines.append("\nfirst message of each sensor topic:")
        for topic, lay in r["layouts"].items():
            if "fields" in lay:
                fields = ", ".join(
                    f"{f['name']}({f['type']}@{f['offset']}{'x' + str(f['count']) if f['count'] > 1 else ''})"
                    for f in lay["fields"])
                lines.append(f"  {topic}: frame {lay['frame_id']!r}, {lay['points']} points ({lay['height']} x "
                             f"{lay['width']}), point_step {lay['point_step']}, "
                             f"{'big' if lay['is_bigendian'] else 'little'}-endian; fields {fields}")
            elif "error" in lay:
                lines.append(f"  {topic}: cannot decode: {lay['error']}")
            else:
                lines.append(f"  {topic}: " + ", ".join(f"{k} {v!r}" for k, v in lay.items()))
    lines.append("\nTF tree:")
    lines.extend("  " + x for x in (r["tf_tree"] or "(not decoded)").splitlines())
    lines.append("\nsuggested topic config (edit, then use as McapDataset arguments or convert_mcap.py --config):")
    cfg = {k: v for k, v in r["suggested_config"].items() if k not in ("notes", "geometry")}
    lines.append("mcap_topics = " + pprint.pformat(cfg, sort_dicts=False, width=100))
    geo = r["suggested_config"].get("geometry")
    if geo:
        lines.append(f"point_cloud_range = {geo['point_cloud_range']}")
        lines.append(f"voxel_size = {geo['voxel_size']}")
    for note in r["suggested_config"].get("notes", []):
        lines.append(f"# note: {note}")
    return "\n".join(lines)


PRETRAIN_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "nsmae" / "nsmae_centerpoint-tiny_pretrain_mcap.py"


def config_text(r: dict, base: Path = PRETRAIN_CONFIG) -> str:
    """A pre-training config for the inspected file: the shipped MCAP config with its five variables set."""
    s = r["suggested_config"]
    if "lidar" not in s:
        raise NsmaeError(f"{r['file']}: no point-cloud topic, so there is no lidar pre-training to configure")
    path = Path(r["file"]).resolve()
    topics = {"lidar": s["lidar"], "cameras": {}}  # the lidar embedding; the cameras are listed in the notes
    geo = s.get("geometry") or {"point_cloud_range": [-32.0, -32.0, -3.0, 32.0, 32.0, 5.0],
                                "voxel_size": [0.25, 0.25, 0.2]}
    notes = "".join(f"# - {n}\n" for n in s.get("notes", []))
    return (
        f"# NS-MAE pre-training of the tiny lidar embedding on {path.name}, written by data_tools/inspect_mcap.py\n"
        f"# ({dt.datetime.now().strftime('%Y-%m-%d %H:%M')}). Check these notes, then: python train.py THIS_FILE\n"
        f"{notes}"
        f"_base_ = [{str(base)!r}]\n\n"
        f"data_root = {str(path.parent)!r}\n"
        f"mcap_files = [{path.name!r}]\n"
        f"mcap_topics = {pprint.pformat(topics, sort_dicts=False, width=100)}\n"
        f"point_cloud_range = {geo['point_cloud_range']!r}\n"
        f"voxel_size = {geo['voxel_size']!r}\n\n"
        "# What follows from the five variables (as in the base config).\n"
        "geometry = dict(point_cloud_range=point_cloud_range, voxel_size=voxel_size)\n"
        "_dataset = dict(_delete_=True, type=\"McapDataset\", data_root=data_root, files=mcap_files, **mcap_topics)\n"
        "train_dataloader = dict(dataset=dict(_dataset, pipeline=train_pipeline))\n"
        "val_dataloader = dict(dataset=dict(_dataset, pipeline=test_pipeline))\n"
        "test_dataloader = val_dataloader\n"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="the .mcap file")
    p.add_argument("--verify", action="store_true", help="decompress every chunk and check its CRC (an integrity "
                   "check: slower; the summary's indexes are not trusted)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--no-decode", action="store_true", help="only the index: no message layouts or TF tree")
    p.add_argument("--config-out", metavar="PY", help="also write a lidar pre-training config for this file (the "
                   "shipped configs/nsmae/nsmae_centerpoint-tiny_pretrain_mcap.py with the suggested values)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(message)s")
    try:
        r = inspect(args.file, decode=not args.no_decode, verify=args.verify)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=1) if args.json else render(r))
    if args.config_out:
        try:
            text = config_text(r)
        except NsmaeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        Path(args.config_out).write_text(text)
        print(f"\nwrote {args.config_out}: python train.py {args.config_out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
