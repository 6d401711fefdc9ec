"""Peak memory and step time of every paper-scale config, one training step on the real sample frames, on the CPU.

The configs are those ``tests/test_paper_configs.py`` steps: the non-``_base_`` files of ``configs/`` whose train
data is not ``data/synthetic``. Each is pointed at the real frames of ``../shared/data`` as the test does: the
nuScenes demo keyframe (``mmdet3d_demo_nuscenes_sample``, converted with ``convert_mmdet3d_info_json`` into a
temporary copy, with an all-zero map raster because the demo has no map expansion) or ``kitti_object_3frames``
(``convert_kitti``). Configs that build the same network (heads included) on the same train pipeline share one
measurement: ``load_from``, ``label_ratio``, the schedule and the evaluator do not change a step.

Each measurement runs in its own process (so that the peak resident set size, ``ru_maxrss``, is that config's):
build the model, run one item through the train pipeline and collate it (batch of one: what one GPU of the paper's
8 x 2 holds, halved), then ``--steps`` training steps (``model.loss`` + backward + zeroing the gradients), each
timed; the minimum is reported (the machine is shared). Columns: parameters, build time, pipeline time for the item,
step time (forward + backward), peak RSS after building and after the steps.

Run: ``.venv/bin/python benchmarks/bench_paper_configs.py [--only SUBSTRING ...] [--steps 1] [--threads 1]``
(about 5 minutes on 2 cores for all 18 measurements; up to about 10 GB for the 256 x 704 configs).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_camera_encoder import _peak_rss_gb  # noqa: E402

CONFIGS = REPO / "configs"
DATA = REPO / ".." / "shared" / "data"
NUSC = DATA / "mmdet3d_demo_nuscenes_sample"
NUSC_INFO = "n015-2018-07-24-11-22-45+0800.pkl.json"
KITTI = DATA / "kitti_object_3frames"


def _plain(x):
    return x.to_dict() if hasattr(x, "to_dict") else copy.deepcopy(x)


def paper_configs() -> list[tuple[Path, str]]:
    """(config, measurement key) of every paper-scale config; equal keys build the same step."""
    from nsmae.config import Config

    out = []
    for p in sorted(CONFIGS.rglob("*.py")):
        if "_base_" in p.relative_to(CONFIGS).parts:
            continue
        cfg = Config.fromfile(str(p))
        ds = (cfg.get("train_dataloader") or {}).get("dataset") or {}
        if not ds or ds.get("data_root") == "data/synthetic":
            continue
        key = json.dumps([_plain(cfg.model), [_plain(s) for s in ds["pipeline"]], ds["data_root"]], sort_keys=True)
        out.append((p, key))
    return out


def real_frames(tmp: Path) -> dict:
    """data_root -> (folder, info file) of the real frames (see the module docstring)."""
    import numpy as np

    from nsmae.datasets import write_infos
    from nsmae.datasets.converters.kitti import convert_kitti
    from nsmae.datasets.converters.nuscenes import convert_mmdet3d_info_json
    from nsmae.structures import MAP_LAYERS

    nus = tmp / "nuscenes"
    nus.mkdir()
    for f in NUSC.iterdir():
        if f.suffix in (".jpg", ".bin", ".json"):
            shutil.copy(f, nus / f.name)
    infos = convert_mmdet3d_info_json(nus / NUSC_INFO, data_root=nus, split="train")
    sample = infos["data_list"][0]
    rel = f"maps/nsmae/{sample['token']}.npz"
    (nus / rel).parent.mkdir(parents=True)
    np.savez_compressed(nus / rel, masks=np.zeros((len(MAP_LAYERS), 200, 200), np.uint8))
    sample["map"] = {"path": rel, "range": [-50.0, -50.0, 50.0, 50.0], "resolution": 0.5}
    write_infos(nus / "infos_train.json", infos)
    kitti_infos = tmp / "kitti_infos"
    convert_kitti(KITTI.resolve(), kitti_infos, progress=False)
    return {"data/nuscenes": (nus, nus / "infos_train.json"),
            "data/kitti": (KITTI.resolve(), kitti_infos / "infos_train.json")}


def measure(config: str, steps: int) -> dict:
    """One config's numbers (runs in the child process)."""
    import numpy as np
    import torch

    from nsmae import register_all_modules
    from nsmae.apis import build_dataset, build_model
    from nsmae.config import Config
    from nsmae.registry import FUNCTIONS

    register_all_modules()
    cfg = Config.fromfile(config)
    with tempfile.TemporaryDirectory() as tmp:
        root, ann = real_frames(Path(tmp))[cfg.train_dataloader.dataset.data_root]
        cfg.merge_from_dict({"train_dataloader.dataset.data_root": str(root),
                             "train_dataloader.dataset.ann_file": str(ann), "train_dataloader.num_workers": 0})
        torch.manual_seed(0)
        np.random.seed(0)
        t0 = time.perf_counter()
        model = build_model(cfg).train()  # with the config's geometry and classes, as the runner builds it
        build_s = time.perf_counter() - t0
        rss_build = _peak_rss_gb()
        t0 = time.perf_counter()
        ds = build_dataset(cfg, "train")
        batch = FUNCTIONS.get(cfg.train_dataloader.collate_fn["type"])([ds[0]])
        data_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        losses = model.loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss"))
        total.backward()
        model.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - t0)
    img = batch.get("img")
    return {
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "build_s": build_s,
        "data_s": data_s,
        "step_s": min(times),
        "rss_build_gb": rss_build,
        "peak_rss_gb": _peak_rss_gb(),
        "img": f"{img.shape[1]} x {img.shape[-2]}x{img.shape[-1]}" if img is not None else "-",  # cameras x H x W
        "voxels": int(batch["voxels"].shape[0]),
        "loss": float(total.detach()),
    }


def _machine(threads: int) -> str:
    import torch
    from _common import cpu_name

    cpu = cpu_name()
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB RAM; torch {torch.__version__}, {threads} threads; "
            f"Python {platform.python_version()}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", default=[], help="measure only configs whose path contains one of these")
    p.add_argument("--steps", type=int, default=1, help="timed training steps per config (the minimum is reported)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: the machine is shared)")
    p.add_argument("--json", help="also write the rows to this JSON file")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not NUSC.is_dir() or not KITTI.is_dir():
        print(f"shared data {NUSC} / {KITTI} is not available", file=sys.stderr)
        return 2
    if args.child:
        import torch

        torch.set_num_threads(args.threads)
        print("RESULT " + json.dumps(measure(args.child, args.steps)), flush=True)
        return 0

    configs = [(c, k) for c, k in paper_configs() if not args.only or any(s in str(c) for s in args.only)]
    by_key: dict[str, list[Path]] = {}
    for c, k in configs:
        by_key.setdefault(k, []).append(c)
    print(f"# {len(configs)} paper-scale configs, {len(by_key)} distinct steps; {_machine(args.threads)}", flush=True)
    rows = []
    for group in by_key.values():
        cmd = [sys.executable, __file__, "--child", str(group[0]), "--steps", str(args.steps),
               "--threads", str(args.threads)]
        env = dict(os.environ, PYTHONPATH=str(REPO / "plugin") + os.pathsep + os.environ.get("PYTHONPATH", ""))
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
        line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
        if r.returncode != 0 or not line:
            print(f"{group[0].relative_to(CONFIGS)}: FAILED (exit {r.returncode})\n{r.stderr[-2000:]}", flush=True)
            rows.append({"configs": [str(c.relative_to(CONFIGS)) for c in group], "error": r.stderr[-2000:]})
            continue
        res = json.loads(line[-1][len("RESULT "):])
        res["configs"] = [str(c.relative_to(CONFIGS)) for c in group]
        rows.append(res)
        print(f"{res['configs'][0]}: step {res['step_s']:.1f} s, peak {res['peak_rss_gb']:.1f} GB", flush=True)

    head = ("| config | same step as | params (M) | cameras x image | voxels | build (s) | data (s) | step (s) | "
            "RSS built (GB) | peak RSS (GB) |")
    lines = ["", head, "|" + " --- |" * 10]
    for r in rows:
        first, rest = r["configs"][0], r["configs"][1:]
        same = f"{len(rest)} more" if rest else ""
        if "error" in r:
            lines.append(f"| {first} | {same} | failed | | | | | | | |")
            continue
        lines.append(f"| {first} | {same} | {r['params_m']:.1f} | {r['img']} | {r['voxels']} | {r['build_s']:.1f} | "
                     f"{r['data_s']:.1f} | {r['step_s']:.1f} | {r['rss_build_gb']:.1f} | {r['peak_rss_gb']:.1f} |")
    print("\n".join(lines))
    for r in rows:
        if len(r["configs"]) > 1:
            print(f"- {r['configs'][0]} also measures: {', '.join(r['configs'][1:])}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": _machine(args.threads), "steps": args.steps, "rows": rows},
                                              indent=2))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
