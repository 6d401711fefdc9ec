#!/usr/bin/env python
"""Export the pre-trained embedding network of an NS-MAE checkpoint for fine-tuning.

    python data_tools/export_embedding.py work_dirs/<pretrain>/latest.pth embedding.pth

The output holds only the pre-trained ``embedding.*`` weights, under the detector's own
keys, so a fine-tune config loads it with ``load_from = 'embedding.pth'``. Its meta carries the
checkpoint's ``inputs`` (what the weights read: modalities, geometry, lidar frame and features, image
size and normalisation) and config; the fine-tune refuses an export whose inputs differ from its own. Parts the
checkpoint records as not pre-trained (``NSMAEPretrainer.not_pretrained``: the fuser
when BEV depth is rendered from the concatenated branch maps, as the paper) are left
out, and the fine-tune initialises them as a scratch run does.
"""

import argparse
import sys

from nsmae.errors import NsmaeError
from nsmae.fileio import atomic_torch_save
from nsmae.runner.checkpoint import extract_state_dict, load_checkpoint_file


def export_embedding(ckpt_path: str, out_path: str) -> int:
    ckpt = load_checkpoint_file(ckpt_path)
    state = extract_state_dict(ckpt, ckpt_path)
    # Parts of the embedding no reconstruction loss trained (the fuser, when BEV depth is rendered from the
    # concatenated branch maps) are left out: the fine-tune initialises them as a scratch run does.
    skip = tuple((state.get("_extra_state") or {}).get("not_pretrained", ()))
    emb = {k: v for k, v in state.items() if k.startswith("embedding.") and not k.startswith(skip)}
    if not emb:
        raise NsmaeError(f"{ckpt_path} has no 'embedding.*' weights: is it an NSMAEPretrainer (or detector) "
                         f"checkpoint? Its keys start with {sorted({k.split('.')[0] for k in state})[:8]}")
    meta = dict(ckpt.get("meta") or {})
    # What the weights read (modalities, geometry, lidar frame and features, image size and normalisation): a
    # fine-tune's load_from is checked against it; what was left out (it expects every embedding tensor but
    # those); the config they came from. Written atomically, with a checksum every load verifies.
    atomic_torch_save({"state_dict": emb, "meta": {"source": str(ckpt_path), "epoch": meta.get("epoch"),
                                                   "iter": meta.get("iter"), "inputs": meta.get("inputs"),
                                                   "not_pretrained": list(skip), "config": meta.get("config")}},
                      out_path)
    return len(emb)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="an NS-MAE pre-training checkpoint (e.g. work_dirs/<config>/latest.pth)")
    p.add_argument("out", help="where to write the embedding weights (.pth)")
    args = p.parse_args(argv)
    try:
        n = export_embedding(args.checkpoint, args.out)
    except NsmaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {n} embedding tensors to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
