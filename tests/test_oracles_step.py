"""The whole env step against the slow references of tests/oracles.py, kernel
by kernel, through the public dg.reset / dg.step (whatever their internals):
gate motion, the swept passage, outcomes and termination, the reward terms
(eq. 6 by hand, the timeout penalty and the lateral shaping), the crossing
time k (a loop over k, axis by axis), the predicted path (filterpy's IMM
predicting without measurements, and a NumPy IMM loop checked against it),
and every observation slot from its definition.

Where float32 may pick another k than the float64 reference (an excess
within 2e-4 steps of 0, or of the least), any of those k is accepted, and the
rest of the observation is checked at the k the step chose."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter
from hypothesis import Phase, example, given, settings
from hypothesis import strategies as st

import dronegates_jax as dg

import oracles as orc
from conftest import hand_state, jit_reset, jit_step

G = 3
# DRONEGATES_TESTS_NO_SHRINK=1 (mutation runs): report a failing example as found, without shrinking it
PHASES = (tuple(p for p in Phase if p is not Phase.shrink) if os.environ.get("DRONEGATES_TESTS_NO_SHRINK")
          else tuple(Phase))


# --- the references of one state's observation ------------------------------------------------


def expected_view(h, p, k_jax=None, tol=2e-4):
    """(k, ks, pred, truth) the reference gives for host state h: the crossing
    time, every k float32 may pick, the predicted and the true centre at k_jax
    (or at k)."""
    gp = int(h.gates_passed)
    pos = orc.f64(h.pos)
    lo, hi = orc.gate_bounds(p)
    truth_at = Roller(orc.gate_dict(h.gates, min(gp, G - 1)), p)
    mode = p.obs_mode
    if mode in ("imm", "cv"):
        path = orc.IMMPath(h.filt.means, h.filt.mode_probs, p)
        centre_at = lambda k: orc.fold2(path(k), lo, hi)  # noqa: E731
    elif mode == "none":
        centre_at = lambda k: orc.f64(h.meas)  # noqa: E731
    else:
        centre_at = truth_at
    if p.horizon_mode == "paper":
        k = orc.paper_horizon(pos, h.meas, gp, int(h.steps), float(h.path_length), p)
        ks = {k}
    else:
        k, ks = orc.crossing_time(centre_at, pos, gp, p, tol)
    kk = k if k_jax is None else k_jax
    pred, truth = centre_at(kk), truth_at(kk)
    if gp >= G:
        pred = truth = pos[1:]
    return k, ks, pred, truth


class Roller:
    """A gate's true centre k steps on, stepped by the reference law once per k."""

    def __init__(self, gate, params):
        self.gate, self.params, self.centres = gate, params, [gate["pos"]]

    def __call__(self, k):
        while len(self.centres) <= int(k):
            self.gate = orc.gate_step(self.gate, self.params)
            self.centres.append(self.gate["pos"])
        return self.centres[int(k)]


def check_observation(obs, h, p, k_jax, atol=5e-5, tol=2e-4):
    k, ks, pred, truth = expected_view(h, p, k_jax, tol)
    assert k_jax in ks, (k_jax, k, sorted(ks))
    want = orc.observation(h.pos, h.meas, h.meas_vel, int(h.gates_passed), int(h.steps),
                           float(h.path_length), pred, k_jax, p)
    np.testing.assert_allclose(np.asarray(obs, np.float64), want, atol=atol)
    return pred, truth


# --- rollouts: every kernel of every step ---------------------------------------------------------


def steer(h, p, rng, wild):
    """Towards the measured gate with some noise (passes gates and misses some); wild: anything."""
    if wild:
        return rng.uniform(-1.3, 1.3, 3)
    step = orc.per_step(p)
    gap = orc.f64(h.meas) - orc.f64(h.pos[1:])
    lateral = np.clip(gap / step[1:], -1, 1)
    x_need = max(orc.target_x(h.pos, int(h.gates_passed), p) - float(h.pos[0]), 0.0) / step[0]
    y_need = np.max(np.abs(gap) / step[1:])
    ax = 1.0 if int(h.gates_passed) >= G or y_need <= x_need else x_need / max(y_need, 1e-9)
    return np.r_[ax * rng.uniform(0.8, 1.05), lateral + rng.normal(0, 0.2, 2)]


def rollout_against_references(p, seed, steps):
    rng = np.random.default_rng(seed)
    obs, s = jit_reset(jax.random.PRNGKey(seed), p)
    h = jax.device_get(s)
    check_observation(obs, h, p, float(round(float(np.asarray(obs)[15]) * float(p.max_horizon))))
    record, wild = orc.PathRecord(), rng.random() < 0.2
    seen = {"outcomes": set(), "passed": 0, "frozen": 0}
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed + 100), steps))
    for t in range(steps):
        a = steer(h, p, rng, wild)
        obs, s1, r, done, info = jit_step(keys[t], s, a.astype(np.float32), p)
        h1, info = jax.device_get((s1, info))
        if h.done:  # frozen: the same state, no reward
            jax.tree.map(lambda x, y: np.testing.assert_array_equal(x, y), h1, h)
            assert float(r) == 0.0 and all(float(info[n]) == 0.0 for n in info if n.startswith("r_"))
            seen["frozen"] += 1
            obs, s = jit_reset(keys[t][::-1].copy(), p)
            h = jax.device_get(s)
            record, wild = orc.PathRecord(), rng.random() < 0.2
            continue
        # gate motion: every gate one step by its pattern's law
        g1 = np.array([orc.gate_step(orc.gate_dict(h.gates, i), p)["pos"] for i in range(G)])
        np.testing.assert_allclose(h1.gates.pos, g1, atol=2e-5)
        out = orc.step_outcome(h.pos, int(h.gates_passed), int(h.steps), orc.f64(h.gates.pos),
                               orc.f64(h1.gates.pos), a, p, record)
        np.testing.assert_allclose(h1.pos, out["pos"], atol=1e-5)
        assert int(h1.gates_passed) == out["gates_passed"] and bool(info["gate_passed"]) == out["passed"]
        assert int(h1.outcome) == int(info["outcome"]) == out["outcome"], (t, out)
        for name in ("success", "crashed", "truncated"):
            assert bool(info[name]) == out[name], name
        assert bool(done) == bool(h1.done) == out["done"] and bool(info["terminated"]) == out["terminated"]
        assert int(h1.steps) == int(h.steps) + 1
        peak, rms = record.stats(float(p.dt))  # the trajectory analysis
        assert abs(float(info["peak_accel"]) - peak) <= 1e-4 and abs(float(info["rms_jerk"]) - rms) <= 1e-4
        for name, v in out["terms"].items():
            assert abs(float(info[name]) - v) <= 1e-5, (name, float(info[name]), v)
        assert abs(float(r) - out["reward"]) <= 1e-4
        # the observation of the new state, and the prediction's error
        pred, truth = check_observation(obs, h1, p, float(info["horizon"]))
        assert abs(float(info["pred_error"]) - np.linalg.norm(pred - truth)) <= 2e-4
        seen["outcomes"].add(out["outcome"])
        seen["passed"] += out["passed"]
        s, h = s1, h1
    return seen


# Every EnvParams of one static shape per obs mode: conftest's jit_step compiles each once.
ROLLOUTS = {
    "imm": dg.EnvParams(gate_speed_mult=4.0, meas_dropout=0.3, drone_speed_mult=2.5, max_steps=30.0,
                        penalty_timeout=-7.0, shaping_lateral=0.3, forward_cos_min=0.2),
    "cv": dg.EnvParams(obs_mode="cv", gate_speed_mult=2.0, drone_speed_mult=2.0, box_size=(10.0, 5.3, 3.7),
                       spawn_high=(2.0, 5.3, 3.7), gate_radius=0.45),
    "none": dg.EnvParams(obs_mode="none", gate_speed_mult=3.0, drone_speed_mult=3.0, dt=0.5, max_horizon=17.5,
                         check_feasibility=1.0, max_accel=0.4),
    "oracle": dg.EnvParams(obs_mode="oracle", gate_speed_mult=6.0, drone_speed_mult=2.0, meas_noise_std=0.05),
    "paper": dg.EnvParams(horizon_mode="paper", gate_speed_mult=2.0, drone_speed_mult=2.0),
}


# seeds whose episodes end in each outcome at least once over the configurations
SEEDS = {"imm": (1, orc.TIMEOUT), "cv": (0, orc.SUCCESS), "none": (2, orc.INFEASIBLE), "oracle": (2, orc.BOUNDARY),
         "paper": (0, orc.SUCCESS)}


# cv and paper under -m slow (the default suite's time): their kernels differ from imm's only
# in the filter's models and the horizon rule, which other default checks reach
@pytest.mark.parametrize("name", ["imm", "none", "oracle", pytest.param("cv", marks=pytest.mark.slow),
                                  pytest.param("paper", marks=pytest.mark.slow)])
def test_every_step_of_a_rollout_matches_the_references(name):
    seed, outcome = SEEDS[name]
    seen = rollout_against_references(ROLLOUTS[name], seed=seed, steps=45)
    assert seen["passed"] >= 1 and seen["frozen"] >= 1 and outcome in seen["outcomes"], seen  # exercised


@settings(max_examples=40, deadline=None, derandomize=True, phases=PHASES)
@given(dx=st.one_of(st.sampled_from([0.0, 1e-3, 0.15]), st.floats(0.0, 0.5)), y=st.floats(0.0, 5.0),
       z=st.floats(0.0, 3.0), gy=st.floats(0.5, 4.5), gz=st.floats(0.5, 2.5),
       unit=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)), action=st.tuples(*[st.floats(-1.5, 1.5)] * 3),
       gp=st.sampled_from([0, 1, 2, 3]), mult=st.sampled_from([1.0, 3.0, 10.0]), steps=st.sampled_from([0, 5, 29]))
@example(dx=0.1, y=2.5, z=1.5, gy=2.5, gz=1.5, unit=(0.0, 0.0), action=(1.0, 0.0, 0.0), gp=0, mult=1.0, steps=0)
@example(dx=0.1, y=3.0, z=1.5, gy=2.5, gz=1.5, unit=(0.0, 0.0), action=(1.0, 0.0, 0.0), gp=0, mult=1.0, steps=0)
@example(dx=0.1, y=3.1, z=1.5, gy=2.5, gz=1.5, unit=(0.0, 0.0), action=(1.0, 1.0, 0.0), gp=2, mult=1.0, steps=29)
@example(dx=2.0**-10, y=2.46, z=1.5, gy=2.5, gz=1.5, unit=(0.0, 0.0), action=(2.0**-10 / 0.15, 1.0, 0.0), gp=0,
         mult=1.0, steps=0)  # lands exactly on the plane, past the centre: the plane clause of M
def test_one_step_near_a_gate_plane(dx, y, z, gy, gz, unit, action, gp, mult, steps):
    # The drone dx before the active gate's plane (or before end_x after the
    # last gate), the gate bouncing across its path: passage, hit, box exit,
    # success, timeout, and every reward term against the references
    p = dg.EnvParams(pattern_probs=(0.0, 1.0, 0.0, 0.0, 0.0), gate_speed_mult=mult, max_steps=30.0,
                     penalty_timeout=-5.0, shaping_lateral=0.2, forward_cos_min=0.1)
    plane = orc.target_x((0, 0, 0), gp, p)
    s = hand_state(p, (plane - dx, y, z), gate_yz=((gy, gz),) * G, gates_passed=gp, steps=steps)
    g = s.gates.replace(pattern=jnp.full(G, 1, jnp.int32), unit=jnp.asarray([unit] * G, jnp.float32))
    s = s.replace(gates=g)
    h = jax.device_get(s)
    a = np.asarray(action, np.float32)
    obs, s1, r, done, info = jit_step(jax.random.PRNGKey(1), s, a, p)
    h1, info = jax.device_get((s1, info))
    g1 = np.array([orc.gate_step(orc.gate_dict(h.gates, i), p)["pos"] for i in range(G)])
    np.testing.assert_allclose(h1.gates.pos, g1, atol=2e-6)
    out = orc.step_outcome(h.pos, gp, steps, orc.f64(h.gates.pos), g1, a, p, orc.PathRecord())
    assert int(info["outcome"]) == out["outcome"] and bool(info["gate_passed"]) == out["passed"], out
    assert int(h1.gates_passed) == out["gates_passed"] and bool(done) == out["done"]
    for name, v in out["terms"].items():
        assert abs(float(info[name]) - v) <= 1e-5, (name, float(info[name]), v)
    assert abs(float(r) - out["reward"]) <= 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ROLLOUTS))
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_long_rollouts_match_the_references(name, seed):
    rollout_against_references(ROLLOUTS[name], seed=seed, steps=400)


# --- the crossing time at the search's edges -----------------------------------------------------


coord_y = st.one_of(st.sampled_from([0.5, 4.5, 2.5]), st.floats(0.5, 4.5))
coord_z = st.one_of(st.sampled_from([0.5, 2.5, 1.5]), st.floats(0.5, 2.5))


@settings(max_examples=40, deadline=None, derandomize=True, phases=PHASES)
@given(x=st.one_of(st.sampled_from([0.0, 3.4, 3.5]), st.floats(0.0, 3.5)), dy=st.floats(-5.0, 5.0),
       dz=st.floats(-3.0, 3.0), cy=coord_y, cz=coord_z, vel=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
       acc=st.tuples(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)), ca=st.floats(0.0, 1.0),
       mult=st.one_of(st.sampled_from([0.25, 1.0, 3.0]), st.floats(0.2, 4.0)),
       cap=st.one_of(st.sampled_from([0.5, 1.0, 5.0, 100.0, 127.0]), st.floats(0.1, 127.0)),
       gp=st.sampled_from([0, 0, 0, 1, 2, 3]), same=st.booleans())
@example(x=3.4, dy=0.0, dz=0.0, cy=2.5, cz=1.5, vel=(0.0, 0.0), acc=(0.0, 0.0), ca=0.0, mult=1.0, cap=100.0, gp=0,
         same=True)   # on the axis: the window's first row
@example(x=0.0, dy=0.0, dz=0.0, cy=4.5, cz=0.5, vel=(0.0, 0.0), acc=(0.0, 0.0), ca=0.0, mult=1.0, cap=100.0, gp=0,
         same=False)  # the gate at the far corner: the window's last rows
@example(x=0.0, dy=0.0, dz=0.0, cy=4.5, cz=2.5, vel=(0.2, 0.0), acc=(0.0, 0.0), ca=0.5, mult=0.2, cap=127.0, gp=0,
         same=False)  # a slow drone: a window wider than one chunk
@example(x=3.0, dy=0.0, dz=0.0, cy=4.5, cz=1.5, vel=(-0.3, 0.0), acc=(0.0, 0.0), ca=0.0, mult=1.0, cap=5.0, gp=0,
         same=False)  # unreachable within the cap: the least-missed k
def test_crossing_time_and_observation_of_any_prediction(x, dy, dz, cy, cz, vel, acc, ca, mult, cap, gp, same):
    # A filter whose models agree on a centre (at the walls included), a velocity
    # and an acceleration; dropout holds it to prediction, hovering keeps the
    # drone: the step's crossing time and observation against the loop over k
    p = dg.EnvParams(meas_dropout=0.99999, drone_speed_mult=mult, max_horizon=cap,
                     pattern_probs=(1.0, 0.0, 0.0, 0.0, 0.0))
    y0 = cy if same else float(np.clip(cy + dy, 0.0, 5.0))
    z0 = cz if same else float(np.clip(cz + dz, 0.0, 3.0))
    xs = [x, 4.5, 6.5, 8.0][gp]
    s = hand_state(p, (xs, y0, z0), gates_passed=gp)
    means = np.zeros((2, 6), np.float32)
    means[:, :2] = [cy, cz]
    means[:, 2:4] = vel
    means[1, 4:6] = acc
    filt = s.filt.replace(means=jnp.asarray(means), mode_probs=jnp.asarray([1.0 - ca, ca], jnp.float32))
    s = s.replace(filt=filt, meas=jnp.asarray([cy, cz], jnp.float32))
    obs, s1, _, _, info = jit_step(jax.random.PRNGKey(0), s, jnp.zeros(3, jnp.float32), p)
    h1 = jax.device_get(s1)
    if bool(h1.done):
        return  # hovering on a wall point is inside; nothing to predict after an end
    check_observation(obs, h1, p, float(info["horizon"]))


EIGHTHS = st.integers(0, 40).map(lambda n: n / 8)


@settings(max_examples=30, deadline=None, derandomize=True, phases=PHASES)
@given(x=st.integers(0, 28).map(lambda n: n / 8), y=EIGHTHS, z=st.integers(0, 24).map(lambda n: n / 8),
       cy=st.integers(4, 36).map(lambda n: n / 8), cz=st.integers(4, 20).map(lambda n: n / 8),
       cap=st.sampled_from([3.0, 10.0, 24.0, 100.0]), gp=st.sampled_from([0, 0, 1, 3]))
@example(x=3.0, y=2.5, z=1.5, cy=2.5, cz=1.5, cap=100.0, gp=0)   # x alone: 4 steps exactly
@example(x=3.0, y=0.5, z=1.5, cy=2.5, cz=1.5, cap=100.0, gp=0)   # y alone: 16 steps exactly
@example(x=0.0, y=0.5, z=1.5, cy=2.5, cz=1.5, cap=24.0, gp=0)    # x's 28 steps past the cap of 24
def test_crossing_time_exactly_at_a_whole_number_of_steps(x, y, z, cy, cz, cap, gp):
    # Speeds and distances in eighths of a metre: every excess is a whole
    # number of steps in float32 too, so a k that just reaches counts (no
    # tolerance here). A filter of one model in force (identity transition,
    # mode probabilities 1, 0) holding a centre at rest: its path is that centre
    # exactly; the step's k and the intercept over that path against the loop.
    from dronegates_jax.env import core as env_lib

    p = dg.EnvParams(v_max=(0.125, 0.125, 0.125), meas_dropout=0.99999, max_horizon=cap,
                     imm_transition=((1.0, 0.0), (0.0, 1.0)), pattern_probs=(1.0, 0.0, 0.0, 0.0, 0.0))
    xs = [x, 4.0 + x / 2, 6.0 + x / 4, 8.0][gp]
    s = hand_state(p, (xs, y, z), gates_passed=gp)
    means = np.zeros((2, 6), np.float32)
    means[:, :2] = [cy, cz]
    s = s.replace(filt=s.filt.replace(means=jnp.asarray(means), mode_probs=jnp.asarray([1.0, 0.0], jnp.float32)),
                  meas=jnp.asarray([cy, cz], jnp.float32))
    obs, s1, _, _, info = jit_step(jax.random.PRNGKey(0), s, jnp.zeros(3, jnp.float32), p)
    h1 = jax.device_get(s1)
    np.testing.assert_array_equal(h1.filt.means[0, :2], [cy, cz])  # predicted only, at rest
    k, _ = orc.crossing_time(lambda j: (cy, cz), h1.pos, gp, p, tol=0.0)
    assert float(info["horizon"]) == k
    check_observation(obs, h1, p, k, tol=0.0)
    path = jnp.broadcast_to(jnp.asarray([cy, cz], jnp.float32), (orc.K_GRID, 2))
    assert float(jax.jit(env_lib.intercept)(path, s1, p)) == k


def test_intercept_over_a_given_path_is_the_loop_over_k():
    # env.intercept on arbitrary paths (jumps, bounces, rows past the cap)
    from dronegates_jax.env import core as env_lib

    rng = np.random.default_rng(5)
    search = jax.jit(lambda path, s, p: env_lib.intercept(path, s, p))
    for i in range(30):
        p = dg.EnvParams(max_horizon=float(rng.choice([3.0, 40.0, 100.0, 127.0, rng.uniform(0, 127)])),
                         drone_speed_mult=float(rng.uniform(0.3, 3.0)))
        pos = rng.uniform([0, 0, 0], [3.5, 5, 3])
        gp = int(rng.choice([0, 0, 1, 3]))
        pos[0] = [pos[0], 4.0 + pos[0], 6.0 + pos[0], 8.0][gp]
        s = hand_state(p, pos, gates_passed=gp)
        walk = np.cumsum(rng.normal(0, 0.15, (orc.K_GRID, 2)), axis=0) + rng.uniform([0.5, 0.5], [4.5, 2.5])
        path = np.where(rng.random((orc.K_GRID, 1)) < 0.1, rng.uniform(0, 5, (orc.K_GRID, 2)), walk).astype(np.float32)
        hp = jax.device_get(s)
        k, ks = orc.crossing_time(lambda j: orc.f64(path[j]), orc.f64(hp.pos), gp, p)
        got = float(search(jnp.asarray(path), s, p))
        assert got in ks, (i, got, k)


# --- the predicted path against filterpy --------------------------------------------------------


def filterpy_path(means, mode_probs, params, num_steps):
    """filterpy's IMMEstimator predicting without measurements, (num_steps, 2):
    row k its combined estimate after k predict cycles (the mode probabilities
    becoming the predicted ones, as after a missing measurement)."""
    kinds, rates, T = orc.filter_models(params)
    filters = []
    for i, kind in enumerate(kinds):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.F = orc.model_f(kind, float(rates[i]), float(params.dt))
        kf.Q = np.zeros((6, 6))
        kf.x, kf.P = orc.f64(means[i]).copy(), np.eye(6)  # the mean path does not depend on P
        filters.append(kf)
    ref = IMMEstimator(filters, orc.f64(mode_probs).copy(), T)
    out = []
    for _ in range(num_steps):
        ref._compute_state_estimate()
        out.append(ref.x[:2].copy())
        ref.predict()
        ref.mu = ref.cbar.copy()
        ref._compute_mixing_probabilities()
    return np.array(out)


def test_predicted_path_is_filterpy_predicting_without_measurements():
    # A filter the env has run on a manoeuvring gate; then the step's crossing
    # time and predicted centre against filterpy's path, folded into the gate
    # bounds by the wall-by-wall reference, searched by the loop over k. The
    # NumPy IMM loop the rollouts use (oracles.imm_path) is checked against it too.
    p = dg.EnvParams(gate_speed_mult=3.0, pattern_probs=(0.0, 0.0, 0.0, 0.0, 1.0), meas_dropout=0.2)
    _, s = jit_reset(jax.random.PRNGKey(4), p)
    lo, hi = orc.gate_bounds(p)
    checked = 0
    for t in range(30):
        obs, s, _, _, info = jit_step(jax.random.PRNGKey(t), s, jnp.asarray([0.02, 0.0, 0.0]), p)
        if t % 6 != 5:
            continue
        h = jax.device_get(s)
        ref = filterpy_path(h.filt.means, h.filt.mode_probs, p, orc.K_GRID)
        np.testing.assert_allclose(orc.imm_path(h.filt.means, h.filt.mode_probs, p, orc.K_GRID), ref, rtol=1e-6, atol=1e-6)  # filterpy renormalises mu
        k, ks = orc.crossing_time(lambda j: orc.fold2(ref[j], lo, hi), h.pos, int(h.gates_passed), p)
        k_jax = float(info["horizon"])
        assert k_jax in ks, (k_jax, k, ks)
        pred = orc.fold2(ref[int(k_jax)], lo, hi)
        box = orc.f64(p.box_size)
        np.testing.assert_allclose(np.asarray(obs[10:12]), 2 * pred / box[1:] - 1, atol=2e-5)
        checked += 1
    assert checked == 5 and float(np.asarray(h.filt.mode_probs)[1]) > 0.05  # the CA model took part
