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
        "pred_error": err_sum / jnp.maximum(err_n, 1.0) if pred_error else jnp.full_like(err_sum, jnp.nan),
    }
    if record:
        out["trace"] = trace
        out["start_pos"], out["start_gates"] = start.pos, start.gates.pos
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


# --- speed sweep (Figure 9) --------------------------------------------------------------


def speed_grid(params: EnvParams, drone_mults, gate_mults) -> EnvParams:
    """EnvParams with a leading axis over every (gate, drone) pair, row-major in
    gate multiplier: cell i is (gate_mults[i // len(drone_mults)], drone_mults[i % len(drone_mults)])."""
    d, g = np.meshgrid(np.asarray(drone_mults, np.float32), np.asarray(gate_mults, np.float32))
    d, g = d.ravel(), g.ravel()
    return jax.vmap(lambda dm, gm: params.replace(drone_speed_mult=dm, gate_speed_mult=gm))(
        jnp.asarray(d), jnp.asarray(g))


def make_sweep_fn(policy: Policy, num_episodes: int, horizon: int):
    """jitted (grid params with leading axis C, keys (C, 2)) -> per-episode results
    (C, num_episodes): one compile for any chunk of C cells; for a run's policy
    (a pytree of its parameters, as in ``evaluate``) one for every run of that
    network too."""
    if isinstance(policy, jax.tree_util.Partial):
        return lambda grid, keys: _sweep_of_policy_arg(policy, grid, keys, num_episodes, horizon)
    return jax.jit(lambda grid, keys: sweep_cells(policy, grid, keys, num_episodes, horizon))


def sweep_cells(policy: Policy, grid: EnvParams, keys: jax.Array, num_episodes: int, horizon: int):
    """Per-episode results (C, num_episodes) of ``rollout`` in each of C cells
    (grid: EnvParams with a leading axis C, keys (C, 2)); not jitted."""
    return jax.vmap(lambda p, k: rollout(policy, p, k, num_episodes, horizon, pred_error=False))(grid, keys)


_sweep_of_policy_arg = jax.jit(sweep_cells, static_argnums=(3, 4))


def _cell_sharding(devices):
    """Puts arrays with a leading cell axis across ``devices`` (no-op for one)."""
    if len(devices) == 1:
        return lambda tree: tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.asarray(devices), ("cells",)), PartitionSpec("cells"))
    return lambda tree: jax.device_put(tree, sharding)


SWEEP_EPISODES_PER_CALL = 3072
"""Episodes per compiled call of the sweep by default (3 cells of 1,024): fewer
cells a call wait less on each other's long episodes, more use the batch
better. The default 6 x 6 grid of 1,024 episodes, warm, in one process
(2026-12-17): 6 cells a call 17.0 s, 3 cells 12.6 s, 2 cells 13.3 s, 1 cell 14.7 s."""


def sweep_speed(policy: Policy, params: EnvParams, key: jax.Array, drone_mults, gate_mults,
                num_episodes: int = 1024, batches: int = 8, chunk: int | None = None,
                progress: Callable[[int, int, float], None] | None = None, devices=None,
                across_processes: bool = False, program: Callable | None = None) -> list[dict[str, float]]:
    """Figure 9: evaluation of ``policy`` at every drone x gate speed multiplier.

    The grid is vmapped over EnvParams, ``chunk`` cells per call (default:
    ``SWEEP_EPISODES_PER_CALL`` episodes' worth, at most half of each
    process's share of the cells, rounded up to a multiple of the devices),
    every call the same shape, so the whole grid compiles once.
    The cells are taken column by column (one drone multiplier, the gate
    multipliers in order): a call runs until its longest episode ends, and how
    long an episode lasts is mostly the drone's speed, so a chunk of like cells
    does not wait on the slowest drone's episodes (row by row, every chunk did).
    Each cell has its own key and a finished episode is frozen, so a cell's
    results do not depend on the chunk it is in. With several local
    devices (``devices``, default all) each chunk's cells are sharded across
    them (jax.sharding; the vmapped program is partitioned along cells).
    With ``across_processes`` (jax.distributed; every process calls it) the
    chunks are dealt out over the processes, chunk c to process c mod P, and
    their per-episode results gathered: every process returns every row, the
    same as one process gives (each cell has its own key, and its chunk the
    same cells). ``progress(done, total, success)`` is called after each
    chunk: cells done of the grid's, and the mean success rate over the cells
    this process has computed so far. ``program(grid, keys)``, when given,
    computes a chunk instead of ``make_sweep_fn(policy, ...)``: the same results
    from a program compiled elsewhere (``evaluator.make_sweep_program``, which
    a later process loads instead of tracing). Returns one row per cell with drone_speed_mult,
    gate_speed_mult and the metrics of ``summarize_batches``."""
    from dronegates_jax.runtime.distributed import gather_trees, processes

    params.validate()
    grid = speed_grid(params, drone_mults, gate_mults)
    cells = len(drone_mults) * len(gate_mults)
    devices = jax.local_devices() if devices is None else devices
    share = processes() if across_processes else None
    count, index = (share.count, share.index) if share else (1, 0)
    # two calls or more for each process, so that the dealing below spreads the work
    chunk = chunk or min(-(-cells // (2 * count)), max(1, round(SWEEP_EPISODES_PER_CALL / num_episodes)))
    chunk = -(-chunk // len(devices)) * len(devices)  # whole cells per device
    horizon = int(params.max_steps)
    fn = program or make_sweep_fn(policy, num_episodes, horizon)
    keys = jax.random.split(key, cells)
    place = _cell_sharding(devices)
    padded = -(-cells // chunk) * chunk
    # column-major: cells of one drone multiplier together (row-major index i = gate * D + drone)
    order = np.argsort(np.arange(cells) % len(drone_mults), kind="stable")
    idx = order[np.minimum(np.arange(padded), cells - 1)]  # pad the last chunk by repeating a cell
    starts = list(range(0, padded, chunk))
    # every process runs as many chunks (a collective gathers them), the last ones repeated
    mine = range(index, -(-len(starts) // count) * count, count)
    results, successes = [], []
    for done, c in enumerate(mine, start=1):
        start = starts[min(c, len(starts) - 1)]
        sel = idx[start:][:chunk]
        res = fn(place(jax.tree.map(lambda a: a[sel], grid)), place(keys[sel]))
        results.append({k: np.asarray(v) for k, v in res.items()})
        if progress is not None:
            real = min(chunk, cells - start) if c < len(starts) else 0  # a repeated chunk adds no cells
            successes.extend(np.mean(results[-1]["success"][:real], axis=-1).tolist())
            progress(min(done * chunk * count, cells), cells, float(np.mean(successes)) if successes else 0.0)
    if count > 1:
        every = gather_trees(results)
        results = [every[c % count][c // count] for c in range(len(starts))]
    rows = {}
    for start, res in zip(starts, results):
        for j, cell in enumerate(idx[start:start + chunk]):
            if start + j >= cells:
                break
            row = {"drone_speed_mult": float(np.asarray(grid.drone_speed_mult)[cell]),
                   "gate_speed_mult": float(np.asarray(grid.gate_speed_mult)[cell])}
            row.update(summarize_batches({k: v[j] for k, v in res.items()}, batches))
            rows[int(cell)] = row
    return [rows[c] for c in range(cells)]  # row-major, as speed_grid
