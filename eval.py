#!/usr/bin/env python
"""``python eval.py ...``: the same command as ``dronegates-eval``
(``dronegates_jax/cli/eval.py``; ``--help`` lists the flags)."""

import sys

from dronegates_jax.cli.eval import run

if __name__ == "__main__":
    sys.exit(run())
