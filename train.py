#!/usr/bin/env python
"""``python train.py ...``: the same command as ``dronegates-train``
(``dronegates_jax/cli/train.py``; ``--help`` lists the flags)."""

import sys

from dronegates_jax.cli.train import run

if __name__ == "__main__":
    sys.exit(run())
