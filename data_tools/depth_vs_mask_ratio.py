#!/usr/bin/env python
"""Fig. 5 of the paper: rendered perspective depth error vs the image mask ratio at evaluation.

    python data_tools/depth_vs_mask_ratio.py CONFIG CKPT --ratios 0 0.2 0.4 0.6 0.8 --out fig5.png \\
        [--cfg-options ...] [--json fig5.json] [--seed 0] [--label "masked pre-training"]

For every ratio the config's val split is rendered by the checkpoint's
NSMAEPretrainer with that fraction of image patches masked (lidar masking as
configured), and DepthMetric scores the rendered depth against the lidar
(AbsRel, RMSE, delta < 1.25 over every pixel with a target). Masks are seeded
per ratio, so runs are reproducible. Give several ``CONFIG CKPT`` pairs with
``--also`` to draw models trained with and without masking on one plot.
"""

from __future__ import annotations

import argparse
import sys

import torch

from nsmae.apis import config_context, load_pretrainer
from nsmae.errors import ConfigError, NsmaeError
from nsmae.evaluation.depth import DepthMetric
from nsmae.fileio import atomic_open, atomic_write_json
from nsmae.runner.data import build_dataloader
from nsmae.runner.runner import to_device


@torch.no_grad()
def depth_vs_mask_ratio(config, checkpoint, ratios, cfg_options=None, seed=0, device="cpu") -> list[dict]:
    """``[{'ratio': r, 'per/AbsRel': ..., 'per/RMSE': ..., 'per/delta1': ...}, ...]`` for each ratio."""
    model, cfg = load_pretrainer(config, checkpoint, cfg_options, device)
    if "img" not in model.maskers:
        raise ConfigError(f"{cfg.filename}: the model has no image masker (model.maskers.img) to vary")
    if "per" not in model.render_heads:
        raise ConfigError(f"{cfg.filename}: the model renders no perspective depth (model.render_heads.per)")
    loader = build_dataloader(cfg.val_dataloader, train=False, seed=seed, path="val_dataloader",
                              context=config_context(cfg))
    masker, configured = model.maskers["img"], model.maskers["img"].ratio
    rows = []
    model.mask_in_eval = True
    try:
        for ratio in ratios:
            if not 0.0 <= ratio < 1.0:
                raise ConfigError(f"--ratios: every ratio must be in [0, 1), got {ratio}")
            masker.ratio = float(ratio)
            torch.manual_seed(seed)
            metric = DepthMetric(views=("per",))
            for batch in loader:
                batch = to_device(batch, torch.device(device))
                metric.process(batch, model.predict(batch))
            rows.append({"ratio": float(ratio), **metric.evaluate()})
            print(f"mask ratio {ratio:.2f}: " + "  ".join(f"{k} {v:.4f}" for k, v in rows[-1].items() if k != "ratio"))
    finally:
        masker.ratio = configured
    return rows


def plot(curves: dict[str, list[dict]], out, trained_ratio: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    for label, rows in curves.items():
        ax.plot([r["ratio"] for r in rows], [r["per/AbsRel"] for r in rows], marker="o",
                label=f"{label} (trained at {trained_ratio[label]:.2f})")
    ax.set_xlabel("image mask ratio at evaluation")
    ax.set_ylabel("perspective depth AbsRel")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("rendered depth vs image masking (Fig. 5)", fontsize=10)
    fig.tight_layout()
    with atomic_open(out, "wb") as f:
        fig.savefig(f, format="png", dpi=120)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("checkpoint")
    p.add_argument("--ratios", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.6, 0.8])
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--json", help="also write the numbers here")
    p.add_argument("--label", default="model")
    p.add_argument("--also", nargs=3, action="append", default=[], metavar=("LABEL", "CONFIG", "CKPT"),
                   help="another model on the same plot (e.g. one pre-trained without masking)")
    p.add_argument("--cfg-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="overrides applied to every config (e.g. val_dataloader.dataset.data_root=...)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        curves, trained = {}, {}
        for label, config, ckpt in [(args.label, args.config, args.checkpoint), *args.also]:
            print(f"== {label}: {config} {ckpt}")
            model, _ = load_pretrainer(config, None, args.cfg_options)
            trained[label] = float(model.maskers["img"].ratio) if "img" in model.maskers else 0.0
            curves[label] = depth_vs_mask_ratio(config, ckpt, args.ratios, args.cfg_options, args.seed)
        plot(curves, args.out, trained)
        if args.json:
            atomic_write_json(args.json, curves)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}" + (f" and {args.json}" if args.json else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
