"""Batched evaluation of a policy on fresh episodes, and the one name the
evaluation's pieces are imported by.

``evaluate(policy, params, key, num_episodes)`` runs ``num_episodes`` vmapped
episodes for a fixed horizon of ``max_steps`` (steps after an episode ends
are masked: the core env freezes a finished state) and returns metrics as
Python floats (``summarize_batches``). ``policy`` maps a batch of
observations (N, OBS_SIZE) to actions (N, 3); it must be jittable. A run's
policy (a pytree of its parameters) is an argument of one compiled program
for every run of that network; any other callable gets a program of its own.

Re-exported here: the rollout and its metrics (``episodes``: ``rollout``,
``summarize``, ``summarize_batches``, ``across_runs``, ``Policy``,
``EQ6_TERMS``) and the speed sweep (``sweep``: ``sweep_speed``,
``SweepOptions``, ``speed_grid``, ``make_sweep_fn``, ``sweep_cells``,
``SWEEP_EPISODES_PER_CALL``).
"""

from __future__ import annotations

import jax

from dronegates_jax.evaluation.episodes import (  # noqa: F401  (re-exported)
    EQ6_TERMS, Policy, across_runs, rollout, summarize, summarize_batches)
from dronegates_jax.evaluation.sweep import (  # noqa: F401  (re-exported)
    SWEEP_EPISODES_PER_CALL, SweepOptions, make_sweep_fn, speed_grid, sweep_cells, sweep_speed)
from dronegates_jax.params import EnvParams


def evaluate(policy: Policy, params: EnvParams, key: jax.Array, num_episodes: int = 1024,
             batches: int = 8) -> dict[str, float]:
    """Fresh episodes of ``policy`` through the core env.

    Returns success rate, reward per action (eq. 18), mean return (eq. 17),
    mean episode length, gates passed, how episodes ended (ended_success,
    ended_boundary, ended_missed_gate, ended_timeout, ended_infeasible), the
    prediction's mean error at crossing time (m), the feasible fraction, and
    for each its std over ``batches`` equal slices of the episodes."""
    params.validate()
    # A run's policy (load_run, make_policy_fn) is a pytree of its parameters:
    # an argument of one program for every run of that network. So is any
    # jax.tree_util.Partial (its arguments must then be arrays or pytrees of
    # them, as jit requires); any other callable is a static argument, its
    # program compiled for it alone.
    run = _rollout_of_policy_arg if isinstance(policy, jax.tree_util.Partial) else _rollout_of_static_policy
    return summarize_batches(run(policy, params, key, num_episodes, int(params.max_steps)), batches)


_rollout_of_policy_arg = jax.jit(rollout, static_argnums=(3, 4))
_rollout_of_static_policy = jax.jit(rollout, static_argnums=(0, 3, 4))
