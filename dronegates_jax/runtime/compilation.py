"""How train() compiles: the XLA options of the programs that step the envs,
the persistent compilation cache switch (and where the program cache lives
inside it), and a timer of the seconds spent compiling.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax
from jax import monitoring

from dronegates_jax.runtime.program_cache import ProgramCache

# XLA:CPU options for train()'s programs that step the envs (initialisation,
# reset, PPO's collect step, the evaluator): at backend optimisation level 1
# with the classic loop emitters XLA compiles them in about half the CPU time
# and their runs take up to ~1.1-1.3x as long, a few milliseconds a call. The
# reset and collect programs then round some of the env's results differently
# from XLA's defaults (init and the evaluator do not): a different, equally
# valid trained policy. PPO's learn step keeps XLA's defaults: its SGD passes
# are most of a run's time and run slower under these options
# (benchmarks/bench_compile.py measures each program under both). Not for other backends, and not
# process-wide (XLA_FLAGS): a user's own programs keep XLA's defaults.
CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": False}


def compiler_options() -> dict[str, Any] | None:
    """The XLA options train() compiles with on this backend (None: XLA's defaults)."""
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None


DEFAULT_CACHE = Path.home() / ".cache" / "dronegates_jax" / "xla"
PROGRAM_DIR = "programs"  # ProgramCache's executables, inside the compilation cache directory


def enable_compile_cache(path: str | Path | None = None) -> Path | None:
    """Turns on JAX's persistent compilation cache (a second run of the same
    shapes loads instead of compiling). ``path`` None uses $DRONEGATES_JAX_CACHE
    or ~/.cache/dronegates_jax/xla; the value "off" disables it. train() keeps
    its program cache in <cache>/programs (none when "off")."""
    choice = str(path) if path is not None else os.environ.get("DRONEGATES_JAX_CACHE", str(DEFAULT_CACHE))
    if choice.lower() in ("off", "none", "0", ""):
        return None
    cache = Path(choice).expanduser()
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    # Everything, even sub-second programs: Brax's setup runs dozens of small
    # jitted helpers whose compiles add up to seconds.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


class CompileTimer:
    """Sums the seconds JAX spends compiling (XLA backend compile events)."""

    def __init__(self):
        self.seconds = 0.0
        monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, event: str, duration: float, **_):
        if event.endswith("backend_compile_duration"):
            self.seconds += duration


@dataclasses.dataclass(frozen=True)
class CompileSetup:
    """What train() compiles with: JAX's persistent cache directory (None: off),
    the program cache inside it, XLA's options and the compile timer."""

    cache: Path | None
    programs: ProgramCache
    options: dict[str, Any] | None
    timer: CompileTimer


def program_cache(cache: Path | None, folder: str = PROGRAM_DIR) -> ProgramCache:
    """The program cache in ``<cache>/<folder>`` (``cache``: what
    enable_compile_cache returned). In memory only (its directory None) when
    the cache is off, or with several processes (jax.distributed): each process
    would store and prune its own files in one directory (JAX's persistent
    cache, written by process 0 alone, still serves them)."""
    on_disk = cache is not None and jax.process_count() == 1
    return ProgramCache(cache / folder if on_disk else None)


def compile_setup(path: str | Path | None = None) -> CompileSetup:
    """Turns the caches on (``path`` as in enable_compile_cache), the program
    cache in its ``PROGRAM_DIR`` (``program_cache``), and starts the compile timer."""
    cache = enable_compile_cache(path)
    return CompileSetup(cache=cache, programs=program_cache(cache), options=compiler_options(), timer=CompileTimer())
