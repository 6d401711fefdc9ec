"""Write an nsmae dataset (an info file, e.g. the synthetic one) as a ROS 2 MCAP log.

    python data_tools/export_mcap.py --infos data/synthetic/infos_val.json --out scene.mcap \\
        [--data-root DIR] [--cameras CAM_FRONT ...] [--scenes s0005 ...] [--start-time 1.0] [--compression zstd] \\
        [--pred results.json] [--score-thr 0.3]

Messages (ROS 2 ``cdr`` with the ``common_interfaces`` definitions, so ``ros2 bag``, Foxglove and
``McapDataset`` read it): ``/LIDAR_TOP/points`` (sensor_msgs/PointCloud2, float32 fields named after
``metainfo.point_features``), ``/<CAM>/image/compressed`` (sensor_msgs/CompressedImage, the PNG / JPEG file bytes
unchanged), ``/<CAM>/camera_info`` (sensor_msgs/CameraInfo), ``/tf_static`` (lidar and cameras in ``base_link``)
and ``/tf`` (``base_link`` in ``map`` at every stamp); the ground-truth boxes on ``/gt/boxes/scene``
(``foxglove.SceneUpdate``, JSON) and ``/gt/boxes/markers`` (``visualization_msgs/MarkerArray``), and with
``--pred results.json`` (``test.py --out``) the predictions on ``/pred/boxes/*``, class-coloured, labelled with
class and score. Keyframes only; scenes follow each other in time. See
:func:`nsmae.datasets.mcap.export_infos_to_mcap`. The printed ``mcap_topics`` reads the file back.
"""

from __future__ import annotations

import argparse
import json
import pprint
import sys
import time
from pathlib import Path

from nsmae.errors import NsmaeError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--infos", required=True, help="the info file to export")
    p.add_argument("--out", required=True, help="the .mcap to write")
    p.add_argument("--data-root", default=None, help="folder the info's paths are relative to (default: its folder)")
    p.add_argument("--cameras", nargs="*", default=None, help="cameras to export (default: all)")
    p.add_argument("--scenes", nargs="*", default=None, help="scene tokens to export (default: all)")
    p.add_argument("--start-time", type=float, default=1.0, help="stamp (s) of the first sample")
    p.add_argument("--scene-gap", type=float, default=10.0, help="seconds between scenes")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    p.add_argument("--pred", default=None, help="test.py --out results JSON: its boxes go to /pred/boxes/*")
    p.add_argument("--score-thr", type=float, default=0.3, help="lowest score of the written predictions")
    p.add_argument("--no-scene-update", action="store_true", help="leave out the foxglove.SceneUpdate channels "
                   "(JSON-encoded): a pure ROS 2 file, with the boxes as MarkerArrays only")
    args = p.parse_args(argv)
    from nsmae.datasets.infos import load_infos
    from nsmae.datasets.mcap import export_infos_to_mcap

    start = time.perf_counter()
    try:
        preds = None
        if args.pred is not None:
            try:
                preds = json.loads(Path(args.pred).read_text())["predictions"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise NsmaeError(f"{args.pred}: not a test.py --out results file with 'predictions' ({e})") from e
        r = export_infos_to_mcap(args.infos, args.out, data_root=args.data_root, cameras=args.cameras,
                                 scenes=args.scenes, start_time=args.start_time, scene_gap=args.scene_gap,
                                 compression=args.compression, predictions=preds, score_thr=args.score_thr,
                                 scene_update=not args.no_scene_update)
        meta = load_infos(args.infos, validate=False)["metainfo"]
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cams = args.cameras if args.cameras is not None else meta["cameras"]
    topics = {"lidar": {"topic": "/LIDAR_TOP/points", "features": list(meta["point_features"]),
                        "intensity_range": list(meta["intensity_range"]), "drop_invalid": False},
              "cameras": {c: {"image_topic": f"/{c}/image/compressed", "info_topic": f"/{c}/camera_info"}
                          for c in cams},
              "ego_frame": "base_link", "global_frame": "map"}
    print(f"wrote {r['samples']} samples of {len(r['scenes'])} scenes to {r['path']} in "
          f"{time.perf_counter() - start:.1f} s")
    print("read it back with McapDataset(files=[...], **mcap_topics):")
    print("mcap_topics = " + pprint.pformat(topics, sort_dicts=False, width=110))
    return 0


if __name__ == "__main__":
    sys.exit(main())
