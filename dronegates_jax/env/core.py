"""The moving-gate course's API: ``reset`` and ``step``.

Functional, gymnax-style: ``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, done, info)``.
There is no auto-reset here: once ``done``, the state stays terminal and a
further step returns it unchanged with zero reward (``brax_env`` owns
auto-reset). ``params`` is an argument of every call, never captured, so a
speed multiplier can be changed or vmapped without recompiling.

A step runs its phases in order: move the drone and the gates, judge the move
(``termination``), sense the active gate and filter (``sensing``), pay eq. 6
(``reward``), then predict the crossing (``crossing``) and observe
(``observation``, eq. 16). This module also re-exports the names code reaches
as ``core.<name>`` (the state, the crossing search, the observation's pieces,
the slot and outcome names).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.constants import (  # noqa: F401  (slot and outcome names, re-exported)
    BOUNDARY, CROSSING_OFFSET, GATES_PASSED, HORIZON, HORIZON_GRID, INFEASIBLE, MISSED_GATE, OBS_SIZE, OUTCOMES,
    PACE, RUNNING, SUCCESS, TIMEOUT)
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env import reward as reward_lib
from dronegates_jax.env import sensing, termination, trajectory
from dronegates_jax.env.crossing import (  # noqa: F401  (the crossing search, re-exported)
    SEARCH_ROWS, crossing_prediction, intercept, intercept_at_rest, oracle_intercept, paper_horizon,
    bisected_intercept, predicted_path, reach_excess, search_window)
from dronegates_jax.env.observation import PACE_EARLY, lateral_shortfall, observation  # noqa: F401
from dronegates_jax.env.sensing import filter_config  # noqa: F401  (re-exported)
from dronegates_jax.env.target import full_step  # noqa: F401  (re-exported)
from dronegates_jax.env.types import EnvState
from dronegates_jax.filters import imm
from dronegates_jax.params import EnvParams

_TINY = 1e-6  # m: the floor under the true centre's distance pred_error_rel divides by


def _as_jax(params: EnvParams) -> EnvParams:
    """NumPy leaves -> jax arrays, so params captured in a closure (constants)
    can be indexed with traced values just like params passed as arguments."""
    return jax.tree.map(jnp.asarray, params)


def reset(key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
    """A fresh episode: drone uniform in the spawn area, every gate re-drawn
    (Algorithm 1), the filter initialised from a first measurement of gate 0."""
    params = _as_jax(params)
    k_pos, k_gates, k_meas = jax.random.split(key, 3)
    pos = jax.random.uniform(k_pos, (3,), jnp.float32, minval=params.spawn_low, maxval=params.spawn_high)
    course = gates_lib.sample(k_gates, params)
    z, _ = sensing.measure(k_meas, course.pos[0], params)
    cfg = filter_config(params)
    false = jnp.zeros((), bool)
    state = EnvState(
        pos=pos, gates=course, gates_passed=jnp.zeros((), jnp.int32), steps=jnp.zeros((), jnp.int32),
        path_length=jnp.zeros((), jnp.float32), filt=None if cfg is None else imm.init(z, cfg),
        meas=z, meas_age=jnp.ones((), jnp.float32), meas_vel=jnp.zeros(2, jnp.float32), path=trajectory.PathStats.zero(),
        done=false, success=false, crashed=false, truncated=false, outcome=jnp.zeros((), jnp.int32))
    pred, _, k = crossing_prediction(state, params)
    return observation(state, params, pred, k), state


def step(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
    """One step of dt seconds at velocity v = clip(action, -1, 1) * v_max * drone_speed_mult.

    Returns (obs, state, reward, done, info). done = terminated (success or
    failure) or truncated (max_steps). info holds success, crashed, truncated,
    terminated, outcome (index into OUTCOMES), gates_passed, gate_passed (this
    step), the reward terms of eq. 6 (r_gate, r_forward, r_complete,
    r_collision, r_time) and those added to it (r_timeout, r_shaping; both
    zero with the paper's defaults), the prediction's error at the crossing
    time (pred_error m, pred_error_rel as a fraction of the true centre's
    distance from the box origin in (y, z)), horizon (steps), feasible,
    peak_accel and rms_jerk."""
    params = _as_jax(params)
    vel = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0) * params.v_max * params.drone_speed_mult
    p0, p1 = state.pos, state.pos + vel * params.dt
    course = gates_lib.step(state.gates, params)
    path = trajectory.update(state.path, vel, params.dt)
    ev = termination.judge(state, course, p1, path, params)
    sensed = sensing.sense(key, state, course, ev.gates_passed, ev.passed, params)
    new = EnvState(
        pos=p1, gates=course, gates_passed=ev.gates_passed, steps=ev.steps,
        path_length=state.path_length + jnp.linalg.norm(p1 - p0), path=path, **sensed._asdict(),
        done=ev.terminated | ev.truncated, success=ev.success, crashed=ev.crashed, truncated=ev.truncated,
        outcome=ev.outcome)
    terms = reward_lib.terms(state, new, ev.passed, params)
    reward = sum(terms.values())
    # Past the end the episode stays where it ended.
    live = ~state.done
    new = jax.tree.map(lambda a, b: jnp.where(live, a, b), new, state)
    pred, truth, k = crossing_prediction(new, params)
    obs = observation(new, params, pred, k)
    return obs, new, reward, new.done, _info(new, ev.passed & live, terms, pred, truth, k, params)


def _info(new: EnvState, gate_passed: jax.Array, terms: dict, pred: jax.Array, truth: jax.Array, k: jax.Array,
          params: EnvParams) -> dict[str, jax.Array]:
    """``step``'s info (its docstring lists the keys) for the step that gave ``new``."""
    err = jnp.linalg.norm(pred - truth)
    return {
        "success": new.success, "crashed": new.crashed, "truncated": new.truncated,
        "terminated": new.done & ~new.truncated, "outcome": new.outcome,
        "gates_passed": new.gates_passed, "gate_passed": gate_passed,
        **terms,
        "pred_error": err, "pred_error_rel": err / jnp.maximum(jnp.linalg.norm(truth), _TINY),
        "horizon": k, "feasible": trajectory.is_feasible(new.path, params.max_accel, params.max_jerk_rms),
        "peak_accel": new.path.peak_accel, "rms_jerk": trajectory.rms_jerk(new.path),
    }
