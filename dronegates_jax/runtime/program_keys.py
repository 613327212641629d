"""What names a stored program: the environment digest every program's key
shares, a program's own key, and the argument signature it was compiled for.

``environment_digest(package=None)`` (hex SHA-256) covers the source of every
module of this package (its subpackages included), the versions of jax,
jaxlib, brax, flax, optax, chex and numpy, JAX's configuration (less the
cache's and logging options, which change nothing compiled), XLA_FLAGS, the
CPU's model and flags (XLA:CPU compiles for this CPU's instruction set), the
devices and the process's place among processes. ``program_key(name,
description)`` (32 hex digits) covers the program's name and the caller's
JSON-able description of what its Python closure bakes in; ``with_options``
adds the XLA options it is compiled with. ``signature(args)`` is the
arguments' tree structure and each leaf's shape, dtype and sharding, checked
before a stored program is used. Change any of them and the program is
compiled afresh.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

_VERSIONED = ("jax", "jaxlib", "brax", "flax", "optax", "chex", "numpy")
# JAX options that change what is compiled; the cache's own and logging options do not
_CONFIG_IGNORED = ("compilation_cache", "persistent_cache", "log_compiles", "explain_cache_misses")


def environment_digest(package: Path | None = None) -> str:
    """What every program's key shares: this package's source (``package``:
    the package's folder, its subpackages included; this one by default), library versions, JAX's
    configuration, XLA_FLAGS, the CPU and the devices."""
    h = hashlib.sha256()
    root = package or Path(__file__).parents[1]
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    versions = {}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    h.update(json.dumps(versions, sort_keys=True).encode())
    config = {k: repr(v) for k, v in jax.config.values.items() if not any(s in k for s in _CONFIG_IGNORED)}
    h.update(json.dumps(config, sort_keys=True).encode())
    h.update(os.environ.get("XLA_FLAGS", "").encode())
    # XLA:CPU compiles for this CPU's instruction set: a cache shared with
    # another machine must not hand it code it cannot run
    h.update((platform.machine() + _cpu_flags()).encode())
    devices = jax.devices()
    h.update(repr([(d.platform, d.device_kind, d.id, d.process_index) for d in devices]).encode())
    h.update(repr((devices[0].client.platform_version, jax.process_index(), jax.process_count())).encode())
    return h.hexdigest()


def _cpu_flags() -> str:
    """The first processor's model name and instruction-set flags (/proc/cpuinfo),
    or what ``platform`` knows where there is no such file."""
    found: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features") and key not in found:
                    found[key] = line.strip()
                if len(found) >= 2:
                    break
    except OSError:
        pass
    return " | ".join(found.values()) or platform.processor()


def program_key(name: str, description: dict[str, Any]) -> str:
    """The hex key of program ``name`` described by ``description`` (JSON-able)."""
    h = hashlib.sha256(json.dumps({"name": name, "description": description}, sort_keys=True,
                                  default=repr).encode())
    return h.hexdigest()[:32]


def signature(args: tuple) -> str:
    """The arguments' tree structure and each leaf's shape, dtype and sharding:
    what a compiled program must be called with. Not weak types: a compiled
    program takes either (a fresh env state has a weak-typed leaf, the same
    state restored from a trainer state does not: one program serves both)."""
    leaves, tree = jax.tree.flatten(args)
    return repr(tree) + repr([(tuple(getattr(x, "shape", ())), str(getattr(x, "dtype", type(x).__name__)),
                               str(getattr(x, "sharding", ""))) for x in leaves])


def with_options(description: dict[str, Any], compiler_options: dict[str, Any] | None) -> dict[str, Any]:
    """``description`` with the XLA ``compiler_options`` it is compiled with (unchanged for none)."""
    return {**description, "compiler_options": compiler_options} if compiler_options else description

