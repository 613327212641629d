"""The crossing time: when (k steps ahead) the drone can meet the active gate
on its plane, and where the gate will be then.

``crossing_prediction(state, params) -> (pred, truth, k)``: the predicted
centre (2,) m [y, z] the observation carries, the true centre (2,) m at that
time (only ``info["pred_error"]`` sees it), and k (float32 steps, <=
max_horizon). With ``horizon_mode="intercept"`` (default) k is the earliest
step at which the drone, at full speed on each axis, can be at the predicted
centre (``intercept``: over the filter's predicted path, searched only in the
window where the answer can lie; in closed form for a gate assumed at rest;
on the true future centres for the oracle); with ``"paper"`` it is
Algorithm 2's distance / average speed (``paper_horizon``). Predicted centres
are folded back into the gates' bounds, as the gates themselves bounce.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.constants import HORIZON_GRID
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env.fold import fold
from dronegates_jax.env.sensing import filter_config
from dronegates_jax.env.target import full_step, target
from dronegates_jax.env.types import EnvState
from dronegates_jax.filters import imm
from dronegates_jax.params import EnvParams

_TINY = 1e-6  # m/s: the floor under the average speed paper_horizon divides by


def paper_horizon(state: EnvState, params: EnvParams) -> jax.Array:
    """Algorithm 2: t_to_gate = round(distance to the gate / average speed), in
    steps, capped at max_horizon. Average speed = path length / steps, or the
    full commanded speed before the first step."""
    dist = jnp.linalg.norm(target(state, params, true=False) - state.pos)
    nominal = jnp.linalg.norm(params.v_max * params.drone_speed_mult)
    avg = jnp.where(state.steps > 0, state.path_length / jnp.maximum(state.steps, 1) / params.dt, nominal)
    k = jnp.round(dist / jnp.maximum(avg, _TINY) / params.dt)
    return jnp.clip(k, 0.0, params.max_horizon)


def reach_excess(k: jax.Array, centre: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """Steps the drone lacks to be at ``centre`` (..., 2) m [y, z] on the active
    gate's plane after ``k`` (...) steps, flying at full speed on each axis:
    max over x, y, z of (distance on that axis / distance per step) - k.
    <= 0 where it can be there in time."""
    per_step = full_step(params)
    dx = jnp.maximum(target(state, params, true=False)[0] - state.pos[0], 0.0)
    lateral = jnp.max(jnp.abs(centre - state.pos[1:]) / per_step[1:], axis=-1)
    lateral = jnp.where(state.gates_passed >= params.num_gates, 0.0, lateral)  # the end: x only
    need = jnp.maximum(dx / per_step[0], lateral)
    return need - k


def intercept(path: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """The crossing time (steps) for predicted centres ``path`` (K, 2), one per
    k = 0..K-1 steps ahead: the earliest k <= max_horizon at which the drone,
    within its speed limits on each axis, can be on the gate's plane at the
    predicted centre (``reach_excess`` <= 0); where no k is, the one it misses
    by the fewest steps."""
    ks = jnp.arange(path.shape[0], dtype=jnp.float32)
    excess = jnp.where(ks <= params.max_horizon, reach_excess(ks, path, state, params), jnp.inf)
    feasible = excess <= 0.0
    return jnp.where(jnp.any(feasible), jnp.argmax(feasible), jnp.argmin(excess)).astype(jnp.float32)


def intercept_at_rest(centre: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """``intercept`` of a prediction that stays at ``centre`` (2,) m for every
    k (the ``none`` mode), in closed form: its excess is need - k with need
    independent of k, so the earliest reachable k is ceil(need), and where
    that is past the search's end (max_horizon, or the grid's last row) the
    least-missed k is that end. The same number as ``intercept`` on the
    constant path, without its K rows."""
    k_end = jnp.maximum(jnp.minimum(jnp.floor(params.max_horizon), HORIZON_GRID - 1), 0.0)
    need = reach_excess(jnp.zeros((), jnp.float32), centre, state, params)
    return jnp.minimum(jnp.ceil(need), k_end).astype(jnp.float32)


def oracle_intercept(gate: gates_lib.GateState, state: EnvState, params: EnvParams):
    """``intercept`` on the gate's true future centres, rolled forward one step
    at a time until the first reachable one (or max_horizon): (k, centre)."""
    kmax = jnp.minimum(params.max_horizon, HORIZON_GRID - 1)

    def cond(c):
        k, _, found, _, _, _ = c
        return ~found & (k <= kmax)

    def body(c):
        k, g, _, k_best, ex_best, pos_best = c
        ex = reach_excess(k, g.pos, state, params)
        better = ex < ex_best
        return (k + 1.0, gates_lib.step_one(g, params), ex <= 0.0, jnp.where(better, k, k_best),
                jnp.minimum(ex, ex_best), jnp.where(better, g.pos, pos_best))

    init = (jnp.zeros((), jnp.float32), gate, jnp.zeros((), bool), jnp.zeros((), jnp.float32),
            jnp.full((), jnp.inf, jnp.float32), gate.pos)
    _, _, _, k, _, pos = jax.lax.while_loop(cond, body, init)
    return k, pos


def predicted_path(state: EnvState, params: EnvParams) -> jax.Array:
    """The filter's predicted centre (K, 2) k = 0..K-1 steps ahead (imm, cv)."""
    cfg = filter_config(params)
    lo, hi = gates_lib.bounds(params)
    # Gates never leave [lo, hi] and bounce off its edges: a prediction is
    # folded back inside, as the gate itself would be.
    return fold(imm.predict_path(state.filt, HORIZON_GRID, cfg), lo, hi)


SEARCH_ROWS = 4
"""Rows of the predicted path the exhaustive search of ``bisected_intercept``
(where the path is not certified monotone) evaluates at once: the window of
the default course (lateral reach 4.5 m / 0.1 m a step, + 2 rows) takes twelve
such chunks, a wider one (a slower drone) more. The rows evaluated in all are
the window's whatever the chunk; a narrow chunk keeps the loop's body, which
the step carries whether or not the search runs, small."""

BISECTION_STEPS = 7
"""Halvings of ``bisected_intercept``: 2^7 = HORIZON_GRID rows, the widest window."""

MONOTONE_MARGIN = 0.05
"""Drone steps: ``bisected_intercept`` certifies a path only where it moves at
most 1 - this much of a drone step per step on each axis; the slack covers
float32 round-off in the path, the fold and the excess (~1e-5 steps)."""


def search_window(state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """First and last k (int32, inclusive) between which ``intercept`` over the
    whole path always finds its answer, from bounds on ``reach_excess``:

    need(k) >= a = dx / x step, so no k < ceil(a) is reachable; every folded
    centre lies in [lo, hi], so need(k) <= c = max(a, the lateral reach to
    the farther edge), and every k >= ceil(c) is. The earliest reachable k
    thus lies in [ceil(a), ceil(c)]; where none is (k capped at max_horizon
    below ceil(c)), the least-missed k has excess <= c - kmax, which no k
    below kmax - (c - a) can match (excess >= a - k). One row of slack on each
    side covers round-off in these bounds. Width ceil(c - a) + 2 rows."""
    per_step = full_step(params)
    lo, hi = gates_lib.bounds(params)
    a = jnp.maximum(target(state, params, true=False)[0] - state.pos[0], 0.0) / per_step[0]
    far = jnp.maximum(jnp.abs(hi - state.pos[1:]), jnp.abs(state.pos[1:] - lo)) / per_step[1:]
    far = jnp.where(state.gates_passed >= params.num_gates, 0.0, jnp.max(far))  # the end: x only
    c = jnp.maximum(a, far)
    kmax = jnp.clip(jnp.floor(params.max_horizon), 0.0, HORIZON_GRID - 1)
    last = jnp.minimum(jnp.ceil(c) + 1.0, kmax)
    first = jnp.maximum(last - jnp.ceil(c - a) - 1.0, 0.0)
    return first.astype(jnp.int32), last.astype(jnp.int32)


def path_rows(table: jax.Array, weighted: jax.Array, ks: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """The filter's predicted centres (..., 2) m at steps ``ks`` (int32, ...)
    ahead, folded into [lo, hi]: rows ``ks`` of ``imm.predict_path``, each its
    own dot product of ``table`` (K, 3M) (``imm.prediction_table``) row with
    ``weighted`` (3M, 2) (``imm.weighted_means``), summed in one fixed order so
    that a row is the same number whichever search asks for it."""
    h = table[ks]  # (..., 3M)
    raw = h[..., 0, None] * weighted[0]
    for c in range(1, weighted.shape[0]):
        raw = raw + h[..., c, None] * weighted[c]
    return fold(raw, lo, hi)


def _excess_key(ks: jax.Array, centres: jax.Array, last: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """``intercept``'s choice as one number to minimise: k - K where reachable
    (the earliest wins), the excess where not (the least wins), inf past ``last``."""
    kf = ks.astype(jnp.float32)
    excess = reach_excess(kf, centres, state, params)
    return jnp.where(ks > last, jnp.inf, jnp.where(excess <= 0.0, kf - HORIZON_GRID, excess))


def monotone(table: jax.Array, weighted: jax.Array, last: jax.Array, params: EnvParams) -> jax.Array:
    """Whether the predicted path provably moves at most 1 - MONOTONE_MARGIN
    drone steps per step on each axis over rows 0..``last``: then
    ``reach_excess`` falls with k (need(k + 1) <= need(k) + 1, the fold being
    1-Lipschitz), which is what ``bisected_intercept`` relies on. Bound:
    |row k+1 - row k| <= sum_c max_(j < last) |table[j + 1, c] - table[j, c]| |weighted[c]|."""
    steps = jnp.abs(jnp.diff(table, axis=0))  # (K - 1, 3M)
    reach = jnp.concatenate([jnp.zeros_like(steps[:1]), jax.lax.cummax(steps, axis=0)])  # (K, 3M): max over j < k
    bound = jnp.sum(reach[last][:, None] * jnp.abs(weighted), axis=0)  # (2,) m a step
    return jnp.all(bound <= (1.0 - MONOTONE_MARGIN) * full_step(params)[1:])


def bisected_intercept(state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """``intercept(predicted_path(state))`` and the path's row there, (k
    (steps), centre (2,) m), evaluating only the rows it needs.

    In the window [first, last] of ``search_window`` the answer is the first k
    whose excess is <= max(excess(last), 0) wherever the excess does not rise
    with k (``monotone``): the earliest reachable k if ``last`` is reachable,
    else the first of the least-missed. That first k is found by halving the
    window (BISECTION_STEPS rows, plus ``last`` and the answer's). Where the
    path is not certified monotone (a fast gate, a wild first estimate), the
    window's rows are all searched, SEARCH_ROWS at a time, for the least key
    of ``_excess_key``; under ``vmap`` that search runs only for a batch that
    holds such an env. Both searches read the rows through ``path_rows``."""
    cfg = filter_config(params)
    lo, hi = gates_lib.bounds(params)
    table = imm.prediction_table(cfg, HORIZON_GRID, state.filt.means.dtype)
    weighted = imm.weighted_means(state.filt)
    first, last = search_window(state, params)

    def excess(k):
        return reach_excess(k.astype(jnp.float32), path_rows(table, weighted, k, lo, hi), state, params)

    threshold = jnp.maximum(excess(last), 0.0)

    def halve(_, ab):  # the answer lies in [a, b]; b satisfies the test
        a, b = ab
        mid = (a + b) // 2
        ok = excess(mid) <= threshold
        return jnp.where(ok, a, mid + 1), jnp.where(ok, mid, b)

    # A loop, not unrolled: the step compiles faster (XLA's cost analysis
    # counts its body once though it runs BISECTION_STEPS times).
    _, b = jax.lax.fori_loop(0, BISECTION_STEPS, halve, (first, last))
    certified = monotone(table, weighted, last, params)
    rows = jnp.arange(SEARCH_ROWS, dtype=jnp.int32)

    def more(c):
        return ~c[0] & (c[1] <= last)

    def body(c):
        _, start, best_key, best_k = c
        ks = start + rows
        key = _excess_key(ks, path_rows(table, weighted, jnp.minimum(ks, HORIZON_GRID - 1), lo, hi), last, state,
                          params)
        i = jnp.argmin(key)
        better = key[i] < best_key  # strictly: an earlier chunk keeps a tie
        return (c[0], start + SEARCH_ROWS, jnp.where(better, key[i], best_key), jnp.where(better, ks[i], best_k))

    init = (certified, first, jnp.full((), jnp.inf, jnp.float32), b)
    k = jax.lax.while_loop(more, body, init)[3]
    return k.astype(jnp.float32), path_rows(table, weighted, k, lo, hi)


def crossing_prediction(state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The gate centre (y, z) the observation predicts for the crossing time,
    the true centre then, and the crossing time k (steps): ``intercept`` by
    default, Algorithm 2's ``paper_horizon`` with ``horizon_mode="paper"``.
    After the last gate both centres are the drone's own (y, z)."""
    idx = jnp.minimum(state.gates_passed, params.num_gates - 1)
    active = jax.tree.map(lambda a: a[idx], state.gates)
    if params.horizon_mode == "paper":
        k = paper_horizon(state, params)
        truth = gates_lib.rollout_position(active, k, params)
        lo, hi = gates_lib.bounds(params)
        if params.obs_mode in ("imm", "cv"):
            pred = fold(imm.predict(state.filt, k, filter_config(params)), lo, hi)
        elif params.obs_mode == "oracle":
            pred = truth
        else:  # none: no prediction, the gate is assumed to stay where it was seen
            pred = state.meas
    elif params.obs_mode == "oracle":
        k, truth = oracle_intercept(active, state, params)
        pred = truth
    else:
        if params.obs_mode == "none":  # the gate is assumed to stay where it was seen
            pred = state.meas
            k = intercept_at_rest(pred, state, params)
        else:
            k, pred = bisected_intercept(state, params)
        truth = gates_lib.rollout_position(active, k, params)
    done_all = state.gates_passed >= params.num_gates
    pred = jnp.where(done_all, state.pos[1:], pred)
    truth = jnp.where(done_all, state.pos[1:], truth)
    return pred, truth, k
