"""List what an MCAP log holds, to write the topic config of an ``McapDataset``.

    python data_tools/inspect_mcap.py FILE [--json] [--no-decode]

Prints the file's profile and writer library, whether it has a summary (or where it is truncated), every topic
with its schema, message encoding, message count, rate and log-time span, the layout of the first message of each
sensor topic (point cloud fields, frame, image encoding and size, camera-info frame), the TF tree (static and
dynamic transforms with their rates), and a starting ``mcap_topics`` config (the lidar topic with the most
messages; each image topic paired with the camera-info topic of its namespace) to edit and pass to
``McapDataset`` or ``data_tools/convert_mcap.py --config``. ``--json`` prints the same as one JSON object.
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
        return {"frame_id": c.frame_id, "points": c.num_points, "height": c.height, "width": c.width,
                "point_step": c.point_step, "is_bigendian": c.is_bigendian,
                "fields": [{"name": n, "offset": o, "type": t, "count": k} for n, o, t, k in c.fields]}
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


def _suggest(topics: list[dict], layouts: dict) -> dict:
    lidar = [t for t in topics if t["kind"] == "pointcloud"]
    infos = [t["topic"] for t in topics if t["kind"] == "camera_info"]
    cfg: dict = {}
    if lidar:
        best = max(lidar, key=lambda t: t["count"])
        names = [f["name"] for f in layouts.get(best["topic"], {}).get("fields", [])]
        feats = ["x", "y", "z"] + [f for f, cands in (("intensity", ("intensity", "i", "reflectivity")),
                                                     ("ring", ("ring", "channel", "laser_id", "line")))
                                   if any(c in names for c in cands)]
        cfg["lidar"] = {"topic": best["topic"], "features": feats}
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
    return cfg


def _common(a: str, b: str) -> str:
    pa, pb = a.split("/"), b.split("/")
    out = []
    for x, y in zip(pa, pb):
        if x != y:
            break
        out.append(x)
    return "/".join(out)


def inspect(path: str, decode: bool = True) -> dict:
    """Everything ``inspect_mcap.py`` prints, as a dict."""
    from nsmae.datasets.mcap.decoders import schema_kind
    from nsmae.datasets.mcap.reader import McapIndex
    from nsmae.datasets.mcap.tf_tree import read_tf_tree

    ix = McapIndex(path, cache="beside")
    topics = ix.topic_summary()
    for t in topics:
        t["kind"] = schema_kind(t["schema"]) if t["schema"] else None
    layouts, tree_text, frames = {}, "", []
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
        "truncation": str(ix.truncation) if ix.truncation else None, "topics": topics, "layouts": layouts,
        "tf_tree": tree_text, "frames": frames, "suggested_config": _suggest(topics, layouts),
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
    lines.append("mcap_topics = " + pprint.pformat(r["suggested_config"], sort_dicts=False, width=100))
    if not r["suggested_config"].get("cameras"):
        lines.append("# no camera: no image topic has a camera-info topic in its namespace (give cam_intrinsic "
                     "instead)")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="the .mcap file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--no-decode", action="store_true", help="only the index: no message layouts or TF tree")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(message)s")
    try:
        if not Path(args.file).is_file():
            raise NsmaeError(f"{args.file} does not exist")
        r = inspect(args.file, decode=not args.no_decode)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=1) if args.json else render(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
