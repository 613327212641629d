"""Smoothness and feasibility of flown paths, by hand, and online == offline."""

import jax
import jax.numpy as jnp
import numpy as np

import dronegates_jax as dg
from dronegates_jax.env import trajectory

from conftest import jit_reset, jit_step


def test_hand_computed_path():
    # From rest: 2 steps at 0.1 m/s in x, then 1 step at -0.1 m/s (a reversal).
    pos = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.1, 0, 0]], np.float32)
    out = trajectory.analyse(pos, 1.0, max_accel=0.25, max_jerk_rms=0.2)
    # accel: 0.1, 0, -0.2 -> peak 0.2; jerk: 0.1, -0.1, -0.2 -> rms sqrt((0.01+0.01+0.04)/3)
    np.testing.assert_allclose(out["peak_accel"], 0.2, rtol=1e-5)
    np.testing.assert_allclose(out["rms_jerk"], np.sqrt(0.06 / 3), rtol=1e-5)
    np.testing.assert_allclose(out["path_length"], 0.3, rtol=1e-5)
    assert bool(out["feasible"])
    strict = trajectory.analyse(pos, 1.0, max_accel=0.15, max_jerk_rms=0.2)
    assert not bool(strict["feasible"])


def test_mask_stops_counting():
    pos = np.array([[0, 0, 0], [0.1, 0, 0], [-0.9, 0, 0]], np.float32)
    out = trajectory.analyse(pos, 1.0, mask=np.array([True, False]))
    np.testing.assert_allclose(out["peak_accel"], 0.1, rtol=1e-5)


def test_env_online_stats_equal_offline_analysis():
    params = dg.EnvParams()
    obs, state = jit_reset(jax.random.PRNGKey(3), params)
    positions = [np.asarray(state.pos)]
    rng = np.random.default_rng(0)
    for t in range(30):
        a = jnp.asarray(rng.uniform(-0.3, 1.0, 3), jnp.float32)
        obs, state, r, done, info = jit_step(jax.random.PRNGKey(t), state, a, params)
        positions.append(np.asarray(state.pos))
        if done:
            break
    off = trajectory.analyse(np.stack(positions), 1.0)
    np.testing.assert_allclose(info["peak_accel"], off["peak_accel"], rtol=1e-4)
    np.testing.assert_allclose(info["rms_jerk"], off["rms_jerk"], rtol=1e-4)


def test_hand_computed_path_at_half_a_second():
    # The same shape of path at dt 0.5 s: 0.05 m steps are 0.1 m/s; accel 0.2, 0, -0.4 m/s^2
    # (peak 0.4); jerk 0.4, -0.4, -0.8 m/s^3: rms sqrt((0.16 + 0.16 + 0.64) / 3)
    pos = np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [0.05, 0, 0]], np.float32)
    analyse = lambda a, j: trajectory.analyse(pos, 0.5, max_accel=a, max_jerk_rms=j)  # noqa: E731
    out = analyse(0.45, 0.6)
    np.testing.assert_allclose([out["peak_accel"], out["rms_jerk"], out["path_length"]],
                               [0.4, np.sqrt(0.96 / 3), 0.15], rtol=1e-5)
    assert bool(out["feasible"]) and not bool(analyse(0.35, 0.6)["feasible"])
    assert not bool(analyse(0.45, 0.5)["feasible"])
