#!/usr/bin/env python
"""Train or pre-train from a config: ``python train.py CONFIG [--work-dir DIR] [--resume [CKPT]] ...``.

Distributed: ``torchrun --nproc_per_node 2 train.py CONFIG --launcher pytorch``.
"""

from nsmae.runner.cli import train_main

if __name__ == "__main__":
    train_main()
