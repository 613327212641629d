"""Shared helpers of the benchmark scripts: machine facts and atomic JSON output."""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    import jax

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def save_json(name: str, payload: dict) -> Path:
    """Writes benchmarks/results/<name>.json atomically and returns its path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    fd, tmp = tempfile.mkstemp(dir=RESULTS, suffix=".tmp")
    from dronegates_jax.io import _finite

    with os.fdopen(fd, "w") as f:
        json.dump(_finite(payload), f, indent=2, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)
    return path
