"""Fresh episodes of a policy through the core reset/step, and their metrics.

``rollout(policy, params, key, num_episodes, horizon)`` runs ``num_episodes``
vmapped episodes for at most ``horizon`` steps (static) and returns
per-episode arrays of shape (num_episodes,): success, outcome (an index of
``OUTCOMES``), return (the trained reward), return_eq6 (eq. 6's terms alone),
length (steps), gates_passed, feasible, pred_error (m); with ``record`` also
per-step traces (T, num_episodes, ...). Steps after an episode ends change
nothing: the core env freezes a finished state. ``policy`` maps a batch of
observations (N, OBS_SIZE) to actions (N, 3) in [-1, 1]; it must be
jittable.

``summarize`` turns those arrays into Python floats (rates are fractions in
[0, 1], means per episode), ``summarize_batches`` adds each metric's std over
equal slices of the episodes, and ``across_runs`` the mean and std over runs.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dronegates_jax.constants import PREDICTED_GATE
from dronegates_jax.env import core
from dronegates_jax.params import EnvParams

Policy = Callable[[jax.Array], jax.Array]
EQ6_TERMS = ("r_gate", "r_forward", "r_complete", "r_collision", "r_time")


def rollout(policy: Policy, params: EnvParams, key: jax.Array, num_episodes: int, horizon: int,
            record: bool = False, pred_error: bool = True) -> dict[str, jax.Array]:
    """Per-episode results (arrays of shape (num_episodes,)) after ``horizon``
    steps (static; at least ``max_steps`` for every episode to end); with
    ``record`` also per-step traces (T, num_episodes, ...) of position, action,
    reward, gate centres, predicted centre and prediction error.

    ``pred_error`` (static): also average the prediction's error at the
    crossing time. Its truth rolls the active gate up to max_horizon steps
    ahead at every step, which costs several env steps' worth; without it
    that computation is dropped from the program (pred_error is then NaN)."""
    k_reset, k_steps = jax.random.split(key)
    obs, state = jax.vmap(core.reset, in_axes=(0, None))(jax.random.split(k_reset, num_episodes), params)
    start = state
    vstep = jax.vmap(core.step, in_axes=(0, 0, 0, None))

    def body(carry, k):
        obs, state, ret, ret6, err_sum, err_n = carry
        action = policy(obs)
        live = ~state.done
        obs, state, reward, done, info = vstep(jax.random.split(k, num_episodes), state, action, params)
        counted = live & (state.gates_passed < params.num_gates)
        eq6 = sum(info[name] for name in EQ6_TERMS)
        err = jnp.where(counted, info["pred_error"], 0.0) if pred_error else err_sum * 0.0
        carry = (obs, state, ret + reward, ret6 + eq6, err_sum + err, err_n + counted)
        trace = None
        if record:
            box_yz = jnp.asarray(params.box_size)[1:]
            trace = {"pos": state.pos, "action": jnp.clip(action, -1, 1), "reward": reward, "live": live,
                     "gates": state.gates.pos, "pred": (obs[:, PREDICTED_GATE] + 1.0) / 2.0 * box_yz,
                     "pred_error": info["pred_error"], "pred_error_rel": info["pred_error_rel"],
                     "gates_passed": state.gates_passed, "horizon": info["horizon"]}
        return carry, trace

    zeros = jnp.zeros(num_episodes, jnp.float32)
    init = (obs, state, zeros, zeros, zeros, zeros)
    keys = jax.random.split(k_steps, horizon)
    if record:
        (obs, state, ret, ret6, err_sum, err_n), trace = jax.lax.scan(body, init, keys)
    else:
        obs, state, ret, ret6, err_sum, err_n = _until_all_ended(body, init, keys, horizon)
    length = state.steps.astype(jnp.float32)
    out = {
        "success": state.success, "outcome": state.outcome, "return": ret, "return_eq6": ret6, "length": length,
        "gates_passed": state.gates_passed, "feasible": core.trajectory.is_feasible(
            state.path, params.max_accel, params.max_jerk_rms),
        "pred_error": err_sum / jnp.maximum(err_n, 1.0) if pred_error else jnp.full_like(err_sum, jnp.nan),
    }
    if record:
        out["trace"] = trace
        out["start_pos"], out["start_gates"] = start.pos, start.gates.pos
    return out


def _until_all_ended(body, init, keys, horizon: int):
    """``body``'s carry after stepping over ``keys``, stopped as soon as every
    episode has ended (most end long before the horizon); a finished
    episode's state is frozen, so this is exact."""
    def cond(c):
        t, carry = c
        return (t < horizon) & ~jnp.all(carry[1].done)

    def loop(c):
        t, carry = c
        return t + 1, body(carry, keys[t])[0]

    return jax.lax.while_loop(cond, loop, (0, init))[1]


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


def summarize_batches(results: dict[str, jax.Array], batches: int) -> dict[str, float]:
    """``summarize`` of all episodes, plus ``<metric>_std``: the std of each
    metric over ``batches`` equal slices of the episodes (its spread for one run)."""
    r = {k: np.asarray(v) for k, v in results.items() if k != "trace"}
    n = r["success"].shape[-1]
    batches = max(1, min(batches, n))
    per = n // batches
    out = summarize(r)
    parts = [summarize({k: v[..., i * per:(i + 1) * per] for k, v in r.items()}) for i in range(batches)]
    for key in [k for k in out if k != "episodes"]:
        out[f"{key}_std"] = float(np.std([p[key] for p in parts]))
    out["batches"] = batches
    return out


def across_runs(results: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over runs (e.g. training seeds) and ``<metric>_std`` across them."""
    keys = [k for k in results[0] if not k.endswith("_std") and k not in ("episodes", "batches")]
    out: dict[str, float] = {"runs": len(results), "episodes": int(sum(r["episodes"] for r in results))}
    for k in keys:
        vals = [r[k] for r in results]
        out[k] = float(np.mean(vals))
        out[f"{k}_std"] = float(np.std(vals))
    return out
