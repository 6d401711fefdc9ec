"""Look at what a pre-trained NS-MAE model renders for one sample (the paper's Figs. 4, 6 and 7).

    python data_tools/visualize_render.py CONFIG CKPT --index 0 --out DIR [--split val|train] \
        [--cfg-options KEY=VALUE ...] [--mask-ratio R] [--no-mask] [--rays 4] [--seed 0] [--device cpu]

Builds the config's NSMAEPretrainer, loads CKPT (strict: every key must fit), renders dataset item
``--index`` of the split from its masked inputs and writes into DIR:

- ``render_cameras.png``: per camera the masked input, rendered / target colour, rendered / lidar depth;
- ``render_bev.png``: BEV depth rendered vs target, as height (occupancy) maps, and the lidar from above;
- ``rays.png``: sigma(t), T(t) and T(t) sigma(t) along a few rays with a lidar target.

``--out-mcap renders.mcap [--indices 0 1 2]`` also writes the rendered colour and depth of those samples as ROS 2
image topics at their lidar stamps, to look at in Foxglove beside the log (:func:`nsmae.apis.render_to_mcap`).

``--mask-ratio`` overrides the image masker's ratio (e.g. 0.8 as in the paper's Fig. 4 (b)); ``--no-mask``
renders the clean inputs. The loading and rendering live in :mod:`nsmae.apis.inference`, the plotting in
:mod:`nsmae.visualization.render`.
"""

from __future__ import annotations

import argparse
import sys

from nsmae.errors import NsmaeError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="pre-training config (.py) whose model is an NSMAEPretrainer")
    ap.add_argument("checkpoint", help="checkpoint of that model (e.g. WORK_DIR/best_per_AbsRel.pth)")
    ap.add_argument("--index", type=int, default=0, help="sample index in the split's dataset")
    ap.add_argument("--out", required=True, help="folder to write the PNGs into")
    ap.add_argument("--split", choices=["val", "train"], default="val",
                    help="which dataloader's dataset and pipeline to take the sample from")
    ap.add_argument("--cfg-options", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides, as for train.py (e.g. val_dataloader.dataset.data_root=DIR)")
    ap.add_argument("--mask-ratio", type=float, default=None, help="image mask ratio for this render")
    ap.add_argument("--no-mask", action="store_true", help="render the unmasked inputs")
    ap.add_argument("--rays", type=int, default=4, help="rays drawn in rays.png")
    ap.add_argument("--seed", type=int, default=0, help="seed of the masks")
    ap.add_argument("--device", default="cpu", help="torch device")
    ap.add_argument("--out-mcap", default=None, metavar="MCAP", help="also write the renders of --indices as ROS 2 "
                    "image topics (/render/<CAM>/color|depth/compressed, /render/bev_depth/compressed)")
    ap.add_argument("--indices", type=int, nargs="+", default=None, help="samples for --out-mcap (default: --index)")
    args = ap.parse_args(argv)

    from nsmae.apis import load_pretrainer, render_to_mcap, visualize_render

    try:
        if args.out_mcap:
            model, cfg = load_pretrainer(args.config, args.checkpoint, args.cfg_options, args.device)
            r = render_to_mcap(model, cfg, args.out_mcap, args.indices or [args.index], split=args.split,
                               mask=not args.no_mask, seed=args.seed)
            print(f"wrote the renders of {r['samples']} samples to {r['path']}: {', '.join(r['topics'])}")
        written = visualize_render(args.config, args.checkpoint, args.out, index=args.index, split=args.split,
                                   cfg_options=args.cfg_options, mask_ratio=args.mask_ratio, mask=not args.no_mask,
                                   num_rays=args.rays, seed=args.seed, device=args.device)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"rendered {args.split} sample {args.index} with {args.checkpoint}; wrote:")
    for path in written.values():
        print(f"  {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
