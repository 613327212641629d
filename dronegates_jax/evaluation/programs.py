"""The trainer's evaluator: a policy's parameters on fresh episodes through the
core env, compiled once (through the program cache) and run in chunks of its
batch. It gives the per-epoch probe (metrics.csv) and the final evaluation
(summary.json); eval.py's speed sweep compiles its chunk program the same
way. Results per episode are ``episodes.rollout``'s; ``summarize`` turns them
into rates (fractions) and means.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

from dronegates_jax.evaluation.episodes import rollout, summarize
from dronegates_jax.evaluation.sweep import sweep_cells
from dronegates_jax.policy.networks import NETWORK_KEYS, make_apply_fn
from dronegates_jax.params import EnvParams, is_static
from dronegates_jax.runtime.program_cache import LazyProgram, ProgramCache
from dronegates_jax.storage.run_folder import env_params_to_json, spec_to_json

PROBE_EPISODES = 128  # fresh evaluation episodes at every epoch boundary (and the final chunk size)


def evaluate_params(evaluator, params, env_params: EnvParams, key: jax.Array, num_episodes: int) -> dict:
    """``summarize`` over ``num_episodes`` fresh episodes, run as chunks of the
    evaluator's batch (rounded up to whole chunks), each chunk with its own key."""
    return collect_evaluation(dispatch_evaluation(evaluator, params, env_params, key, num_episodes), num_episodes)


def dispatch_evaluation(evaluator, params, env_params: EnvParams, key: jax.Array, num_episodes: int) -> list:
    """``evaluate_params``'s chunks, queued on the device (not waited for)."""
    chunks = [evaluator(params, env_params, jax.random.fold_in(key, 0))]
    size = int(np.shape(chunks[0]["success"])[0])
    chunks += [evaluator(params, env_params, jax.random.fold_in(key, k)) for k in range(1, -(-num_episodes // size))]
    return chunks


def collect_evaluation(chunks: list, num_episodes: int) -> dict:
    """Waits for ``dispatch_evaluation``'s chunks and summarises the first ``num_episodes`` episodes."""
    merged = {n: np.concatenate([np.asarray(c[n]) for c in chunks])[:max(num_episodes, 1)] for n in chunks[0]}
    return summarize(merged)


def make_evaluator(spec: dict[str, Any], num_episodes: int, horizon: int, programs: ProgramCache | None = None,
                   env_params: EnvParams | None = None, compiler_options: dict[str, Any] | None = None):
    """(params, env_params, key) -> per-episode results of ``num_episodes`` fresh
    episodes (evaluation.rollout's dict of (num_episodes,) arrays) of at most
    ``horizon`` steps, compiled once, at the first call, for
    that call's shapes (a LazyProgram: later calls must match them); through
    ``programs`` when given, so a later run loads it instead of tracing it (its
    file is told apart by ``env_params``, the values it will be called with),
    with XLA's ``compiler_options``."""
    apply = make_apply_fn(spec)

    @jax.jit
    def run(params, env_params, key):
        return rollout(functools.partial(apply, params), env_params, key, num_episodes, horizon, pred_error=False)

    return LazyProgram(programs or ProgramCache(None), "evaluator", run,
                       {"spec": spec_to_json(spec), "episodes": num_episodes, "horizon": horizon,
                        "env_params": env_params_to_json(env_params) if env_params is not None else None},
                       prefetch=True, compiler_options=compiler_options)


def make_sweep_program(spec: dict[str, Any], policy: jax.tree_util.Partial, num_episodes: int,
                       programs: ProgramCache, env_params: EnvParams):
    """(grid, keys) -> ``sweep.sweep_cells`` of a run's ``policy``
    (``make_policy_fn(spec, params)``) for a chunk of cells of course
    ``env_params`` (``sweep_speed``'s ``program``), episodes of at most its
    max_steps, compiled at the first call through ``programs``, so that a later
    process loads it instead of tracing and lowering it again. The program ``make_sweep_fn(policy, ...)``
    compiles: the parameters are an argument, so runs of one network on
    courses of the same static fields share its file."""
    horizon = int(env_params.max_steps)

    @jax.jit
    def run(args, grid, keys):
        return sweep_cells(jax.tree_util.Partial(policy.func, *args), grid, keys, num_episodes, horizon)

    # What the program bakes in: the network (one apply function per NETWORK_KEYS),
    # the episodes, the horizon and the course's static fields; the course's
    # numbers and the parameters are arguments (their shapes in the signature).
    static = {k: v for k, v in env_params_to_json(env_params).items() if is_static(k)}
    network = spec_to_json({k: spec.get(k) for k in NETWORK_KEYS})
    program = LazyProgram(programs, "sweep", run, {"network": network, "episodes": num_episodes,
                                                   "horizon": horizon, "static": static}, prefetch=True)
    return lambda grid, keys: program(policy.args, grid, keys)
