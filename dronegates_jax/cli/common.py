"""Shared pieces of the command lines: one-line errors (exit 2), the JAX
environment set before JAX is imported, the course flags (--scenario, --set)
with a --help that lists the scenarios and keys, and a progress bar with ETA."""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

from dronegates_jax.runtime import distributed
from dronegates_jax.runtime.errors import fail  # noqa: F401  (the commands take it from here)


def skip_final_collection() -> None:
    """Called as a command line returns: the interpreter's last garbage
    collection over JAX's and Brax's objects is a noticeable part of a short
    run; frozen objects are skipped (every output file is already closed)."""
    gc.freeze()


def run_command(main: Callable[[], int]) -> int:
    """A command's ``main`` under the multi-process exit handling
    (``distributed.run_main``); returns the exit status."""
    code = distributed.run_main(main)
    skip_final_collection()
    return code


def unwritable(out: Path) -> str | None:
    """Creates ``out`` if needed and returns what is wrong with it as a
    one-line message, or None when it takes a file (checked before any long
    work starts)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        return f"--out {out} is not writable ({err.strerror}); choose another folder"
    return None


def prepare_jax_env(devices: int = 1) -> None:
    """Before JAX is imported: quiet XLA's C++ logging (cache loads warn about
    CPU feature flags on every hit; DRONEGATES_JAX_XLA_LOGS=1 keeps them), and
    on a CPU-only host expose ``devices`` host devices (at most one per core)
    so multi-device training can run there too."""
    if not os.environ.get("DRONEGATES_JAX_XLA_LOGS"):
        # forced, not setdefault: some libraries set it to 1 on import, and
        # level 1 still prints a warning for every compilation-cache hit
        os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    if devices > 1 and "jax" not in sys.modules:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags and not _has_accelerator():
            cores = os.cpu_count() or 1
            if devices > cores:
                fail(f"--devices {devices} asks for more devices than this CPU-only host can give "
                     f"({cores} cores); use at most {cores}, or run on a machine with accelerators")
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}".strip()
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def _has_accelerator() -> bool:
    platforms = os.environ.get("JAX_PLATFORMS", "")
    return any(p in platforms for p in ("cuda", "gpu", "tpu", "rocm"))


def add_course_flags(ap: argparse.ArgumentParser, trains: bool, help_text: Callable[[], str]) -> None:
    """--scenario, --set and a --help whose text ends with ``help_text()`` (the
    scenarios and the --set keys: overrides.help_text, called only when --help
    is asked for, so nothing here imports JAX); ``ap`` is made with add_help=False."""
    if trains:
        scenario = "the course to train on, a name in dg.SCENARIOS (listed below; default paper)"
        keys = ("an EnvParams field or a setting of the preset (env.KEY / preset.KEY where both have it); "
                "applied after the scenario and the preset's own env fields")
    else:
        scenario = ("evaluate on this course (dg.SCENARIOS, listed below) with the run's preset env fields and "
                    "obs mode (default: the run's own course at its scenario's speeds)")
        keys = "an EnvParams field, applied last (on the scenario, or on the run's own course)"
    ap.add_argument("--scenario", default=None, metavar="NAME", help=scenario)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"repeatable; KEY {keys}; vectors as a,b,c, imm_transition's 2x2 row by row as a,b,c,d")

    class Help(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            parser.epilog = "\n".join(filter(None, [parser.epilog, help_text()]))
            parser.print_help()
            parser.exit()

    ap.add_argument("-h", "--help", action=Help, nargs=0, default=argparse.SUPPRESS, dest=argparse.SUPPRESS,
                    help="show this help, the scenarios and the --set keys, and exit")


class progress_printer:
    """A one-line progress bar with rate and ETA on stderr (a plain line per
    update when stderr is not a terminal). ``unit`` names what ``env_steps``
    counts (env steps for training, cells for the sweep); success and reward
    are shown when the update's metrics hold them."""

    def __init__(self, label: str, width: int = 28, unit: str = "steps"):
        self.label, self.width, self.unit, self.t0 = label, width, unit, time.perf_counter()
        self.tty = sys.stderr.isatty()
        self._open = False

    def __call__(self, p) -> None:
        frac = min(p.env_steps / max(p.total_steps, 1), 1.0)
        elapsed = time.perf_counter() - self.t0
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        filled = int(round(self.width * frac))
        bar = "#" * filled + "-" * (self.width - filled)
        m = p.metrics
        fields = [f"{self.label} [{bar}] {100 * frac:5.1f}% {p.env_steps:>9,} {self.unit}"]
        if "success_rate" in m:
            fields.append(f"success {100 * m['success_rate']:5.1f}%"
                          + (f" reward {m['episode_reward']:7.1f}" if "episode_reward" in m else ""))
        line = " | ".join(fields + [f"{elapsed:5.1f}s elapsed, ETA {eta:5.1f}s"])
        if self.tty:
            print("\r" + line, end="", file=sys.stderr, flush=True)
            self._open = True
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._open:
            print(file=sys.stderr, flush=True)
            self._open = False
