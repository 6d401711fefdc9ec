#!/usr/bin/env python
"""Evaluate a checkpoint: ``python test.py CONFIG CKPT [--out results.json] [--cfg-options ...]``."""

from nsmae.runner.cli import test_main

if __name__ == "__main__":
    test_main()
