"""ProgramCache: a program loaded from disk computes what the jitted function
computes, in this process and in a fresh one (also when JAX's persistent
cache already held it), and anything that changes the program changes its key."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dronegates_jax.runtime.program_cache import LazyProgram, ProgramCache, program_key, signature


@jax.jit
def f(x, y):
    # reductions, a loop and a fusion: what the PPO epoch is made of
    def body(c, _):
        return jnp.tanh(c @ y) + jnp.max(c, axis=1, keepdims=True), jnp.sum(c)

    return jax.lax.scan(body, x, None, length=4)


ARGS = (jnp.arange(12.0).reshape(3, 4) / 10, jnp.eye(4) * 0.5)


def same(a, b):
    return all(np.array_equal(np.asarray(u), np.asarray(v)) for u, v in
               zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_a_loaded_program_computes_what_the_jitted_function_does(tmp_path):
    first = ProgramCache(tmp_path)
    compiled = first.compiled("f", f, ARGS, {"what": "test"})
    assert (first.hits, first.misses) == (0, 1) and len(list(tmp_path.glob("f-*.bin"))) == 1
    again = ProgramCache(tmp_path)
    loaded = again.compiled("f", f, ARGS, {"what": "test"})
    assert (again.hits, again.misses) == (1, 0)
    expect = f(*ARGS)
    assert same(compiled(*ARGS), expect) and same(loaded(*ARGS), expect)


def test_what_changes_the_program_changes_the_key_or_the_signature(tmp_path):
    base = program_key("f", {"a": 1})
    assert program_key("f", {"a": 1}) == base
    assert program_key("g", {"a": 1}) != base and program_key("f", {"a": 2}) != base
    sig = signature(ARGS)
    assert signature((ARGS[0][:2], ARGS[1])) != sig  # a shape
    assert signature((ARGS[0].astype(jnp.int32), ARGS[1])) != sig  # a dtype
    assert signature(({"x": ARGS[0]}, ARGS[1])) != sig  # the tree
    # the same name and description called differently: compiled for the new
    # arguments (not the stored program), and stored in its place
    ProgramCache(tmp_path).compiled("f", f, ARGS, {})
    other = (ARGS[0][:2], ARGS[1])
    cache = ProgramCache(tmp_path)
    assert same(cache.compiled("f", f, other, {})(*other), f(*other)) and (cache.hits, cache.misses) == (0, 1)
    assert ProgramCache(tmp_path).load("f", {})[0] == signature(other)


def test_the_environment_digest_covers_source_flags_and_jax_configuration(tmp_path, monkeypatch):
    """An old executable must never run after a change of this package's
    source, XLA_FLAGS or a JAX option: each changes the digest every key holds."""
    import shutil
    from pathlib import Path

    import dronegates_jax.runtime.program_cache as pc

    base = pc.environment_digest()
    assert pc.environment_digest() == base
    package = tmp_path / "dronegates_jax"
    shutil.copytree(Path(pc.__file__).parents[1], package, ignore=shutil.ignore_patterns("__pycache__"))
    assert pc.environment_digest(package) == base  # the same source
    env = package / "env" / "core.py"
    env.write_bytes(env.read_bytes().replace(b"_TINY = 1e-6", b"_TINY = 1e-7"))
    assert pc.environment_digest(package) != base  # one constant changed, in a subpackage
    (package / "env" / "core.py").unlink()
    assert pc.environment_digest(package) != base  # a module gone
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
    assert pc.environment_digest() != base
    monkeypatch.undo()
    assert pc.environment_digest() == base
    precision = jax.config.values["jax_default_matmul_precision"]
    try:
        jax.config.update("jax_default_matmul_precision", "highest")
        assert pc.environment_digest() != base
    finally:
        jax.config.update("jax_default_matmul_precision", precision)
    # the cache's own options do not change what is compiled: the same digest
    cache_dir = jax.config.values["jax_compilation_cache_dir"]
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "elsewhere"))
        assert pc.environment_digest() == base
    finally:
        jax.config.update("jax_compilation_cache_dir", cache_dir)


def test_compiler_options_are_part_of_the_key(tmp_path):
    options = {"xla_backend_optimization_level": 1}
    ProgramCache(tmp_path).compiled("f", f, ARGS, {}, compiler_options=options)
    assert len(list(tmp_path.glob("f-*.bin"))) == 1
    assert ProgramCache(tmp_path).load("f", {}) is None  # not the program of XLA's defaults
    assert ProgramCache(tmp_path).load("f", {}, {"xla_backend_optimization_level": 2}) is None
    cache = ProgramCache(tmp_path)
    program = cache.compiled("f", f, ARGS, {}, compiler_options=options)
    assert (cache.hits, cache.misses) == (1, 0) and same(program(*ARGS), f(*ARGS))
    plain = ProgramCache(tmp_path)
    plain.compiled("f", f, ARGS, {})
    assert (plain.hits, plain.misses) == (0, 1) and len(list(tmp_path.glob("f-*.bin"))) == 2


def test_weak_and_strong_types_share_one_program(tmp_path):
    """A fresh env state has a weak-typed leaf that the same state restored from
    a trainer state has not: a resumed run must load the fresh run's programs."""
    weak, strong = jnp.full((3, 4), 0.5), jnp.asarray(np.full((3, 4), 0.5, np.float32))
    assert weak.weak_type and not strong.weak_type
    assert signature((weak, ARGS[1])) == signature((strong, ARGS[1]))
    ProgramCache(tmp_path).compiled("f", f, (weak, ARGS[1]), {})
    cache = ProgramCache(tmp_path)
    program = cache.compiled("f", f, (strong, ARGS[1]), {})
    assert cache.hits == 1 and same(program(strong, ARGS[1]), f(strong, ARGS[1]))


def test_an_unreadable_file_is_compiled_again_and_replaced(tmp_path):
    ProgramCache(tmp_path).compiled("f", f, ARGS, {})
    (path,) = tmp_path.glob("f-*.bin")
    path.write_bytes(b"not a program")
    cache = ProgramCache(tmp_path)
    assert same(cache.compiled("f", f, ARGS, {})(*ARGS), f(*ARGS)) and cache.misses == 1
    assert path.read_bytes() != b"not a program"  # replaced by a program that loads and computes f
    again = ProgramCache(tmp_path)
    assert same(again.compiled("f", f, ARGS, {})(*ARGS), f(*ARGS)) and (again.hits, again.misses) == (1, 0)


@pytest.mark.parametrize("prefetch", [False, True])
def test_lazy_program_compiles_once_then_loads(tmp_path, prefetch, monkeypatch):
    import threading

    cache = ProgramCache(tmp_path)
    lazy = LazyProgram(cache, "f", f, {}, prefetch=prefetch)
    assert cache.misses == 0
    assert same(lazy(*ARGS), f(*ARGS)) and same(lazy(*ARGS), f(*ARGS))
    assert (cache.hits, cache.misses) == (0, 1)
    loaders = []
    original = ProgramCache.load

    def load(self, *a):
        loaders.append(threading.current_thread() is threading.main_thread())
        return original(self, *a)

    monkeypatch.setattr(ProgramCache, "load", load)
    later = ProgramCache(tmp_path)
    loaded = LazyProgram(later, "f", f, {}, prefetch=prefetch)
    assert same(loaded(*ARGS), f(*ARGS)) and (later.hits, later.misses) == (1, 0)
    assert loaders == [not prefetch]  # loaded once, in the background when prefetching


def test_prepare_in_background_compiles_beside_the_caller_and_reraises_its_error(tmp_path):
    import threading

    cache = ProgramCache(tmp_path)
    threads = []
    original = ProgramCache.compiled

    def compiled(self, *a, **kw):
        threads.append(threading.current_thread() is threading.main_thread())
        return original(self, *a, **kw)

    lazy = LazyProgram(cache, "f", f, {}, prefetch=True)
    try:
        ProgramCache.compiled = compiled
        lazy.prepare_in_background(*ARGS)
        lazy.prepare_in_background(*ARGS)  # a second request starts nothing more
        assert same(lazy(*ARGS), f(*ARGS)) and lazy.ready
    finally:
        ProgramCache.compiled = original
    assert threads == [False] and (cache.hits, cache.misses) == (0, 1)
    broken = LazyProgram(ProgramCache(None), "g", jax.jit(lambda x: x @ x), {})
    broken.prepare_in_background(jnp.ones((2, 3)))  # fails to trace, in the thread
    with pytest.raises(TypeError):
        broken(jnp.ones((2, 3)))
    assert not broken.ready


def test_before_compile_runs_after_tracing_and_only_when_compiling(tmp_path):
    """The hook train() uses to trace the evaluator beside XLA's compile of the
    epoch: called once the program is lowered (its trace done), before XLA
    compiles it, on the compiling thread; never for a program that is loaded."""
    import threading

    events = []
    original = jax.stages.Lowered.compile

    def compile_(self, *a, **kw):
        events.append("compile")
        return original(self, *a, **kw)

    def hook():
        events.append(("hook", threading.current_thread().name))

    jax.stages.Lowered.compile = compile_
    try:
        LazyProgram(ProgramCache(tmp_path), "f", f, {}).prepare(*ARGS, before_compile=hook)
        background = LazyProgram(ProgramCache(tmp_path / "other"), "f", f, {})
        background.prepare_in_background(*ARGS, before_compile=hook)
        assert same(background(*ARGS), f(*ARGS))
        loaded = LazyProgram(ProgramCache(tmp_path), "f", f, {})
        loaded.prepare(*ARGS, before_compile=hook)
    finally:
        jax.stages.Lowered.compile = original
    assert events == [("hook", "MainThread"), "compile", ("hook", "compile f"), "compile"]
    assert same(loaded(*ARGS), f(*ARGS))


def test_a_tampered_executable_fails_its_checksum_and_is_compiled_again(tmp_path):
    import pickle

    ProgramCache(tmp_path).compiled("f", f, ARGS, {})
    (path,) = tmp_path.glob("f-*.bin")
    fields = list(pickle.loads(path.read_bytes()))
    fields[3] = fields[3][:-8] + b"\x00" * 8  # the executable's bytes, its digest unchanged
    path.write_bytes(pickle.dumps(tuple(fields)))
    cache = ProgramCache(tmp_path)
    assert cache.load("f", {}) is None
    assert same(cache.compiled("f", f, ARGS, {})(*ARGS), f(*ARGS)) and cache.misses == 1


def test_programs_of_another_environment_are_dropped_and_write_failures_only_warn(tmp_path):
    stale = tmp_path / "f-0123456789abcdef-feedface.bin"  # the same program from older code
    stale.write_bytes(b"old")
    gone = tmp_path / "epoch-0123456789abcdef-feedface.bin"  # a program older code had: dropped too
    gone.write_bytes(b"old")
    cache = ProgramCache(tmp_path)
    cache.compiled("g", jax.jit(lambda x: x + 1), (jnp.ones(2),), {})  # this environment's: kept
    cache.compiled("f", f, ARGS, {})
    assert not stale.exists() and not gone.exists()
    assert len(list(tmp_path.glob("f-*.bin"))) == 1 and len(list(tmp_path.glob("g-*.bin"))) == 1
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory")
    cache = ProgramCache(blocked / "programs")
    with pytest.warns(UserWarning, match="could not store f"):
        program = cache.compiled("f", f, ARGS, {})
    assert same(program(*ARGS), f(*ARGS))


SCRIPT = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp, numpy as np
    sys.path.insert(0, {tests!r})
    from test_program_cache import f, ARGS
    n = jax.device_count()
    g = jax.pmap(lambda x: jnp.tanh(x) * 2 + x.sum(), axis_name="i")
    xs = jnp.arange(3.0 * n).reshape(n, 3)
    from dronegates_jax.runtime.program_cache import ProgramCache
    jax.config.update("jax_compilation_cache_dir", {xla!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    f(*ARGS)  # JAX's persistent cache now holds (or already held) f
    jax.clear_caches()
    g(xs)
    jax.clear_caches()
    cache = ProgramCache({programs!r})
    outs = [cache.compiled("f", f, ARGS, {{}})(*ARGS), cache.compiled("g", g, (xs,), {{}})(xs)]
    ok = all(np.array_equal(np.asarray(a), np.asarray(b))
             for a, b in zip(jax.tree.leaves(outs), jax.tree.leaves([f(*ARGS), g(xs)])))
    print(cache.hits, cache.misses, ok)
""")


@pytest.mark.slow  # JAX in fresh processes
@pytest.mark.parametrize("devices", [1, 2])
def test_programs_load_in_a_fresh_process_beside_the_persistent_cache(tmp_path, devices):
    """The failures this guards against: an executable JAX fetched from its
    persistent cache serialises without its kernels, so the copy loaded by the
    next process fails to run (ProgramCache compiles its own); and a
    one-device program loaded by a process with two devices is bound to both
    unless told which it was compiled for (f is jitted, g pmapped over every
    device)."""
    import os
    from pathlib import Path

    script = SCRIPT.format(tests=str(Path(__file__).parent), xla=str(tmp_path / "xla"),
                           programs=str(tmp_path / "programs"))
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"}
    lines = []
    for _ in range(3):  # 1: compiles; 2 and 3: load, with the persistent cache warm
        res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
        assert res.returncode == 0, res.stderr[-2000:]
        lines.append(res.stdout.split()[-3:])
    assert lines == [["0", "2", "True"], ["2", "0", "True"], ["2", "0", "True"]]


LAPACK_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from dronegates_jax.runtime.program_cache import ProgramCache
    qr = jax.jit(lambda x: jnp.linalg.qr(x)[0] @ jnp.ones(3))
    x = jnp.arange(9.0).reshape(3, 3) + jnp.eye(3)
    cache = ProgramCache({programs!r})
    out = np.asarray(cache.compiled("qr", qr, (x,), {{}})(x))  # loaded: run before any LAPACK call is lowered
    print(cache.hits, cache.misses, np.array_equal(out, np.asarray(qr(x))))
""")


@pytest.mark.slow  # JAX in a fresh process
def test_a_loaded_program_that_calls_lapack_runs_in_a_fresh_process(tmp_path):
    """jaxlib fills its LAPACK function table when it lowers a LAPACK call, not
    when it loads an executable making one: the paper preset's stored
    initialisation (a QR, for the orthogonal init) crashed every warm run
    (segmentation fault) until ProgramCache.load prepared LAPACK first."""
    script = LAPACK_SCRIPT.format(programs=str(tmp_path / "programs"))
    lines = []
    for _ in range(2):  # 1: compiles and stores; 2: loads in a fresh process
        res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
        assert res.returncode == 0, f"exit {res.returncode}: {res.stderr[-2000:]}"
        lines.append(res.stdout.split()[-3:])
    assert lines == [["0", "1", "True"], ["1", "0", "True"]]


def test_the_digest_holds_the_cpus_model_and_its_instruction_set(tmp_path, monkeypatch):
    """XLA:CPU compiles for this CPU's instruction set: two machines with one
    model name but other flags must not share a stored program."""
    import builtins

    from dronegates_jax.runtime import program_keys

    cpuinfo = tmp_path / "cpuinfo"
    real_open = builtins.open

    def fake_open(path, *args, **kwargs):
        return real_open(cpuinfo if path == "/proc/cpuinfo" else path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: sse2 avx2\n\nprocessor\t: 1\n")
    with_avx2 = program_keys._cpu_flags()
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: sse2\n")
    assert "Some CPU" in with_avx2 and "avx2" in with_avx2
    assert program_keys._cpu_flags() != with_avx2
