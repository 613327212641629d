"""The moving-gate course: reset / step, observation (eq. 16) and reward (eq. 6).

Functional, gymnax-style: ``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, done, info)``.
There is no auto-reset here: once ``done``, the state stays terminal and a
further step returns it unchanged with zero reward (``brax_env`` owns
auto-reset). ``params`` is an argument of every call, never captured, so a
speed multiplier can be changed or vmapped without recompiling.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from reference_1e9cd85 import gates as gates_lib
from dronegates_jax.env import trajectory  # unchanged since 1e9cd85: imported, not copied
from reference_1e9cd85 import imm
from dronegates_jax.env.geometry import gate_crossing, is_inside_boundaries
from dronegates_jax.params import HORIZON_GRID, EnvParams

OBS_SIZE = 20
"""Length of the observation vector, the same in every observation mode."""
CROSSING_OFFSET = slice(12, 15)
"""Observation slots of the predicted crossing point minus the drone (x, y, z), as 2 * m / box."""
HORIZON, GATES_PASSED, PACE = 15, 16, 19
"""Observation slots of the crossing time (steps / max_horizon), of the gates
passed (/ number of gates) and of the pace: the fraction of full x speed that
reaches the active gate's plane at the crossing time."""
PACE_EARLY = 1.02
"""What flying at the pace multiplies it by (the scripted flyer, the aim prior):
2 % early, so that float round-off does not leave the drone a hair short of
the plane at the crossing time."""

OUTCOMES = ("running", "success", "boundary", "missed_gate", "timeout", "infeasible")
"""Values of ``info["outcome"]`` / ``state.outcome``, by index."""
RUNNING, SUCCESS, BOUNDARY, MISSED_GATE, TIMEOUT, INFEASIBLE = range(len(OUTCOMES))

_TINY = 1e-6


@struct.dataclass
class EnvState:
    """One episode. pos (3,) m; gates: the course; gates_passed, steps int32;
    path_length m flown so far; filt: the gate filter (None in modes without
    one); meas (2,) m last valid measurement of the active gate, meas_age steps
    since it, meas_vel (2,) m/s finite-difference gate velocity; path:
    smoothness statistics; done/success/crashed/truncated bool and outcome
    (index into OUTCOMES), sticky once the episode has ended."""

    pos: jax.Array
    gates: gates_lib.GateState
    gates_passed: jax.Array
    steps: jax.Array
    path_length: jax.Array
    filt: imm.IMMState | None
    meas: jax.Array
    meas_age: jax.Array
    meas_vel: jax.Array
    path: trajectory.PathStats
    done: jax.Array
    success: jax.Array
    crashed: jax.Array
    truncated: jax.Array
    outcome: jax.Array


def _as_jax(params: EnvParams) -> EnvParams:
    """NumPy leaves -> jax arrays, so params captured in a closure (constants)
    can be indexed with traced values just like params passed as arguments."""
    return jax.tree.map(jnp.asarray, params)


def filter_config(params: EnvParams) -> imm.IMMConfig | None:
    """The gate filter the observation mode asks for (None for none / oracle).
    Its measurement std is floored at 1 mm so that a noiseless sensor keeps the
    innovation covariance positive definite."""
    common = dict(meas_std=jnp.maximum(params.meas_noise_std, 1e-3),
                  init_std=params.imm_init_std, dt=params.dt, bounds=gates_lib.bounds(params),
                  prediction=params.imm_prediction)
    if params.obs_mode == "imm":
        M = len(params.imm_models)
        return imm.IMMConfig(transition=params.imm_transition, init_mode_probs=jnp.full(M, 1.0 / M, jnp.float32),
                             process_noise=params.imm_q, rates=params.imm_rates, models=tuple(params.imm_models),
                             **common)
    if params.obs_mode == "cv":
        return imm.IMMConfig.cv_only(q=params.cv_q, **common)
    return None


def _measure(key: jax.Array, centre: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """Noisy measurement (2,) of a gate centre and whether it arrived."""
    # One draw of three uniforms (Box-Muller for the noise, one for dropout):
    # splitting the key first would double the cost of the step's RNG.
    u = jax.random.uniform(key, (3,), centre.dtype, minval=jnp.finfo(centre.dtype).tiny)
    radius = jnp.sqrt(-2.0 * jnp.log(u[0]))
    noise = radius * jnp.stack([jnp.cos(2 * jnp.pi * u[1]), jnp.sin(2 * jnp.pi * u[1])])
    return centre + params.meas_noise_std * noise, u[2] >= params.meas_dropout


def _target(state: EnvState, params: EnvParams, true: bool) -> jax.Array:
    """Where the drone is headed (3,) m: the active gate's centre (true or as
    measured), or, after the last gate, the point straight ahead on x = end_x."""
    idx = jnp.minimum(state.gates_passed, params.num_gates - 1)
    yz = state.gates.pos[idx] if true else state.meas
    gate = jnp.concatenate([params.gate_x[idx][None], yz])
    end = jnp.concatenate([params.end_x[None], state.pos[1:]])
    return jnp.where(state.gates_passed >= params.num_gates, end, gate)


def _lateral_potential(state: EnvState, params: EnvParams) -> jax.Array:
    """-shaping_lateral * distance (m) from the drone to the active gate's axis."""
    gap = jnp.linalg.norm(_target(state, params, true=True)[1:] - state.pos[1:])
    return -params.shaping_lateral * gap


def paper_horizon(state: EnvState, params: EnvParams) -> jax.Array:
    """Algorithm 2: t_to_gate = round(distance to the gate / average speed), in
    steps, capped at max_horizon. Average speed = path length / steps, or the
    full commanded speed before the first step."""
    dist = jnp.linalg.norm(_target(state, params, true=False) - state.pos)
    nominal = jnp.linalg.norm(params.v_max * params.drone_speed_mult)
    avg = jnp.where(state.steps > 0, state.path_length / jnp.maximum(state.steps, 1) / params.dt, nominal)
    k = jnp.round(dist / jnp.maximum(avg, _TINY) / params.dt)
    return jnp.clip(k, 0.0, params.max_horizon)


def full_step(params: EnvParams) -> jax.Array:
    """Distance (3,) m the drone covers in one step at full speed on each axis."""
    return jnp.asarray(params.v_max) * params.drone_speed_mult * params.dt


def reach_excess(k: jax.Array, centre: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """Steps the drone lacks to be at ``centre`` (..., 2) m [y, z] on the active
    gate's plane after ``k`` (...) steps, flying at full speed on each axis:
    max over x, y, z of (distance on that axis / distance per step) - k.
    <= 0 where it can be there in time."""
    per_step = full_step(params)
    dx = jnp.maximum(_target(state, params, true=False)[0] - state.pos[0], 0.0)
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


def _oracle_intercept(gate: gates_lib.GateState, state: EnvState, params: EnvParams):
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


def _predicted_path(state: EnvState, params: EnvParams) -> jax.Array:
    """The filter's predicted centre (K, 2) k = 0..K-1 steps ahead (imm, cv)."""
    cfg = filter_config(params)
    lo, hi = gates_lib.bounds(params)
    # Gates never leave [lo, hi] and bounce off its edges: a prediction is
    # folded back inside, as the gate itself would be.
    return gates_lib.fold(imm.predict_path(state.filt, HORIZON_GRID, cfg), lo, hi)


def _crossing_prediction(state: EnvState, params: EnvParams):
    """The gate centre (y, z) the observation predicts for the crossing time,
    the true centre then, and the crossing time k (steps): ``intercept`` by
    default, Algorithm 2's ``paper_horizon`` with ``horizon_mode="paper"``."""
    idx = jnp.minimum(state.gates_passed, params.num_gates - 1)
    active = jax.tree.map(lambda a: a[idx], state.gates)
    if params.horizon_mode == "paper":
        k = paper_horizon(state, params)
        truth = gates_lib.rollout_position(active, k, params)
        lo, hi = gates_lib.bounds(params)
        if params.obs_mode in ("imm", "cv"):
            pred = gates_lib.fold(imm.predict(state.filt, k, filter_config(params)), lo, hi)
        elif params.obs_mode == "oracle":
            pred = truth
        else:  # none: no prediction, the gate is assumed to stay where it was seen
            pred = state.meas
    elif params.obs_mode == "oracle":
        k, truth = _oracle_intercept(active, state, params)
        pred = truth
    else:
        if params.obs_mode == "none":  # the gate is assumed to stay where it was seen
            pred = state.meas
            k = intercept_at_rest(pred, state, params)
        else:
            path = _predicted_path(state, params)
            k = intercept(path, state, params)
            pred = path[k.astype(jnp.int32)]
        truth = gates_lib.rollout_position(active, k, params)
    done_all = state.gates_passed >= params.num_gates
    pred = jnp.where(done_all, state.pos[1:], pred)
    truth = jnp.where(done_all, state.pos[1:], truth)
    return pred, truth, k


def lateral_shortfall(offset: jax.Array, params: EnvParams) -> jax.Array:
    """How far (m) the drone would miss the ring flying at full speed on every
    axis: the lateral gap to ``offset`` (3,) m (crossing point - drone) minus
    the ring's radius and the lateral distance full lateral speed covers before
    full x speed reaches the gate's plane; 0 when the gate can be lined up
    without slowing down."""
    v = params.v_max  # the ratio of lateral to x speed, whatever the speed multiplier
    reach = jnp.maximum(offset[0], 0.0) * jnp.minimum(v[1], v[2]) / v[0]
    return jnp.maximum(jnp.linalg.norm(offset[1:]) - params.gate_radius - reach, 0.0)


def observation(state: EnvState, params: EnvParams, pred: jax.Array, k: jax.Array) -> jax.Array:
    """Eq. 16 plus progress, scaled to O(1), shape (OBS_SIZE,):

    [0:3] drone position, [3:6] active gate centre (measured), both mapped from
    [0, box] to [-1, 1]; [6] distance to the gate / box x; [7] average speed /
    |v_max| (nominal); [8:10] gate velocity (finite difference of measurements)
    / nominal gate speed; [10:12] predicted gate centre (y, z) at the crossing
    time, mapped like positions; [12:15] predicted crossing point minus drone
    position / box; [15] horizon / max_horizon; [16] gates passed / number of
    gates; [17] steps / max_steps; [18] lateral shortfall (how far full speed
    would miss the ring at the predicted crossing point, ``lateral_shortfall``)
    / box y; [19] pace: x distance to the plane / (k x full x speed a step),
    clipped to [0, 1] (the x action that reaches the plane at the crossing
    time k). After the last gate the "gate" is the point straight ahead on
    x = end_x."""
    box = params.box_size
    scale = lambda p: 2.0 * p / box - 1.0  # noqa: E731
    target = _target(state, params, true=False)
    done_all = state.gates_passed >= params.num_gates
    pred3 = jnp.concatenate([target[:1], pred])
    avg = state.path_length / jnp.maximum(state.steps, 1) / params.dt
    gate_vel = jnp.where(done_all, 0.0, state.meas_vel)
    per_step_x = full_step(params)[0]
    parts = [
        scale(state.pos), scale(target),
        (jnp.linalg.norm(target - state.pos) / box[0])[None],
        (avg / jnp.linalg.norm(params.v_max))[None],
        gate_vel / jnp.maximum(params.gate_speed, 1e-3),
        scale(pred3)[1:],
        2.0 * (pred3 - state.pos) / box,
        (k / params.max_horizon)[None],
        (state.gates_passed / params.num_gates)[None],
        (state.steps / params.max_steps)[None],
        (lateral_shortfall(pred3 - state.pos, params) / box[1])[None],
        jnp.clip((pred3[0] - state.pos[0]) / (jnp.maximum(k, 1.0) * per_step_x), 0.0, 1.0)[None],
    ]
    return jnp.concatenate([jnp.asarray(p, jnp.float32).reshape(-1) for p in parts])


def reset(key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
    """A fresh episode: drone uniform in the spawn area, every gate re-drawn
    (Algorithm 1), the filter initialised from a first measurement of gate 0."""
    params = _as_jax(params)
    k_pos, k_gates, k_meas = jax.random.split(key, 3)
    pos = jax.random.uniform(k_pos, (3,), jnp.float32, minval=params.spawn_low, maxval=params.spawn_high)
    course = gates_lib.sample(k_gates, params)
    z, _ = _measure(k_meas, course.pos[0], params)
    cfg = filter_config(params)
    false = jnp.zeros((), bool)
    state = EnvState(
        pos=pos, gates=course, gates_passed=jnp.zeros((), jnp.int32), steps=jnp.zeros((), jnp.int32),
        path_length=jnp.zeros((), jnp.float32), filt=None if cfg is None else imm.init(z, cfg),
        meas=z, meas_age=jnp.ones((), jnp.float32), meas_vel=jnp.zeros(2, jnp.float32), path=trajectory.PathStats.zero(),
        done=false, success=false, crashed=false, truncated=false, outcome=jnp.zeros((), jnp.int32))
    pred, _, k = _crossing_prediction(state, params)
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
    G = params.num_gates
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    vel = action * params.v_max * params.drone_speed_mult
    p0, p1 = state.pos, state.pos + vel * params.dt
    moved = state.gates
    course = gates_lib.step(moved, params)

    idx = jnp.minimum(state.gates_passed, G - 1)
    all_before = state.gates_passed >= G
    crossed, passed = gate_crossing(p0, p1, moved.pos[idx], course.pos[idx], params.gate_x[idx],
                                    params.gate_radius)
    crossed, passed = crossed & ~all_before, passed & ~all_before
    hit = crossed & ~passed
    out = ~is_inside_boundaries(p1, params.box_size)
    gates_passed = state.gates_passed + passed.astype(jnp.int32)
    path = trajectory.update(state.path, vel, params.dt)
    feasible = trajectory.is_feasible(path, params.max_accel, params.max_jerk_rms)
    reached = (gates_passed >= G) & (p1[0] >= params.end_x)
    crashed = out | hit
    infeasible = reached & ~crashed & (params.check_feasibility > 0.5) & ~feasible
    success = reached & ~crashed & ~infeasible
    terminated = crashed | success | infeasible
    steps = state.steps + 1
    truncated = (steps >= params.max_steps) & ~terminated
    outcome = jnp.select([success, hit, out, infeasible, truncated],
                         [SUCCESS, MISSED_GATE, BOUNDARY, INFEASIBLE, TIMEOUT], RUNNING)

    # Sense the active gate; a new gate is always seen and restarts the filter.
    new_idx = jnp.minimum(gates_passed, G - 1)
    z, valid = _measure(key, course.pos[new_idx], params)
    valid = valid | passed
    age = jnp.where(passed, 1.0, state.meas_age)
    meas_vel = jnp.where(passed, 0.0, jnp.where(valid, (z - state.meas) / (age * params.dt), state.meas_vel))
    filt = state.filt
    if filt is not None:
        cfg = filter_config(params)
        filt = jax.tree.map(lambda a, b: jnp.where(passed, a, b), imm.init(z, cfg),
                            imm.step(filt, z, cfg, valid))

    new = EnvState(
        pos=p1, gates=course, gates_passed=gates_passed, steps=steps,
        path_length=state.path_length + jnp.linalg.norm(p1 - p0), filt=filt,
        meas=jnp.where(valid, z, state.meas), meas_age=jnp.where(valid, 1.0, state.meas_age + 1.0),
        meas_vel=meas_vel, path=path, done=terminated | truncated, success=success, crashed=crashed,
        truncated=truncated, outcome=outcome.astype(jnp.int32))

    # Eq. 6. M: the move points at the target (cos > forward_cos_min) and
    # brings the drone closer to it, or carries it across the target's plane
    # (flying through a gate overshoots its centre, and still is progress).
    target = _target(state, params, true=True)
    move, to_target = p1 - p0, target - p0
    aligned = jnp.sum(move * to_target) > params.forward_cos_min * jnp.linalg.norm(move) * jnp.linalg.norm(to_target)
    closer = (jnp.linalg.norm(target - p1) < jnp.linalg.norm(to_target)) | ((p0[0] < target[0]) & (target[0] <= p1[0]))
    terms = {
        "r_gate": params.reward_gate * passed,
        "r_forward": params.reward_forward * (aligned & closer),
        "r_complete": params.reward_complete * success,
        "r_collision": params.penalty_collision * crashed,
        "r_time": params.penalty_time * (state.gates_passed + 1),
        "r_timeout": params.penalty_timeout * truncated,
    }
    live = ~state.done
    terms = {name: jnp.where(live, t, 0.0).astype(jnp.float32) for name, t in terms.items()}
    # Optional potential-based shaping (Ng et al. 1999; off by default), kept
    # out of the eq. 6 terms: F = gamma * phi(s') - phi(s), phi = -c * lateral
    # gap to the active gate, phi = 0 after the last gate and at the end.
    phi0 = _lateral_potential(state, params)
    phi1 = jnp.where(new.done, 0.0, _lateral_potential(new, params))
    terms["r_shaping"] = jnp.where(live, params.shaping_gamma * phi1 - phi0, 0.0).astype(jnp.float32)
    reward = sum(terms.values())

    # Past the end the episode stays where it ended.
    new = jax.tree.map(lambda a, b: jnp.where(live, a, b), new, state)
    pred, truth, k = _crossing_prediction(new, params)
    obs = observation(new, params, pred, k)
    err = jnp.linalg.norm(pred - truth)
    info = {
        "success": new.success, "crashed": new.crashed, "truncated": new.truncated,
        "terminated": new.done & ~new.truncated, "outcome": new.outcome,
        "gates_passed": new.gates_passed, "gate_passed": passed & live,
        **terms,
        "pred_error": err, "pred_error_rel": err / jnp.maximum(jnp.linalg.norm(truth), _TINY),
        "horizon": k, "feasible": trajectory.is_feasible(new.path, params.max_accel, params.max_jerk_rms),
        "peak_accel": new.path.peak_accel, "rms_jerk": trajectory.rms_jerk(new.path),
    }
    return obs, new, reward, new.done, info
