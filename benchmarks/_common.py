"""Shared helpers of the benchmark scripts: machine facts, train.py as a timed
subprocess, and atomic JSON output."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

try:
    from dronegates_jax.runtime.files import read_float_csv, read_json, write_json
except ImportError:  # an older commit's flat package, which bench_env --baseline may time
    from dronegates_jax.io import read_float_csv, read_json, write_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """What the figures were measured on: the backend ("cpu", "gpu", "tpu") and
    the devices by kind, so that a GPU figure is labelled as one."""
    import jax  # JAX only when asked: the scripts importing this module set XLA_FLAGS or start train.py first

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "devices": [str(d) for d in jax.devices()],
    }


def describe(m: dict) -> str:
    """``machine()`` in one line, printed before a benchmark's figures."""
    return (f"backend {m['backend']}, {len(m['devices'])} x {m['device_kind']} ({', '.join(m['devices'])}), "
            f"{m['cpu_count']} CPU cores, jax {m['jax']}")


def train_process(args: list[str], out: Path, cache: str | None = None) -> dict:
    """Runs ``train.py *args --out out [--cache cache]`` as its own process;
    returns its whole-process wall time, summary.json and metrics.csv rows.
    One process per run: a process that trains many times keeps every
    compiled program and eventually runs out of memory for code."""
    cmd = [sys.executable, str(ROOT / "train.py"), *args, "--out", str(out)]
    if cache:
        cmd += ["--cache", cache]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    return {"command": "python train.py " + " ".join(args), "process_wall_s": round(wall, 2),
            "summary": read_json(out / "summary.json"), "metrics": read_float_csv(out / "metrics.csv")}


def steady_sps(rows: list[dict]) -> float:
    """Env steps/s between the first and the last epoch-end of metrics.csv's
    rows: the training rate, less the start-up and the first epoch's compiles."""
    a, b = rows[0], rows[-1]
    return (float(b["env_steps"]) - float(a["env_steps"])) / (float(b["wall_seconds"]) - float(a["wall_seconds"]))


def point_mass_process() -> float:
    """Wall seconds of the reference: Brax PPO on a point mass, 300k steps, whole process."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "benchmarks.point_mass_ppo"], capture_output=True,
                         text=True, cwd=ROOT, env={**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false"})
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-2000:])
    return round(time.perf_counter() - t0, 2)


def save_json(name: str, payload: dict, folder: Path = RESULTS) -> Path:
    """Writes ``folder/<name>.json`` atomically (benchmarks/results/ by
    default; a study passes its own results folder) and returns its path."""
    return write_json(folder / f"{name}.json", payload)


def results_writer(study_file: str):
    """``save_json`` into the results folder beside a study's or a tool's script
    (``studies/<name>/results/``, ``tools/results/``): ``save_results = results_writer(__file__)``."""
    folder = Path(study_file).resolve().parent / "results"
    return lambda name, payload: save_json(name, payload, folder)
