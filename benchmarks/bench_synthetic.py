"""Speed of the synthetic dataset generator, per stage, on one core, against a naive ray caster.

Stages of one keyframe at the default settings (6 cameras 128 x 352, 32-beam lidar at 0.4 deg,
9 sweeps: 1 keyframe + 9 non-key lidar sweeps, BEV maps 200 x 200): scene build (once per scene,
amortised over its frames), cameras, lidar sweeps, map rasters, labels + file encoding.

Reference: the same slab test written the obvious way, a Python loop over the boxes with every
ray tested against every box (no projected-rectangle culling). Both casters are run on the same
frame and their hit buffers compared, so the ratio is measured side by side.

    python benchmarks/bench_synthetic.py [--repeats 3] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core

import argparse  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from nsmae.datasets.synthetic import Solids, SyntheticConfig, build_scene, make_rig  # noqa: E402
from nsmae.datasets.synthetic import sensors as S  # noqa: E402
from nsmae.datasets.synthetic.geometry import pose_matrix  # noqa: E402
from nsmae.datasets.synthetic.writer import render_frame  # noqa: E402
from nsmae.fileio import npz_bytes  # noqa: E402


def naive_cast(origin, dirs, solids: Solids, t_best):
    """Reference caster: every ray against every box, one box at a time."""
    t = t_best.copy()
    box = np.full(len(t), -1)
    o_loc = S._local_origin(origin, solids)
    d = np.ascontiguousarray(dirs.T)
    for b in range(len(solids)):
        c, s = np.cos(solids.yaws[b]), np.sin(solids.yaws[b])
        tn, _ = S._slab(o_loc[b], d, c, s, solids.sizes[b] / 2)
        better = (tn > 0) & (tn < t)
        t[better] = tn[better]
        box[better] = b
    return t, box


def best_of(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    try:
        import torch

        threads = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        threads = "n/a"
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"numpy {np.__version__}, torch threads {threads}, BLAS threads 1 (single core)")
    cfg = SyntheticConfig(scenes=1, frames_per_scene=2, seed=args.seed)
    t_scene, scene = best_of(lambda: build_scene(cfg, 0), 1)
    world, actors = scene.world, scene.actors
    ego = scene.route.pose(world, 0.0)[0]
    ego2g = pose_matrix(ego[0], ego[1], 0.0, ego[2])
    solids = Solids.concat([world.scenery, actors.solids_at(0.0)])
    rig = make_rig(cfg.cameras, cfg.image_size)
    lidar = cfg.lidar
    rng = np.random.default_rng(0)
    print(f"scene: {len(world.roads)} roads, {len(world.carparks)} car parks, {len(world.scenery)} scenery boxes, "
          f"{len(actors)} objects ({len(actors.solids_at(0.0))} object parts)")

    t_solids, _ = best_of(lambda: Solids.concat([world.scenery, actors.solids_at(0.0)]), args.repeats)
    t_cams, _ = best_of(lambda: [S.render_camera(world, solids, ego2g @ c.cam2ego, c.K, c.height, c.width, rng=rng)
                                 for c in rig], args.repeats)
    l2g = ego2g @ lidar.lidar2ego
    t_sweep, scan = best_of(lambda: S.scan_lidar(world, solids, l2g, lidar, rng=rng), args.repeats)
    t_map, masks = best_of(lambda: world.rasterize(l2g, (-50, -50, 50, 50), cfg.map_resolution), args.repeats)
    t_enc, _ = best_of(lambda: npz_bytes(masks=masks), args.repeats)
    n_sweeps = 1 + min(cfg.sweeps, cfg.ticks_per_keyframe - 1)
    with tempfile.TemporaryDirectory() as tmp:
        t_frame, _ = best_of(lambda: render_frame(cfg, scene, 1, tmp), args.repeats)
    per_frame_scene = t_scene / 20  # a default scene has 20 keyframes
    print(f"\nper keyframe (best of {args.repeats}):")
    print(f"  scene build        {t_scene * 1e3:8.1f} ms per scene ({per_frame_scene * 1e3:.1f} ms per keyframe "
          "over 20 keyframes)")
    print(f"  object parts       {t_solids * 1e3:8.1f} ms per sweep")
    print(f"  6 cameras          {t_cams * 1e3:8.1f} ms  ({len(rig)} x {cfg.image_size[0]}x{cfg.image_size[1]}, "
          f"shadows on)")
    print(f"  lidar sweep        {t_sweep * 1e3:8.1f} ms  ({lidar.beams} x {lidar.columns} rays, "
          f"{len(scan['points'])} points) x {n_sweeps} sweeps = {t_sweep * n_sweeps * 1e3:.1f} ms")
    print(f"  BEV maps           {t_map * 1e3:8.1f} ms  (6 x 200 x 200), npz encoding {t_enc * 1e3:.1f} ms")
    total = t_frame + per_frame_scene
    print(f"  whole keyframe     {t_frame * 1e3:8.1f} ms  (render_frame: all of the above + labels + PNG/bin/npz "
          "writes)")
    print(f"  => {1 / total:.2f} keyframes/s on one core (scene build amortised), goal < 1 s per keyframe: "
          f"{'met' if total < 1.0 else 'NOT met'}")

    # Side by side with the naive caster on the same rays.
    cam = rig[0]
    c2g = ego2g @ cam.cam2ego
    rays, _ = S._pixel_rays(cam.K, cam.height, cam.width)
    dirs = rays @ c2g[:3, :3].T
    origin = c2g[:3, 3]
    with np.errstate(divide="ignore"):
        t_g = np.where(dirs[:, 2] < -1e-12, -origin[2] / dirs[:, 2], np.inf)
    t_g[t_g > 2000] = np.inf
    corners = solids.corners()

    def culled():
        r0, r1, c0, c1 = S._projected_rects((corners - origin) @ c2g[:3, :3], cam.K, cam.height, cam.width, S._EDGES)
        return S.cast_rays(origin, dirs, solids, S._rect_pairs(r0, r1, c0, c1, cam.width, False), t_g)

    t_fast, (tf, bf) = best_of(culled, args.repeats)
    t_ref, (tr, br) = best_of(lambda: naive_cast(origin, dirs, solids, t_g), 1)
    agree = np.mean(bf == br)
    print(f"\nray casting, CAM_FRONT ({len(dirs)} rays, {len(solids)} boxes):")
    print(f"  culled pairs (ours)  {t_fast * 1e3:8.1f} ms")
    print(f"  naive per-box loop   {t_ref * 1e3:8.1f} ms   -> {t_ref / t_fast:.1f}x faster; hit buffers agree on "
          f"{100 * agree:.3f} % of the pixels")
    d_l = S._lidar_rays(lidar)
    ldirs = d_l @ l2g[:3, :3].T
    lo = l2g[:3, 3]
    with np.errstate(divide="ignore"):
        tg = np.where(ldirs[:, 2] < -1e-12, -lo[2] / ldirs[:, 2], np.inf)
    tg = np.minimum(tg, lidar.max_range)  # returns beyond the range are dropped anyway

    def lculled():
        r0, r1, c0, c1, _ = S._lidar_rects(solids, lo, l2g[:3, :3], lidar)
        return S.cast_rays(lo, ldirs, solids, S._rect_pairs(r0, r1, c0, c1, lidar.columns, True), tg)

    t_lf, (_, lbf) = best_of(lculled, args.repeats)
    t_lr, (_, lbr) = best_of(lambda: naive_cast(lo, ldirs, solids, tg), 1)
    print(f"lidar sweep ({len(ldirs)} rays):")
    print(f"  culled pairs (ours)  {t_lf * 1e3:8.1f} ms")
    print(f"  naive per-box loop   {t_lr * 1e3:8.1f} ms   -> {t_lr / t_lf:.1f}x faster; hits agree on "
          f"{100 * np.mean(lbf == lbr):.3f} % of the rays")


if __name__ == "__main__":
    main()
