"""The functional environment: hand-computed rewards and outcomes, the done
contract, vmap == loop, jit == eager, no retracing, vmapping over params."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.env import core as env_lib
from dronegates_jax.env.crossing import crossing_prediction
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.filters import imm
from dronegates_jax.env.geometry import is_inside_boundaries

import oracles
from conftest import hand_state, jit_reset, jit_reset_batch, jit_step, static_params, tree_allclose

FWD = np.array([1.0, 0.0, 0.0], np.float32)  # NumPy: importing a test module starts no JAX backend
HOVER = np.zeros(3, np.float32)


def step_once(state, action, params, seed=0):
    return jit_step(jax.random.PRNGKey(seed), state, jnp.asarray(action, jnp.float32), params)


# --- eq. 6, by hand -------------------------------------------------------------


def test_forward_step_reward():
    p = static_params()
    s = hand_state(p, (3.0, 2.5, 1.5))
    _, s2, r, done, info = step_once(s, FWD, p)
    np.testing.assert_allclose(s2.pos, [3.15, 2.5, 1.5], rtol=1e-6)
    assert float(info["r_forward"]) == 0.5 and float(info["r_time"]) == pytest.approx(-0.65)
    assert float(r) == pytest.approx(0.5 - 0.65)
    assert not bool(done)


def test_moving_away_or_sideways_earns_no_forward_term():
    p = static_params()
    s = hand_state(p, (3.0, 2.5, 1.5))
    for a in ([-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]):
        _, _, r, _, info = step_once(s, a, p)
        assert float(info["r_forward"]) == 0.0
        assert float(r) == pytest.approx(-0.65)
    _, _, r, _, info = step_once(s, HOVER, p)
    assert float(info["r_forward"]) == 0.0


def test_passing_the_active_gate():
    p = static_params()
    s = hand_state(p, (3.45, 2.5, 1.5))
    _, s2, r, done, info = step_once(s, FWD, p)
    assert bool(info["gate_passed"]) and int(info["gates_passed"]) == 1
    assert float(r) == pytest.approx(25.0 + 0.5 - 0.65)
    assert not bool(done)
    # The time penalty now counts the passed gate: -0.65 * 2.
    _, _, r, _, info = step_once(s2, HOVER, p)
    assert float(r) == pytest.approx(-1.3)


def test_fast_segment_passes_without_tunnelling():
    p = static_params(drone_speed_mult=5.0)  # 0.75 m per step in x
    s = hand_state(p, (3.2, 2.5, 1.5))
    _, s2, r, _, info = step_once(s, FWD, p)
    assert bool(info["gate_passed"]) and float(s2.pos[0]) == pytest.approx(3.95)
    # The same jump 0.8 m off the centre is a hit, not a tunnel.
    s = hand_state(p, (3.2, 3.3, 1.5))
    _, s2, r, done, info = step_once(s, FWD, p)
    assert bool(done) and bool(info["crashed"]) and int(info["outcome"]) == env_lib.MISSED_GATE
    assert float(r) == pytest.approx(-100.0 + 0.5 - 0.65)


def test_leaving_the_box_is_a_collision():
    p = static_params()
    s = hand_state(p, (1.0, 2.5, 2.95))
    _, s2, r, done, info = step_once(s, [0.0, 0.0, 1.0], p)
    assert bool(done) and bool(info["crashed"]) and int(info["outcome"]) == env_lib.BOUNDARY
    assert float(r) == pytest.approx(-100.0 - 0.65)
    assert not bool(info["success"])


def test_success_needs_every_gate_then_the_end_area():
    p = static_params()
    s = hand_state(p, (9.45, 2.5, 1.5), gates_passed=3)
    _, s2, r, done, info = step_once(s, FWD, p)
    assert bool(done) and bool(info["success"]) and int(info["outcome"]) == env_lib.SUCCESS
    # complete + forward (straight ahead is the target after the last gate) + time * (3 + 1)
    assert float(r) == pytest.approx(100.0 + 0.5 - 0.65 * 4)
    # The same flight with a gate missing is no success.
    s = hand_state(p, (9.45, 2.5, 1.5), gates_passed=2)
    _, s2, r, done, info = step_once(s, FWD, p)
    assert not bool(done) and not bool(info["success"])


def test_landing_exactly_on_the_end_line_is_a_success():
    # x speed 0.25 m/s, dt 1 s: from 9.25 the drone lands on x = end_x = 9.5
    # exactly (all numbers exact in float32); x >= end_x is the success.
    p = static_params(v_max=(0.25, 0.10, 0.10))
    _, _, _, done, info = step_once(hand_state(p, (9.25, 2.5, 1.5), gates_passed=3), FWD, p)
    assert bool(done) and bool(info["success"]) and int(info["outcome"]) == env_lib.SUCCESS


def test_after_the_last_gate_its_plane_no_longer_counts():
    # Every gate passed, the drone steps back behind the last gate's plane
    # (x = 7.5) and forwards across it again, 2 m beside its ring: no gate is
    # active, so neither a miss nor a pass; it keeps flying.
    p = static_params()
    s = hand_state(p, (7.55, 0.5, 1.5), gates_passed=3)
    for action in (-FWD, FWD):
        _, s, _, done, info = step_once(s, action, p)
        assert not bool(done) and not bool(info["crashed"]) and not bool(info["gate_passed"])
        assert int(info["outcome"]) == env_lib.RUNNING and int(info["gates_passed"]) == 3
    assert float(s.pos[0]) > 7.5


def test_gates_count_only_in_order():
    p = static_params()
    # Gate 0 (x = 3.5) is active; flying through gate 1's ring (x = 5.5) does not count.
    s = hand_state(p, (5.45, 2.5, 1.5), gates_passed=0)
    _, s2, r, done, info = step_once(s, FWD, p)
    assert not bool(info["gate_passed"]) and int(info["gates_passed"]) == 0
    # A whole course flown straight through three aligned rings, in order.
    s = hand_state(p, (1.0, 2.5, 1.5))
    passed_at = []
    for t in range(80):
        _, s, r, done, info = step_once(s, FWD, p, seed=t)
        if bool(info["gate_passed"]):
            passed_at.append((int(info["gates_passed"]), float(s.pos[0])))
        if bool(done):
            break
    assert [n for n, _ in passed_at] == [1, 2, 3]
    for (_, x), gx in zip(passed_at, [3.5, 5.5, 7.5]):  # counted on the step that crossed the plane
        assert gx - 1e-5 <= x < gx + 0.15
    assert bool(info["success"]) and float(s.pos[0]) >= 9.5


def test_feasibility_check_turns_a_success_into_a_failure():
    p = static_params(check_feasibility=1.0, max_accel=0.1)
    s = hand_state(p, (9.45, 2.5, 1.5), gates_passed=3)  # from rest to 0.15 m/s: 0.15 m/s^2 > 0.1
    _, _, r, done, info = step_once(s, FWD, p)
    assert bool(done) and not bool(info["success"]) and int(info["outcome"]) == env_lib.INFEASIBLE
    assert float(info["r_complete"]) == 0.0
    p = p.replace(check_feasibility=0.0)
    _, _, r, done, info = step_once(s, FWD, p)
    assert bool(info["success"]) and not bool(info["feasible"])


# --- done / truncation contract -------------------------------------------------


def test_truncation_and_terminal_state_is_frozen():
    p = static_params(max_steps=5.0, penalty_timeout=-7.0)
    s = hand_state(p, (1.0, 2.5, 1.5))
    for t in range(5):
        obs, s, r, done, info = step_once(s, HOVER, p, seed=t)
    assert bool(done) and bool(info["truncated"]) and not bool(info["terminated"])
    assert int(info["outcome"]) == env_lib.TIMEOUT
    assert float(r) == pytest.approx(-0.65 - 7.0) and float(info["r_timeout"]) == -7.0
    # No auto-reset: stepping a done state returns it unchanged, with zero reward.
    obs2, s2, r2, done2, info2 = step_once(s, FWD, p, seed=9)
    tree_allclose(s2, s)
    np.testing.assert_array_equal(obs2, obs)
    assert float(r2) == 0.0 and bool(done2) and bool(info2["truncated"])
    assert not bool(info2["gate_passed"])


def test_crashed_state_stays_crashed():
    p = static_params()
    s = hand_state(p, (1.0, 2.5, 2.95))
    _, s, _, _, _ = step_once(s, [0, 0, 1.0], p)
    _, s2, r, done, info = step_once(s, [0, 0, -1.0], p)
    assert bool(done) and bool(info["crashed"]) and float(r) == 0.0
    tree_allclose(s2, s)


# --- reset, observation ----------------------------------------------------------


def test_reset_lands_in_spawn_area_and_observation_shape():
    p = dg.EnvParams()
    obs, s = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(1), 4096), p)
    pos = np.asarray(s.pos)
    assert np.all(pos >= np.asarray(p.spawn_low)) and np.all(pos <= np.asarray(p.spawn_high))
    assert obs.shape == (4096, dg.OBS_SIZE) and obs.dtype == jnp.float32
    assert np.all(np.abs(np.asarray(obs)) <= 2.0)  # scaled to O(1)
    # The spawn area is used, not a point.
    assert pos[:, 0].max() - pos[:, 0].min() > 1.9 and pos[:, 1].max() - pos[:, 1].min() > 4.9


def test_observation_modes_differ_only_in_the_prediction():
    key = jax.random.PRNGKey(5)
    outs = {}
    for mode in dg.OBS_MODES:
        p = dg.EnvParams(obs_mode=mode)
        obs, s = jit_reset(key, p)
        for t in range(5):
            obs, s, *_ = jit_step(jax.random.PRNGKey(t), s, jnp.array([0.8, 0.1, 0.0]), p)
        outs[mode] = np.asarray(obs)
    # the prediction, the crossing point, the crossing time (it depends on the
    # prediction: env.intercept), the shortfall and the pace
    pred_slots = np.r_[10:16, 18, 19]
    others = np.setdiff1d(np.arange(dg.OBS_SIZE), pred_slots)
    for mode in dg.OBS_MODES:
        np.testing.assert_allclose(outs[mode][others], outs["imm"][others], atol=1e-6)
    assert not np.allclose(outs["imm"][pred_slots], outs["none"][pred_slots])
    assert not np.allclose(outs["oracle"][pred_slots], outs["none"][pred_slots])


def test_oracle_prediction_is_exact():
    p = dg.EnvParams(obs_mode="oracle", pattern_probs=(0.0, 0.25, 0.25, 0.25, 0.25))
    obs, s = jit_reset(jax.random.PRNGKey(2), p)
    _, s, r, d, info = step_once(s, [0.5, 0.0, 0.0], p)
    assert float(info["pred_error"]) < 1e-5
    # ...and the truth it is compared to really is k steps on: gate 0 stepped k
    # times by the reference law of its pattern (tests/oracles.py, not gates.step).
    k = int(info["horizon"])
    truth = oracles.gate_after(oracles.gate_dict(jax.device_get(s.gates), 0), k, p)
    g = s.gates.replace(pos=s.gates.pos.at[0].set(jnp.asarray(truth, jnp.float32)))
    np.testing.assert_allclose(g.pos[0], crossing_prediction(s, env_lib._as_jax(p))[1], atol=1e-5)
    # ...and the observation carries it: the predicted centre's slots are that position
    obs = observation_after(s, p)
    box_yz = np.asarray(p.box_size)[1:]
    np.testing.assert_allclose((np.asarray(obs[10:12]) + 1) / 2 * box_yz, g.pos[0], atol=1e-5)
    np.testing.assert_allclose(obs[12:15] * np.asarray(p.box_size) / 2,
                               np.r_[3.5, g.pos[0]] - np.asarray(s.pos), atol=1e-5)
    assert float(obs[15]) == pytest.approx(k / float(p.max_horizon))


def observation_after(state, params):
    pj = env_lib._as_jax(params)
    pred, _, k = crossing_prediction(state, pj)
    return env_lib.observation(state, pj, pred, k)


# --- the crossing time, by hand ------------------------------------------------------


def crossing(state, params):
    pred, truth, k = crossing_prediction(state, env_lib._as_jax(params))
    return np.asarray(pred), np.asarray(truth), float(k)


@pytest.mark.parametrize("mode", ["none", "oracle", "cv"])
@pytest.mark.parametrize("pos, expect", [
    ((1.5, 2.5, 1.5), 14.0),   # on the axis: 2 m of x at 0.15 m/s a step: 13.3 -> 14 steps
    ((1.5, 0.5, 1.5), 20.0),   # 2 m lateral at 0.10 m/s a step outlasts the x distance
    ((3.0, 2.5, 2.5), 10.0),   # 1 m in z at 0.10 m/s: 10 steps (x needs 3.3)
    ((3.0, 2.5, 1.5), 4.0),    # x alone: 0.5 / 0.15 = 3.3 -> 4
])
def test_intercept_of_a_static_gate_by_hand(mode, pos, expect):
    p = static_params(obs_mode=mode)
    s = hand_state(p, pos)  # gate 0 static at x 3.5, (y, z) = (2.5, 1.5)
    if mode == "cv":  # a filter that has just seen the gate: at rest, where it is
        s = s.replace(filt=imm.init(jnp.asarray([2.5, 1.5]), env_lib.filter_config(env_lib._as_jax(p))))
    pred, truth, k = crossing(s, p)
    assert k == expect
    np.testing.assert_allclose(truth, [2.5, 1.5], atol=1e-6)
    np.testing.assert_allclose(pred, [2.5, 1.5], atol=1e-6)


@pytest.mark.parametrize("dt", [1.0, 0.5])
def test_intercept_of_a_moving_gate_by_hand(dt):
    # Gate 0 bounces at 0.03 m/s in +y, starting 1 m to the drone's side: the
    # drone (0.10 m/s laterally) can meet it once 1 + 0.03 t <= 0.10 t, t >= 14.29 s,
    # while x needs 1.5 m / 0.15 m/s = 10 s. In steps: ceil(14.29 / dt).
    p = static_params(obs_mode="oracle", dt=dt, pattern_probs=(0.0, 1.0, 0.0, 0.0, 0.0))
    s = hand_state(p, (2.0, 1.5, 1.5))
    g = s.gates.replace(pattern=jnp.full(3, gates_lib.BOUNCE, jnp.int32), pos=jnp.asarray([[2.5, 1.5]] * 3),
                        unit=jnp.asarray([[1.0, 0.0]] * 3))
    s = s.replace(gates=g)
    pred, truth, k = crossing(s, p)
    assert k == np.ceil(1.0 / 0.07 / dt)
    np.testing.assert_allclose(pred, [2.5 + 0.03 * k * dt, 1.5], atol=1e-5)
    # the paper's rule instead: round(distance / full commanded speed) before the first step
    pp = p.replace(horizon_mode="paper")
    _, _, k_paper = crossing(s, pp)
    dist = np.hypot(1.5, 1.0)
    assert k_paper == np.round(dist / np.hypot(0.15, np.hypot(0.1, 0.1)) / dt)


def test_paper_horizon_uses_the_average_path_speed():
    # Algorithm 2 after some flying: 3 m flown in 30 steps is 0.1 m/s average
    p = static_params(horizon_mode="paper", max_horizon=127.0)
    s = hand_state(p, (1.5, 2.5, 1.5), steps=30).replace(path_length=jnp.float32(3.0))
    assert crossing(s, p)[2] == 20.0  # 2 m / 0.1 m/s
    assert crossing(s, p.replace(max_horizon=15.0))[2] == 15.0  # capped
    # dt 0.5 s: the same 3 m in 30 steps is 15 s, 0.2 m/s; 2 m then take 10 s = 20 steps
    q = p.replace(dt=0.5)
    assert crossing(hand_state(q, (1.5, 2.5, 1.5), steps=30).replace(path_length=jnp.float32(3.0)), q)[2] == 20.0
    # before the first step: the full commanded speed, |(0.15, 0.1, 0.1)| * 2 m/s, over 2 m at 0.5 s a step
    fast = q.replace(drone_speed_mult=2.0)
    expect = np.round(2.0 / (2.0 * np.sqrt(0.15**2 + 0.02)) / 0.5)
    assert crossing(hand_state(fast, (1.5, 2.5, 1.5)), fast)[2] == expect == 10.0


def test_unreachable_gate_gives_the_least_missed_crossing_time():
    # A gate 3 m to the side at x 3.5, the drone 0.1 m from its plane, with a
    # 5 step horizon cap: no k <= 5 reaches it (30 steps of lateral flight); the
    # least shortfall is at the cap.
    p = static_params(obs_mode="none", max_horizon=5.0)
    s = hand_state(p, (3.4, 0.6, 1.5), gate_yz=((3.6, 1.5),) * 3)
    assert crossing(s, p)[2] == 5.0


@pytest.mark.parametrize("offset, expect", [
    ((1.5, 0.3, 0.0), 0.0),        # inside the ring already
    ((1.5, 2.0, 0.0), 0.5),        # 2 m gap - 0.5 m radius - 1.5 m * 0.10 / 0.15 = 1 m reach
    ((3.0, 0.0, 2.5), 0.0),        # 2.5 - 0.5 - 2 = 0: just reachable at full speed
    ((0.0, 3.0, 4.0), 4.5),        # on the plane: |(3, 4)| - 0.5, no reach left
    ((-1.0, 3.0, 4.0), 4.5),       # past the plane counts as on it
])
def test_lateral_shortfall_by_hand(offset, expect):
    p = static_params()
    got = env_lib.lateral_shortfall(jnp.asarray(offset, jnp.float32), env_lib._as_jax(p))
    assert float(got) == pytest.approx(expect, abs=1e-6)
    # the same ratio of speeds at any multiplier: the shortfall does not change
    fast = env_lib._as_jax(p.replace(drone_speed_mult=3.0))
    assert float(env_lib.lateral_shortfall(jnp.asarray(offset, jnp.float32), fast)) == pytest.approx(expect, abs=1e-6)


def test_observation_carries_the_shortfall_to_the_predicted_crossing_point():
    p = static_params(obs_mode="oracle")
    s = hand_state(p, (3.0, 0.5, 0.5))  # gate 0 static at x 3.5, (y, z) = (2.5, 1.5)
    obs, *_ = step_once(s, HOVER, p)
    # offset (0.5, 2, 1) m: |(2, 1)| - 0.5 radius - 0.5 * 0.10 / 0.15 reach, over box y = 5 m
    assert float(obs[18]) == pytest.approx((np.sqrt(5.0) - 0.5 - 0.5 / 1.5) / 5.0, abs=1e-5)


# --- transformations --------------------------------------------------------------


def rollout_actions(n, T, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-0.4, 1.0, (T, n, 3)), jnp.float32)


def test_vmap_equals_python_loop():
    p = dg.EnvParams()
    n, T = 6, 12
    keys = jax.random.split(jax.random.PRNGKey(7), n)
    acts = rollout_actions(n, T)
    obs_b, s_b = jit_reset_batch(keys, p)
    vstep = jax.jit(jax.vmap(dg.step, in_axes=(0, 0, 0, None)))
    singles = [jit_reset(keys[i], p) for i in range(n)]
    for t in range(T):
        step_keys = jax.random.split(jax.random.PRNGKey(100 + t), n)
        obs_b, s_b, r_b, d_b, info_b = vstep(step_keys, s_b, acts[t], p)
        for i in range(n):
            obs_i, s_i, r_i, d_i, info_i = jit_step(step_keys[i], singles[i][1], acts[t, i], p)
            singles[i] = (obs_i, s_i)
            # float32: the IMM's mode probabilities differ in the 5th digit
            # between compilations; a wrong index or key would differ at O(1).
            np.testing.assert_allclose(obs_b[i], obs_i, atol=1e-4)
            np.testing.assert_allclose(r_b[i], r_i, atol=1e-4)
            assert bool(d_b[i]) == bool(d_i)
            tree_allclose(jax.tree.map(lambda a: np.asarray(a)[i], s_b), s_i, atol=1e-4, rtol=1e-4)


@pytest.mark.slow  # every op of a step compiled on its own (~670 compiles)
def test_jit_equals_eager():
    p = dg.EnvParams()
    obs_e, s_e = dg.reset(jax.random.PRNGKey(8), p)
    obs_j, s_j = jit_reset(jax.random.PRNGKey(8), p)
    np.testing.assert_allclose(obs_e, obs_j, atol=1e-6)
    acts = rollout_actions(1, 3, seed=1)[:, 0]
    with jax.disable_jit():
        eager = []
        s = s_e
        for t in range(3):
            out = dg.step(jax.random.PRNGKey(t), s, acts[t], p)
            s = out[1]
            eager.append(out)
    s = s_j
    for t in range(3):
        out = jit_step(jax.random.PRNGKey(t), s, acts[t], p)
        s = out[1]
        tree_allclose(out[:4], eager[t][:4], atol=1e-4, rtol=1e-4)
        tree_allclose(out[4], eager[t][4], atol=1e-4, rtol=1e-4)


def test_changing_speed_multipliers_does_not_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(key, params):
        obs, s = dg.reset(key, params)
        obs, s, r, d, info = dg.step(key, s, FWD, params)
        return s.pos, s.gates.pos

    chex.clear_trace_counter()
    base = dg.EnvParams()
    outs = []
    for drone, gate in [(1.0, 1.0), (2.0, 3.0), (0.5, 10), (3, 0.25)]:  # ints and floats alike
        outs.append(run(jax.random.PRNGKey(0), base.replace(drone_speed_mult=drone, gate_speed_mult=gate)))
    # The values did reach the computation.
    assert not np.allclose(outs[0][0], outs[1][0])
    assert not np.allclose(outs[0][1], outs[1][1])


def test_vmap_over_params():
    base = dg.EnvParams()
    mults = jnp.array([0.5, 1.0, 2.0, 4.0])
    batched = jax.vmap(lambda m: base.replace(drone_speed_mult=m, gate_speed_mult=m))(mults)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    obs, s = jax.jit(jax.vmap(dg.reset))(keys, batched)
    obs, s2, r, d, info = jax.jit(jax.vmap(dg.step, in_axes=(0, 0, 0, 0)))(keys, s, jnp.tile(FWD, (4, 1)), batched)
    np.testing.assert_allclose(s2.pos[:, 0] - s.pos[:, 0], 0.15 * np.asarray(mults), rtol=1e-5)
    for i, m in enumerate(mults):
        pi = base.replace(drone_speed_mult=float(m), gate_speed_mult=float(m))
        _, si = jit_reset(keys[i], pi)
        _, si2, ri, *_ = jit_step(keys[i], si, FWD, pi)
        np.testing.assert_allclose(s2.pos[i], si2.pos, atol=1e-6)
        np.testing.assert_allclose(s2.gates.pos[i], si2.gates.pos, atol=1e-6)
        np.testing.assert_allclose(r[i], ri, atol=1e-6)


def test_long_random_rollouts_stay_finite():
    p = dg.EnvParams(meas_dropout=0.3, gate_speed_mult=3.0)
    n, T = 256, 210

    @jax.jit
    def run(key):
        keys = jax.random.split(key, n)
        obs, s = jax.vmap(dg.reset, in_axes=(0, None))(keys, p)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.uniform(ka, (n, 3), minval=-1.0, maxval=1.0) + jnp.array([0.6, 0.0, 0.0])
            obs, s2, r, d, info = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, n), s, a, p)
            lo, hi = gates_lib.bounds(p)
            gates_ok = jnp.all((s2.gates.pos >= lo - 1e-5) & (s2.gates.pos <= hi + 1e-5))
            inside = is_inside_boundaries(s2.pos, p.box_size)
            finite = (jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(r))
                      & jnp.all(jnp.isfinite(s2.filt.covs)) & jnp.all(jnp.isfinite(s2.filt.mode_probs)))
            return s2, (finite, gates_ok, jnp.all(inside | d), jnp.mean(d))

        s, (finite, gates_ok, inside_or_done, frac_done) = jax.lax.scan(body, s, jax.random.split(key, T))
        return finite, gates_ok, inside_or_done, frac_done, s.outcome

    finite, gates_ok, inside_or_done, frac_done, outcome = run(jax.random.PRNGKey(0))
    assert bool(jnp.all(finite)) and bool(jnp.all(gates_ok)) and bool(jnp.all(inside_or_done))
    assert float(frac_done[-1]) == 1.0  # every episode ended within 210 steps (max_steps 200)
    assert set(np.unique(np.asarray(outcome))) <= {env_lib.SUCCESS, env_lib.BOUNDARY, env_lib.MISSED_GATE,
                                                   env_lib.TIMEOUT}


# --- the lateral shaping term and forward_cos_min, by hand ------------------------------


def shaped(**kw):
    return static_params(shaping_lateral=2.0, shaping_gamma=0.9, dt=0.5, drone_speed_mult=2.0, **kw)


def test_lateral_shaping_is_gamma_phi_next_minus_phi():
    # phi = -2 * |gate (y, z) - drone (y, z)|; dt 0.5 s at 2x speed: 0.1 m a step laterally.
    p = shaped()
    s = hand_state(p, (3.0, 2.0, 1.5))  # 0.5 m to the gate's axis (gate 0 at y 2.5)
    _, _, r, _, info = step_once(s, [0.0, 1.0, 0.0], p)  # 0.1 m toward it: gap 0.4 m
    assert float(info["r_shaping"]) == pytest.approx(0.9 * -2.0 * 0.4 + 2.0 * 0.5, abs=1e-5)
    # shaping is kept apart from eq. 6's terms but is in the reward
    eq6 = sum(float(info[t]) for t in ("r_gate", "r_forward", "r_complete", "r_collision", "r_time"))
    assert float(r) == pytest.approx(eq6 + float(info["r_shaping"]), abs=1e-5)
    _, _, _, _, info = step_once(s, [0.0, -1.0, 0.0], p)  # away: gap 0.6 m
    assert float(info["r_shaping"]) == pytest.approx(0.9 * -2.0 * 0.6 + 2.0 * 0.5, abs=1e-5)
    # off by default (the paper's eq. 6)
    _, _, _, _, info = step_once(s, [0.0, 1.0, 0.0], static_params())
    assert float(info["r_shaping"]) == 0.0


def test_lateral_shaping_potential_is_zero_on_the_terminal_step():
    p = shaped()
    s = hand_state(p, (1.0, 2.0, 2.95), gate_yz=((2.5, 1.5),) * 3)  # up and out of the box
    _, _, _, done, info = step_once(s, [0.0, 0.0, 1.0], p)
    assert bool(done) and bool(info["crashed"])
    assert float(info["r_shaping"]) == pytest.approx(2.0 * np.hypot(0.5, 1.45), abs=1e-5)  # 0 - phi(s)
    # after the last gate the target is straight ahead: no lateral gap, no shaping
    s = hand_state(p, (8.0, 1.0, 2.0), gates_passed=3)
    _, _, _, _, info = step_once(s, [1.0, 1.0, 0.0], p)
    assert float(info["r_shaping"]) == 0.0


def test_lateral_shaping_at_a_gate_change_uses_the_next_gate():
    p = shaped()
    s = hand_state(p, (3.45, 2.5, 1.5), gate_yz=((2.5, 1.5), (3.0, 2.0), (2.5, 1.5)))
    _, s2, _, _, info = step_once(s, FWD, p)
    assert bool(info["gate_passed"])
    assert float(info["r_shaping"]) == pytest.approx(0.9 * -2.0 * np.hypot(0.5, 0.5), abs=1e-5)


@pytest.mark.parametrize("cos_min, earns", [(0.8, True), (0.85, False), (-0.5, True)])
def test_forward_term_needs_the_move_within_forward_cos_min_of_the_gate(cos_min, earns):
    # gate 0.5 m straight ahead; moving (0.15, 0.10, 0) m: cos = 0.15 / 0.1803 = 0.832
    p = static_params(forward_cos_min=cos_min)
    s = hand_state(p, (3.0, 2.5, 1.5))
    _, _, _, _, info = step_once(s, [1.0, 1.0, 0.0], p)
    assert float(info["r_forward"]) == (0.5 if earns else 0.0)
    # straight back (cos = -1) never earns, whatever the threshold
    _, _, _, _, info = step_once(s, [-1.0, 0.0, 0.0], p)
    assert float(info["r_forward"]) == 0.0


def test_a_move_at_right_angles_to_the_gate_earns_no_forward_term():
    # to the gate (0.5, 0.5, 0) m, the move (0.5, -0.5, 0) m onto its plane: cos
    # is exactly 0, not > forward_cos_min = 0, so no r_forward though the move
    # reaches the plane; turned a little towards the gate it earns it.
    p = static_params(v_max=(0.5, 0.5, 0.5))
    s = hand_state(p, (3.0, 2.0, 1.5))
    assert float(step_once(s, [1.0, -1.0, 0.0], p)[4]["r_forward"]) == 0.0
    assert float(step_once(s, [1.0, -0.5, 0.0], p)[4]["r_forward"]) == 0.5


# --- sensing: dropout, meas_age, the gate velocity, the filter's restarts ----------------


def test_dropout_holds_the_last_measurement_and_the_velocity_spans_the_gap():
    # Gate 0 bounces in +y at 2 x 0.03 m/s, far from the walls, sensed without
    # noise; dt 0.5 s: 0.03 m a step. A dropout probability of 0 or 0.99999
    # (switched per step; params are arguments) makes each step's fate certain.
    p = static_params(dt=0.5, gate_speed_mult=2.0, pattern_probs=(0.0, 1.0, 0.0, 0.0, 0.0))
    seen, lost = p.replace(meas_dropout=0.0), p.replace(meas_dropout=0.99999)
    s = hand_state(p, (1.0, 2.5, 1.5))
    g = s.gates.replace(pattern=jnp.full(3, gates_lib.BOUNCE, jnp.int32), unit=jnp.asarray([[1.0, 0.0]] * 3))
    s = s.replace(gates=g)
    obs, s, *_ = step_once(s, HOVER, seen, seed=1)
    np.testing.assert_allclose(s.meas, [2.53, 1.5], atol=1e-6)
    np.testing.assert_allclose(s.meas_vel, [0.06, 0.0], atol=1e-5)  # 0.03 m / 0.5 s
    assert float(s.meas_age) == 1.0
    held = np.asarray(obs[3:6])
    for t, age in [(2, 2.0), (3, 3.0)]:
        filt_before = s.filt
        obs, s, *_ = step_once(s, HOVER, lost, seed=t)
        np.testing.assert_allclose(s.meas, [2.53, 1.5], atol=1e-6)  # held while the gate moves on
        np.testing.assert_allclose(obs[3:6], held, atol=1e-7)
        assert float(s.meas_age) == age
        np.testing.assert_allclose(obs[8:10], [2.0, 0.0], atol=1e-4)  # the velocity held too, / 0.03 nominal
        # the filter predicted without the (dropped) measurement: what imm.step gives without one
        cfg = env_lib.filter_config(env_lib._as_jax(lost))
        tree_allclose(s.filt, imm.step(filt_before, jnp.asarray([9.0, 9.0]), cfg, False), atol=1e-6)
    np.testing.assert_allclose(s.gates.pos[0], [2.59, 1.5], atol=1e-6)
    obs, s, *_ = step_once(s, HOVER, seen, seed=4)
    # the next measurement, 3 steps (1.5 s) after the last one: 0.09 m / 1.5 s
    np.testing.assert_allclose(s.meas, [2.62, 1.5], atol=1e-6)
    np.testing.assert_allclose(s.meas_vel, [0.06, 0.0], atol=1e-5)
    assert float(s.meas_age) == 1.0
    np.testing.assert_allclose(obs[8:10], [2.0, 0.0], atol=1e-4)


def test_a_gate_change_restarts_the_filter_on_the_new_gate_even_in_a_dropout():
    p = static_params(meas_dropout=0.99999)
    s = hand_state(p, (3.3, 2.5, 1.5), gate_yz=((2.5, 1.5), (3.0, 2.0), (2.5, 1.5)))
    for t in range(1):  # a step of filtering first, so the filter is not at its prior
        _, s, *_ = step_once(s, FWD, p, seed=t)
    s = s.replace(meas_vel=jnp.asarray([0.02, -0.01]), meas_age=jnp.float32(4.0))
    obs, s2, _, _, info = step_once(s, FWD, p, seed=7)
    assert bool(info["gate_passed"])
    np.testing.assert_allclose(s2.meas, [3.0, 2.0])  # the new gate is seen at once
    assert float(s2.meas_age) == 1.0 and np.all(np.asarray(s2.meas_vel) == 0.0)
    init_std = np.asarray(p.imm_init_std, np.float64)
    for i in range(2):  # both models restarted from the new gate, at rest, with the wide prior
        np.testing.assert_allclose(s2.filt.means[i], [3.0, 2.0, 0, 0, 0, 0], atol=1e-7)
        np.testing.assert_allclose(s2.filt.covs[i], np.diag(np.repeat(init_std**2, 2)), rtol=1e-6)
    np.testing.assert_allclose(s2.filt.mode_probs, [0.5, 0.5])
    np.testing.assert_allclose(obs[3:6], [2 * 5.5 / 10 - 1, 2 * 3.0 / 5 - 1, 2 * 2.0 / 3 - 1], atol=1e-6)


# --- every observation slot, by hand, off the default course ------------------------------


def odd_course(**kw):
    """Two gates in a 12 x 6 x 4 m box, dt 0.5 s, 1.5x speed (0.1125 m a step in x,
    0.075 m laterally), a 0.6 m ring, gate speed 0.05 m/s."""
    return static_params(box_size=(12.0, 6.0, 4.0), spawn_high=(2.0, 6.0, 4.0), gate_x=(4.0, 8.0), end_x=11.0,
                         dt=0.5, drone_speed_mult=1.5, gate_radius=0.6, gate_speed=0.05, obs_mode="none", **kw)


def observe(s, p):
    pj = env_lib._as_jax(p)
    pred, _, k = crossing_prediction(s, pj)
    return np.asarray(env_lib.observation(s, pj, pred, k), np.float64)


def test_every_observation_slot_by_hand():
    p = odd_course().validate()
    s = hand_state(p, (3.0, 3.0, 2.0), gate_yz=((2.0, 3.0), (4.0, 1.0)), steps=10)
    s = s.replace(path_length=jnp.float32(1.2), meas_vel=jnp.asarray([0.02, -0.01], jnp.float32))
    # gate 0 at (4, 2, 3): 1 m ahead, 1 m to -y, 1 m up. Crossing time: x needs 1 / 0.1125 = 8.9
    # steps, y and z 1 / 0.075 = 13.3: 14 steps.
    expect = [
        2 * 3 / 12 - 1, 2 * 3 / 6 - 1, 2 * 2 / 4 - 1,   # drone position in [-1, 1]
        2 * 4 / 12 - 1, 2 * 2 / 6 - 1, 2 * 3 / 4 - 1,   # measured gate centre (x is the gate's plane)
        np.sqrt(3) / 12,                                # distance / box x
        (1.2 / 10 / 0.5) / np.sqrt(0.15**2 + 0.1**2 + 0.1**2),  # 0.24 m/s average speed / |v_max|
        0.02 / 0.05, -0.01 / 0.05,                      # gate velocity / nominal gate speed
        2 * 2 / 6 - 1, 2 * 3 / 4 - 1,                   # predicted centre ("none": where it was seen)
        2 * 1 / 12, 2 * -1 / 6, 2 * 1 / 4,              # crossing point - drone, over box / 2
        14 / 100,                                       # crossing time / max_horizon
        0 / 2, 10 / 200,                                # gates passed / gates, steps / max_steps
        (np.sqrt(2) - 0.6 - 1.0 * 0.10 / 0.15) / 6,     # shortfall: gap - radius - reach, / box y
        1.0 / (14 * 0.1125),                            # pace: x distance / (14 steps of full x)
    ]
    np.testing.assert_allclose(observe(s, p), expect, atol=1e-6)
    # after the last gate: the target is straight ahead on x = end_x, no gate velocity,
    # the crossing time is x's alone (8 m / 0.1125 = 71.1 -> 72 steps)
    s = s.replace(gates_passed=jnp.int32(2))
    obs = observe(s, p)
    np.testing.assert_allclose(obs[3:10], [2 * 11 / 12 - 1, 0.0, 0.0, 8 / 12, expect[7], 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[10:], [0.0, 0.0, 2 * 8 / 12, 0.0, 0.0, 0.72, 1.0, 0.05, 0.0,
                                          8 / (72 * 0.1125)], atol=1e-6)


def test_an_observation_part_that_misses_its_slot_is_refused_by_name():
    from dronegates_jax.env.observation import _by_slot

    with pytest.raises(ValueError, match=r"part of size 3 at 0 does not fill slot slice\(0, 2, None\)"):
        _by_slot([(slice(0, 2), np.zeros(3, np.float32))])
    with pytest.raises(ValueError, match=r"parts fill 2 of 20 slots"):
        _by_slot([(slice(0, 2), np.zeros(2, np.float32))])


def test_pace_is_clipped_to_full_speed_and_to_zero_past_the_plane():
    p = odd_course()
    # on the axis 0.05 m before the plane: one step, pace 0.05 / 0.1125
    s = hand_state(p, (3.95, 3.0, 2.0), gate_yz=((3.0, 2.0), (3.0, 2.0)))
    assert observe(s, p)[19] == pytest.approx(0.05 / 0.1125, abs=1e-6)
    # a gate capped at max_horizon 2 steps away in x needs full speed and more: clipped to 1
    q = p.replace(max_horizon=2.0)
    s = hand_state(q, (3.0, 3.0, 2.0), gate_yz=((3.0, 2.0), (3.0, 2.0)))
    assert observe(s, q)[15] == 1.0 and observe(s, q)[19] == 1.0
    # past the active gate's plane (a hand-made state): no x distance left, pace 0
    s = hand_state(p, (4.2, 3.0, 2.0), gate_yz=((3.0, 2.0), (3.0, 2.0)))
    assert observe(s, p)[19] == 0.0


# --- what step reports, by hand ------------------------------------------------------------


def test_actions_are_clipped_and_the_path_length_adds_up():
    p = static_params(dt=0.5)
    s = hand_state(p, (1.0, 2.5, 1.5))
    _, s1, *_ = step_once(s, [5.0, -3.0, 0.5], p)  # clipped to (1, -1, 0.5): 0.5 s at (0.15, -0.1, 0.05) m/s
    np.testing.assert_allclose(s1.pos, [1.075, 2.45, 1.525], atol=1e-6)
    _, s2, *_ = step_once(s1, [0.0, 0.0, -1.0], p)
    assert float(s2.path_length) == pytest.approx(0.5 * np.sqrt(0.15**2 + 0.1**2 + 0.05**2) + 0.05, abs=1e-6)
    assert int(s2.steps) == 2


def test_a_miss_that_also_leaves_the_box_is_a_missed_gate():
    p = static_params()
    s = hand_state(p, (3.45, 4.95, 1.5))  # crosses the plane 2.5 m off the centre, ends at y 5.05
    _, _, r, done, info = step_once(s, [1.0, 1.0, 0.0], p)
    assert bool(done) and bool(info["crashed"]) and bool(info["terminated"]) and not bool(info["truncated"])
    assert int(info["outcome"]) == env_lib.MISSED_GATE
    assert float(r) == pytest.approx(-100.0 - 0.65, abs=1e-5)  # one collision, no forward term (moving away)


def test_prediction_error_of_a_stale_measurement_by_hand():
    # obs_mode none predicts the gate stays where it was seen; the gate bounces at
    # 0.03 m/s in +y. The drone hovers 0.7 m before the plane: the crossing time
    # is x's, 0.7 / 0.15 = 4.7 -> 5 steps, when the gate is 0.15 m further on.
    p = static_params(obs_mode="none", pattern_probs=(0.0, 1.0, 0.0, 0.0, 0.0))
    s = hand_state(p, (2.8, 2.5, 1.5))
    g = s.gates.replace(pattern=jnp.full(3, gates_lib.BOUNCE, jnp.int32), unit=jnp.asarray([[1.0, 0.0]] * 3))
    _, s1, _, _, info = step_once(s.replace(gates=g), HOVER, p)  # the gate moves to 2.53, is measured there
    assert float(info["horizon"]) == 5.0
    assert float(info["pred_error"]) == pytest.approx(0.03 * 5, abs=1e-5)
    truth = np.array([2.53 + 0.15, 1.5])
    assert float(info["pred_error_rel"]) == pytest.approx(0.15 / np.linalg.norm(truth), abs=1e-5)


# --- cases the mutation run found unchecked (tools/mutation.sh) ------------------------


def test_paper_horizon_predictions_come_from_the_filter_of_the_mode():
    # horizon_mode "paper": imm and cv predict with their own filter at
    # Algorithm 2's horizon (folded into the gate bounds), none holds the measurement
    preds = {}
    for mode in ("imm", "cv", "none"):
        p = dg.EnvParams(obs_mode=mode, horizon_mode="paper", gate_speed_mult=3.0)
        _, s = jit_reset(jax.random.PRNGKey(3), p)
        for t in range(6):
            _, s, *_ = jit_step(jax.random.PRNGKey(t), s, jnp.array([0.8, 0.2, -0.1]), p)
        jp = env_lib._as_jax(p)
        pred, _, k = crossing_prediction(s, jp)
        assert float(k) == float(env_lib.paper_horizon(s, jp)) > 0
        # the expected centre from the references (tests/oracles.py): the NumPy IMM
        # look-ahead, folded by bouncing wall by wall (not gates.fold / imm.predict)
        lo, hi = oracles.gate_bounds(p)
        h = jax.device_get(s)
        expect = (oracles.fold2(oracles.IMMPath(h.filt.means, h.filt.mode_probs, p)(int(k)), lo, hi)
                  if mode != "none" else s.meas)
        np.testing.assert_allclose(np.asarray(pred), np.asarray(expect), atol=1e-5)  # float32 against float64
        preds[mode] = np.asarray(pred)
    assert not np.allclose(preds["cv"], preds["none"], atol=1e-4)


def test_intercept_at_rest_is_the_search_over_a_constant_path():
    # The none mode's closed form against intercept's row-by-row search on the
    # same centre repeated K times: random drones, centres, speeds, gates
    # passed (the end's x-only case) and horizon caps, fractional, past the
    # grid and below the need included; ties at integer needs by construction.
    rng = np.random.default_rng(3)
    p0 = static_params()
    search = jax.jit(lambda path, s, p: env_lib.intercept(path, s, p))
    rest = jax.jit(lambda c, s, p: env_lib.intercept_at_rest(c, s, p))
    ks, caps = [], []
    for i in range(40):
        cap = [100.0, 5.5, 0.0, 300.0, float(rng.uniform(1, 40))][i % 5]
        p = env_lib._as_jax(p0.replace(max_horizon=cap, drone_speed_mult=float(rng.uniform(0.3, 3.0))))
        pos = rng.uniform([0.0, 0.0, 0.0], [3.4, 5.0, 3.0])
        if i % 7 == 0:  # an x distance of a whole number of steps: need is an integer
            pos[0] = 3.5 - 0.15 * float(p.drone_speed_mult) * int(rng.integers(1, 20))
        s = hand_state(p0, pos, gates_passed=int(rng.integers(0, 4)))
        centre = jnp.asarray(rng.uniform([0.0, 0.0], [5.0, 3.0]), jnp.float32)
        path = jnp.broadcast_to(centre, (env_lib.HORIZON_GRID, 2))
        k = float(rest(centre, s, p))
        assert k == float(search(path, s, p)), (i, cap, pos)
        ks.append(k)
        caps.append(cap)
    assert len(set(ks)) > 10 and any(k == 5.0 for k, c in zip(ks, caps) if c == 5.5)  # the cases vary


def test_intercept_at_rest_past_the_grid_stops_at_its_last_row():
    # A cap past the grid (unvalidated params, as a traced override can give)
    # and a gate out of reach: 4.5 m of lateral gap at 0.1 * 0.1 m a step is
    # ~450 steps, so the least-missed crossing time is the grid's last row.
    p = static_params(max_horizon=300.0, drone_speed_mult=0.1)
    s = hand_state(p, (1.0, 0.0, 1.5), gate_yz=((5.0, 1.5),) * 3)
    k = jax.jit(env_lib.intercept_at_rest)(jnp.asarray([5.0, 1.5], jnp.float32), s, env_lib._as_jax(p))
    assert float(k) == 127.0 == env_lib.HORIZON_GRID - 1


def test_after_the_last_gate_only_the_distance_to_the_end_line_counts():
    # every gate passed, 0.075 m before end_x = 9.5 at 0.15 m a step: half a
    # step; the centre given, 2 m to the side, plays no part
    p = static_params()
    s = hand_state(p, (9.425, 0.5, 0.5), gates_passed=3)
    excess = jax.jit(env_lib.reach_excess)(jnp.float32([0.0, 2.0]), jnp.float32([[4.0, 2.5]] * 2), s, env_lib._as_jax(p))
    np.testing.assert_allclose(np.asarray(excess), [0.5, -1.5], atol=1e-5)


def test_intercept_of_an_approaching_path_by_hand():
    # The predicted centre comes 0.05 m a step closer in y from 1 m to the side:
    # lateral need 10 - 0.5 k steps, x needs 0.5 / 0.15 = 3.3: the earliest k
    # with 10 - 0.5 k <= k is 6.67 -> 7 (each k judged on its own row of the path).
    p = static_params()
    s = hand_state(p, (3.0, 1.5, 1.5))
    ks = np.arange(env_lib.HORIZON_GRID, dtype=np.float32)
    path = np.stack([2.5 - 0.05 * ks, np.full_like(ks, 1.5)], axis=-1)
    assert float(env_lib.intercept(jnp.asarray(path), s, env_lib._as_jax(p))) == 7.0


def test_the_forward_term_is_judged_against_the_true_gate_not_the_measurement():
    # every measurement lost: the held one says the gate is far to the side;
    # flying straight at the true centre earns the forward term all the same
    p = static_params(meas_dropout=0.99999)
    s = hand_state(p, (3.0, 2.5, 1.5)).replace(meas=jnp.asarray([0.6, 0.4]))
    _, _, _, _, info = step_once(s, FWD, p)
    assert float(info["r_forward"]) == 0.5
    # and a sideways move at the held measurement (cos 0.94 with the way to it,
    # 0 with the way to the true gate, and no closer to it) earns nothing
    _, _, _, _, info = step_once(s, [0.0, -1.0, -1.0], p)
    assert float(info["r_forward"]) == 0.0


def test_the_plane_clause_of_the_forward_term_by_hand():
    # The drone 1 ms short of the plane, the gate centre 0.04 m to its side: a move
    # of 0.1 m sideways points at the centre (aligned) but ends 0.06 m past it,
    # farther than it started; it counts only if it reaches the gate's plane.
    p = static_params()
    x0 = 3.5 - 2.0 ** -10
    s = hand_state(p, (x0, 2.46, 1.5))
    a_x = 2.0 ** -10 / 0.15
    _, s1, _, _, info = step_once(s, [a_x, 1.0, 0.0], p)
    assert float(s1.pos[0]) == 3.5  # exactly on the plane (in float32 too): counts
    assert float(info["r_forward"]) == 0.5
    _, s1, _, _, info = step_once(s, [a_x * 1.5, 1.0, 0.0], p)  # beyond it: counts
    assert float(s1.pos[0]) > 3.5 and float(info["r_forward"]) == 0.5
    _, s1, _, _, info = step_once(s, [a_x / 2, 1.0, 0.0], p)  # short of it: no progress
    assert float(s1.pos[0]) < 3.5 and float(info["r_forward"]) == 0.0


def test_on_the_last_gate_the_prediction_is_of_the_last_gate():
    # each gate at its own (y, z); on the last one (2 passed) the oracle's
    # crossing point is that gate's, not the one before
    p = static_params(obs_mode="oracle")
    s = hand_state(p, (6.0, 2.5, 1.5), gate_yz=((1.0, 1.0), (2.0, 2.0), (3.0, 1.2)), gates_passed=2)
    pred, truth, _ = crossing(s, p)
    np.testing.assert_allclose(truth, [3.0, 1.2], atol=1e-6)
    np.testing.assert_allclose(pred, [3.0, 1.2], atol=1e-6)


def test_step_keeps_the_state_dtypes():
    # a leaf whose dtype changed would break every lax.scan carrying the state
    for mode in ("imm", "oracle"):
        p = dg.EnvParams(obs_mode=mode)
        obs, s = jit_reset(jax.random.PRNGKey(1), p)
        obs2, s2, r, done, _ = step_once(s, FWD, p)
        assert jax.tree.map(lambda a: a.dtype, s2) == jax.tree.map(lambda a: a.dtype, s)
        assert obs2.dtype == obs.dtype == jnp.float32 and r.dtype == jnp.float32 and done.dtype == jnp.bool_
