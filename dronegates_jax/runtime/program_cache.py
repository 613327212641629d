"""Compiled programs kept on disk between runs, so a warm run skips tracing too.

JAX's persistent compilation cache saves XLA's compile, not the work before
it: every process still traces the Python code into a jaxpr and lowers it to
StableHLO to compute the cache key, for each of PPO's collect and learn
steps, the env reset, the initialisation and the evaluator.
``ProgramCache`` stores the compiled executable itself
(``jax.experimental.serialize_executable``) and loads it back without tracing;
``LazyProgram`` is one such program, compiled (or loaded, optionally in a
background thread) at its first call.

A program's file, ``<name>-<digest>-<key>.bin``, is named by its name, the
environment digest and the caller's description of it with its XLA options
(``program_keys``: what changes the program changes the name). The file
holds the argument signature and the devices it was compiled for, checked
before it is used, and a SHA-256 of the executable, checked before it is
loaded. Files from another environment (an older version of the code or
libraries) are deleted when a program is stored. A file that cannot be read,
fails its checksum or does not load is compiled again and rewritten
(atomically). Writing is best effort: a cache directory that cannot be
written costs the next run its speed, never this run its result (a warning
says so).

The stored executable is pickled, as JAX's serialize_executable makes it: like
JAX's own cache (compiled machine code), a cache directory is trusted; never
point one at files from elsewhere. Run folders never hold pickles.

Caveat: an executable JAX fetched from its own persistent cache serialises
without its kernels (jax 0.9.2), so ProgramCache compiles with that cache off;
a process that already compiled the same program through JAX's cache could
still be handed that executable from JAX's in-memory memo. train() never
compiles its five programs any other way.
"""

from __future__ import annotations

import hashlib
import pickle
import threading
import warnings
from pathlib import Path
from typing import Any, Callable

import jax
from jax.experimental import serialize_executable
from jax.experimental.compilation_cache import compilation_cache

from dronegates_jax.runtime.files import atomic_write_bytes
from dronegates_jax.runtime.program_keys import (  # noqa: F401  (environment_digest, program_key: re-exported)
    environment_digest, program_key, signature, with_options)

Loaded = tuple[str, jax.stages.Compiled]  # (the signature it was compiled for, the program)


class ProgramCache:
    """Compiles jitted or pmapped functions ahead of time, through a directory
    of serialised executables (``None``: compile in memory only).

    ``compiled(name, fn, args, description)`` returns ``fn.lower(*args).compile()``
    (a ``jax.stages.Compiled``, called like ``fn``; it donates what ``fn``
    donates), loaded from the directory when the file of that name and
    description holds a program for the same argument signature. The
    signature is stored inside and checked, so a program can be loaded
    (``load``) before its arguments exist. ``hits`` and ``misses`` count what
    happened."""

    def __init__(self, directory: str | Path | None):
        self.directory = Path(directory) if directory is not None else None
        self.hits = 0
        self.misses = 0
        # here, on the caller's thread: a prefetch thread must not compute it
        # while a compile has JAX's cache option switched
        self._digest = environment_digest()[:16] if self.directory is not None else ""

    def path(self, name: str, description: dict[str, Any]) -> Path | None:
        if self.directory is None:
            return None
        return self.directory / f"{name}-{self._digest}-{program_key(name, description)}.bin"

    def load(self, name: str, description: dict[str, Any], compiler_options: dict[str, Any] | None = None
             ) -> Loaded | None:
        """The stored program and its signature, or None when there is none
        usable (missing, unreadable, corrupted, or from an incompatible build)."""
        try:
            path = self.path(name, with_options(description, compiler_options))
            if path is None or not path.exists():
                return None
            sig, device_ids, digest, payload, in_tree, out_tree = pickle.loads(path.read_bytes())
            if hashlib.sha256(payload).hexdigest() != digest:
                return None
            by_id = {d.id: d for d in jax.devices()}
            # the devices it was compiled for, in order (by default all of the
            # process's devices, which fails for a one-device program on two)
            _prepare_lapack()
            return sig, serialize_executable.deserialize_and_load(
                payload, in_tree, out_tree, execution_devices=[by_id[i] for i in device_ids])
        except Exception:  # whatever went wrong, the answer is: compile it again
            return None

    def compiled(self, name: str, fn, args: tuple, description: dict[str, Any],
                 loaded: Loaded | None | bool = True, compiler_options: dict[str, Any] | None = None,
                 before_compile: Callable[[], None] | None = None) -> jax.stages.Compiled:
        """``loaded``: what ``load`` already returned (None: nothing stored);
        True (the default) loads here. ``compiler_options``: XLA options for
        this program's compile (``Lowered.compile``'s), part of its key.
        ``before_compile`` is called once the program is traced and lowered,
        just before XLA compiles it (never when it is loaded)."""
        if loaded is True:
            loaded = self.load(name, description, compiler_options)
        sig = signature(args)
        if loaded is not None and loaded[0] == sig:
            self.hits += 1
            return loaded[1]
        self.misses += 1
        lowered = fn.lower(*args)
        if before_compile is not None:
            before_compile()
        if self.directory is None:
            return lowered.compile(compiler_options)
        program = _compile_bypassing_persistent_cache(lowered, compiler_options)
        try:
            self._store(name, with_options(description, compiler_options), sig, program)
        except Exception as err:  # e.g. a read-only or full disk: this run goes on
            warnings.warn(f"program cache: could not store {name} in {self.directory} ({err}); "
                          "the next run will compile it again", stacklevel=2)
        return program

    def _store(self, name: str, description: dict[str, Any], sig: str, program: jax.stages.Compiled) -> None:
        try:
            payload, in_tree, out_tree = serialize_executable.serialize(program)
        except (ValueError, NotImplementedError):  # e.g. a program with closed-over constants
            return
        device_ids = [d.id for d in program.runtime_executable().local_devices()]
        path = self.path(name, description)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, pickle.dumps((sig, device_ids, hashlib.sha256(payload).hexdigest(), payload,
                                               in_tree, out_tree)))
        # programs from another environment (older code or libraries, also
        # programs the code no longer has, as the one-program PPO epoch) will
        # not load again here: drop them, so the cache does not grow
        for stale in path.parent.glob("*.bin"):
            if f"-{self._digest}-" not in stale.name:
                stale.unlink(missing_ok=True)



def _compile_bypassing_persistent_cache(lowered, compiler_options=None) -> jax.stages.Compiled:
    """``lowered.compile()`` by XLA itself: an executable fetched from JAX's
    persistent cache serialises without its kernels (jax 0.9.2: "Function ...
    not found" when the reloaded copy runs). JAX decides once per process
    whether its cache is on, so the cache is switched off and reset around the
    compile (public API), then on and reset again."""
    with _COMPILE_LOCK:  # one switch at a time: programs may compile in several threads
        enabled = jax.config.values["jax_enable_compilation_cache"]
        jax.config.update("jax_enable_compilation_cache", False)
        compilation_cache.reset_cache()
        try:
            return lowered.compile(compiler_options)
        finally:
            jax.config.update("jax_enable_compilation_cache", enabled)
            compilation_cache.reset_cache()


# XLA's compile already keeps both cores of a small machine busy, so compiles
# one after the other lose nothing; tracing (Python) runs beside them.
_COMPILE_LOCK = threading.Lock()
_LAPACK_LOCK = threading.Lock()
_lapack_ready = False


def _prepare_lapack() -> None:
    """Makes the CPU's LAPACK kernels callable before an executable is loaded.
    jaxlib fills their function table when it lowers a LAPACK call, not when
    it loads an executable that makes one: a stored program with a QR (the
    paper preset's orthogonal initialisation) run in a fresh process jumped
    through an empty table (a segmentation fault; jax 0.9.2). Lowering one
    Cholesky (public API, once per process) fills it."""
    global _lapack_ready
    if _lapack_ready or jax.default_backend() != "cpu":
        return
    with _LAPACK_LOCK:
        if not _lapack_ready:
            jax.jit(jax.lax.linalg.cholesky).lower(jax.ShapeDtypeStruct((2, 2), jax.numpy.float32))
            _lapack_ready = True


class LazyProgram:
    """``fn`` (jitted or pmapped) compiled through ``cache`` at its first call,
    for that call's arguments, then called compiled; later calls must have the
    same argument shapes (unlike a jitted function, it does not retrace). With
    ``prefetch`` a stored program starts loading at once, in a background
    thread (the load runs in XLA, mostly outside the GIL), so it is ready by
    the first call while the caller does other work; ``prepare_in_background``
    also traces and compiles it there. ``compiler_options``: XLA options for
    its compile (see ``ProgramCache.compiled``)."""

    def __init__(self, cache: ProgramCache, name: str, fn, description: dict[str, Any], prefetch: bool = False,
                 compiler_options: dict[str, Any] | None = None):
        self.cache, self.name, self.fn, self.description = cache, name, fn, description
        self.compiler_options = compiler_options
        self._program: Callable | None = None
        self._loaded: Loaded | None | bool = True  # True: not looked for yet
        self._thread = None
        self._error: BaseException | None = None
        self._compiling = False  # prepare_in_background was called
        if prefetch and cache.directory is not None:
            # not a daemon: an exit while it loads waits for it rather
            # than tearing XLA down under it
            self._thread = threading.Thread(target=self._prefetch, name=f"load {name}")
            self._thread.start()

    def _prefetch(self) -> None:
        self._loaded = self.cache.load(self.name, self.description, self.compiler_options)  # never raises

    @property
    def ready(self) -> bool:
        """Compiled or loaded: a call now does not wait for XLA."""
        return self._program is not None

    def prepare_in_background(self, *args, before_compile: Callable[[], None] | None = None) -> None:
        """Starts ``prepare(*args, before_compile=...)`` in a background thread
        (not a daemon): the tracing there runs while the caller's thread waits
        on XLA (``before_compile`` may wait for the caller's own compiles to
        finish first). The next ``prepare`` or call waits for it (and raises
        what it raised)."""
        if self._program is not None or self._compiling:
            return
        self._compiling = True
        loading = self._thread  # the prefetch, if it is still loading

        def run():
            try:
                if loading is not None:
                    loading.join()
                self._compile(*args, before_compile=before_compile)
            except BaseException as err:  # raised again on the caller's thread
                self._error = err

        self._thread = threading.Thread(target=run, name=f"compile {self.name}")
        self._thread.start()

    def _join(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def prepare(self, *args, before_compile: Callable[[], None] | None = None) -> None:
        """Compiles (or loads) the program for ``args`` now, without running it;
        ``before_compile`` as in ``ProgramCache.compiled``."""
        self._join()
        self._compile(*args, before_compile=before_compile)

    def _compile(self, *args, before_compile: Callable[[], None] | None = None) -> None:
        if self._program is None:
            self._program = self.cache.compiled(self.name, self.fn, args, self.description, loaded=self._loaded,
                                                compiler_options=self.compiler_options, before_compile=before_compile)
            self._loaded = None

    def __call__(self, *args):
        self.prepare(*args)
        return self._program(*args)
