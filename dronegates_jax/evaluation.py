"""Batched evaluation: fresh episodes of a policy through the core reset/step.

``evaluate(policy, params, key, num_episodes)`` runs ``num_episodes`` vmapped
episodes for a fixed horizon of ``max_steps`` (steps after an episode ends
are masked: the core env freezes a finished state) and returns metrics as
Python floats. ``policy`` maps a batch of observations (N, OBS_SIZE) to
actions (N, 3); it must be jittable.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dronegates_jax import env as core
from dronegates_jax.params import EnvParams

Policy = Callable[[jax.Array], jax.Array]
EQ6_TERMS = ("r_gate", "r_forward", "r_complete", "r_collision", "r_time")


def rollout(policy: Policy, params: EnvParams, key: jax.Array, num_episodes: int, horizon: int,
            record: bool = False) -> dict[str, jax.Array]:
    """Per-episode results (arrays of shape (num_episodes,)) after ``horizon``
    steps (static; at least ``max_steps`` for every episode to end); with
    ``record`` also per-step traces (T, num_episodes, ...) of position, action,
    reward, gate centres, predicted centre and prediction error."""
    k_reset, k_steps = jax.random.split(key)
    obs, state = jax.vmap(core.reset, in_axes=(0, None))(jax.random.split(k_reset, num_episodes), params)
    vstep = jax.vmap(core.step, in_axes=(0, 0, 0, None))

    def body(carry, k):
        obs, state, ret, ret6, err_sum, err_n = carry
        action = policy(obs)
        live = ~state.done
        obs, state, reward, done, info = vstep(jax.random.split(k, num_episodes), state, action, params)
        counted = live & (state.gates_passed < params.num_gates)
        eq6 = sum(info[name] for name in EQ6_TERMS)
        carry = (obs, state, ret + reward, ret6 + eq6, err_sum + jnp.where(counted, info["pred_error"], 0.0),
                 err_n + counted)
        trace = None
        if record:
            trace = {"pos": state.pos, "action": jnp.clip(action, -1, 1), "reward": reward, "live": live,
                     "gates": state.gates.pos, "pred": obs[:, 10:12], "pred_error": info["pred_error"],
                     "pred_error_rel": info["pred_error_rel"], "gates_passed": state.gates_passed}
        return carry, trace

    zeros = jnp.zeros(num_episodes, jnp.float32)
    init = (obs, state, zeros, zeros, zeros, zeros)
    keys = jax.random.split(k_steps, horizon)
    if record:
        (obs, state, ret, ret6, err_sum, err_n), trace = jax.lax.scan(body, init, keys)
    else:
        # Stop as soon as every episode has ended (most end long before the
        # horizon); a finished episode's state is frozen, so this is exact.
        def cond(c):
            t, carry = c
            return (t < horizon) & ~jnp.all(carry[1].done)

        def loop(c):
            t, carry = c
            return t + 1, body(carry, keys[t])[0]

        _, (obs, state, ret, ret6, err_sum, err_n) = jax.lax.while_loop(cond, loop, (0, init))
    length = state.steps.astype(jnp.float32)
    out = {
        "success": state.success, "outcome": state.outcome, "return": ret, "return_eq6": ret6, "length": length,
        "gates_passed": state.gates_passed, "feasible": core.trajectory.is_feasible(
            state.path, params.max_accel, params.max_jerk_rms),
        "pred_error": err_sum / jnp.maximum(err_n, 1.0),
    }
    if record:
        out["trace"] = trace
    return out


def summarize(results: dict[str, jax.Array]) -> dict[str, float]:
    """Means over episodes of the per-episode results of ``rollout``."""
    r = {k: np.asarray(v) for k, v in results.items() if k != "trace"}
    length = np.maximum(r["length"], 1.0)
    out = {
        "episodes": int(r["success"].size),
        "success_rate": float(r["success"].mean()),
        # eq. 18 and eq. 17 count eq. 6's terms only, so that runs with the
        # additions (timeout penalty, shaping) compare with the paper's Table 3
        "reward_per_action": float((r["return_eq6"] / length).mean()),
        "mean_return": float(r["return_eq6"].mean()),
        "mean_return_trained": float(r["return"].mean()),  # the reward the policy was trained on
        "mean_episode_length": float(r["length"].mean()),
        "mean_gates_passed": float(r["gates_passed"].mean()),
        "feasible_rate": float(r["feasible"].mean()),
        "pred_error_m": float(r["pred_error"].mean()),
    }
    for i, name in enumerate(core.OUTCOMES[1:], start=1):
        out[f"ended_{name}"] = float((r["outcome"] == i).mean())
    return out


def evaluate(policy: Policy, params: EnvParams, key: jax.Array, num_episodes: int = 1024) -> dict[str, float]:
    """Success rate, reward per action (eq. 18), mean return (eq. 17), mean
    episode length, gates passed, how episodes ended (ended_success,
    ended_boundary, ended_missed_gate, ended_timeout, ended_infeasible), the
    prediction's mean error at crossing time (m) and the feasible fraction."""
    params.validate()
    run = jax.jit(rollout, static_argnums=(0, 3, 4))
    return summarize(run(policy, params, key, num_episodes, int(params.max_steps)))
