"""Shared fixtures: jitted functions compiled once per session, one small
trained run that every test needing a policy reuses, a way to build
hand-made states for exact cases, and one persistent compilation cache for
the whole test run (this process and every CLI it launches)."""

import os
import shutil
import tempfile
from pathlib import Path

# Before JAX is imported: a fresh cache folder for this test run, shared by the
# subprocesses the tests start (they inherit the environment). JAX reads the
# JAX_* variables at import; train.py / eval.py read DRONEGATES_JAX_CACHE.
# DRONEGATES_TESTS_CACHE names a folder to keep instead (tools/mutation.sh
# shares one across its many short test runs).
_KEEP = os.environ.get("DRONEGATES_TESTS_CACHE")
CACHE = Path(_KEEP) if _KEEP else Path(tempfile.mkdtemp(prefix="dronegates-tests-cache-"))
CACHE.mkdir(parents=True, exist_ok=True)
os.environ["DRONEGATES_JAX_CACHE"] = str(CACHE)
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
# XLA:CPU at backend optimisation level 1 with the classic loop emitters (what
# train() compiles its env-stepping programs with, compilation.py): compiles
# take about half the time, which is most of this suite's. Every check compares
# programs compiled alike (a test about XLA's defaults asks for them by name,
# XLA_DEFAULTS); DRONEGATES_TESTS_XLA_DEFAULTS=1 runs the suite at XLA's defaults.
FAST_COMPILE = "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
if not os.environ.get("DRONEGATES_TESTS_XLA_DEFAULTS"):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
XLA_DEFAULTS = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True}
"""XLA:CPU's own defaults, as explicit compile options (they override XLA_FLAGS)."""

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import dronegates_jax as dg  # noqa: E402
from dronegates_jax.runtime.compilation import enable_compile_cache  # noqa: E402

enable_compile_cache(CACHE)  # in case a plugin imported JAX before the variables were set

ROOT = Path(__file__).resolve().parents[1]

# Every EnvParams passed as an argument, so one compile serves all values.
jit_reset = jax.jit(dg.reset)
jit_step = jax.jit(dg.step)
# A batch of fresh episodes (keys (N, 2)): jitted, since an eager vmap of the
# reset compiles each of its ops on its own (about 200 small programs, 5 s).
jit_reset_batch = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))

# The shared trained run: small, but enough to learn (tests/test_training.py
# checks it beats the untrained policy by a margin): the residual preset, whose
# steering prior makes 100k steps on 256 envs enough; the default preset's
# learning is checked at full size (test_default_training_flies_the_course).
SMALL = dict(num_envs=256, timesteps=100_000, seed=0, eval_episodes=512, num_epochs=4, preset="residual")


def pytest_unconfigure(config):
    if not _KEEP:
        shutil.rmtree(CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def _fresh_traces_under_mutmut():
    """Under mutmut (tools/mutation.sh) a test must trace the code it
    calls, so that its coverage is recorded and a mutant really runs: a jitted
    function traced by an earlier test would be served from JAX's caches."""
    if os.environ.get("MUTANT_UNDER_TEST") == "stats":  # mutmut's coverage pass
        jax.clear_caches()
    yield


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
    """(folder, TrainResult) of SMALL, trained once per session through the
    session's program cache (its five programs compiled and stored: a later
    train() of the same settings loads them)."""
    from dronegates_jax.training.run import TrainConfig, train

    out = tmp_path_factory.mktemp("trained")
    return out, train(TrainConfig(**SMALL), out, compile_cache=CACHE)


@pytest.fixture(scope="session")
def loaded_run(trained_run):
    return dg.load_run(trained_run[0])


def make_run(folder: Path, hidden=None) -> Path:
    """A valid, untrained run folder (what train.py writes, minus the training):
    for the CLI checks that need a run but not a trained one."""
    from dronegates_jax.runtime.files import write_json
    from dronegates_jax.storage.run_folder import env_params_to_json, params_template, params_to_bytes
    from dronegates_jax.training.run import TrainConfig

    spec = TrainConfig().resolved()
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "config.json", {"train": {}, "spec": {**spec, "hidden": list(spec["hidden"])},
                                        "env_params": env_params_to_json(dg.EnvParams())})
    pspec = dict(spec, hidden=tuple(hidden)) if hidden else spec
    (folder / "policy.msgpack").write_bytes(params_to_bytes(params_template(pspec)))
    return folder


def static_params(**kw) -> dg.EnvParams:
    """Static gates and a perfect sensor: every number in a case can be computed by hand."""
    base = dict(pattern_probs=(1.0, 0.0, 0.0, 0.0, 0.0), meas_noise_std=0.0)
    base.update(kw)
    return dg.EnvParams(**base)


def hand_state(params: dg.EnvParams, pos, gate_yz=None, gates_passed=0, steps=0):
    """A state with the drone at pos and static gates at gate_yz (one (y, z) per
    gate; default the box's centre line for every gate of params)."""
    if gate_yz is None:
        box = np.asarray(params.box_size, np.float64)
        gate_yz = ((box[1] / 2, box[2] / 2),) * params.num_gates
    _, state = jit_reset(jax.random.PRNGKey(0), params)
    g = state.gates.replace(pos=jnp.asarray(gate_yz, jnp.float32), pattern=jnp.zeros(len(gate_yz), jnp.int32))
    idx = min(gates_passed, len(gate_yz) - 1)
    return state.replace(pos=jnp.asarray(pos, jnp.float32), gates=g,
                         gates_passed=jnp.asarray(gates_passed, jnp.int32),
                         steps=jnp.asarray(steps, jnp.int32), meas=jnp.asarray(gate_yz[idx], jnp.float32))


@pytest.fixture(scope="session")
def key():
    return jax.random.PRNGKey(0)


def tree_allclose(a, b, **kw):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), **kw)


def load_cli(name):
    """The train.py or eval.py command's module, to run its main() in this process."""
    import importlib

    return importlib.import_module(f"dronegates_jax.cli.{name}")


def one_error_line(capsys, call):
    """``call()`` must exit 2 with one line ``error: ...`` on stderr; returns that line."""
    with pytest.raises(SystemExit) as exit_:
        call()
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert exit_.value.code == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]
