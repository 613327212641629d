"""The Brax adapter: fresh courses at every auto-reset, truncation reaching
Brax, episode metrics, and Brax's own wrapper as the contrast."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.wrappers.brax_env import DroneGatesEnv, wrap_for_training
from dronegates_jax._brax import quiet_stdout

with quiet_stdout():
    from brax.envs.wrappers.training import wrap as brax_wrap

UP = jnp.array([[0.0, 0.0, 1.0]] * 2)  # straight up: out of the box within 30 steps


def run_episodes(env, steps, action=UP):
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.split(jax.random.PRNGKey(0), action.shape[0]))
    starts = [(np.asarray(state.pipeline_state.pos), np.asarray(state.pipeline_state.gates.pos))]
    dones, truncs, metrics = [], [], []
    for _ in range(steps):
        state = step(state, action)
        dones.append(np.asarray(state.done))
        truncs.append(np.asarray(state.info["truncation"]))
        if state.done[0] > 0.5:
            starts.append((np.asarray(state.pipeline_state.pos), np.asarray(state.pipeline_state.gates.pos)))
            metrics.append({k: float(v[0]) for k, v in state.info["episode_metrics"].items()})
    return starts, np.array(dones), np.array(truncs), metrics


@pytest.fixture(scope="module")
def crash_runs():
    env = wrap_for_training(DroneGatesEnv(dg.EnvParams()), episode_length=200)
    return run_episodes(env, 150)


def test_every_episode_gets_a_fresh_course(crash_runs):
    starts, dones, _, _ = crash_runs
    assert len(starts) >= 5  # several episodes of env 0 in 150 steps
    for (p_a, g_a), (p_b, g_b) in zip(starts, starts[1:]):
        assert not np.allclose(p_a[0], p_b[0])  # a new spawn position ...
        assert not np.allclose(g_a[0], g_b[0])  # ... and a new course
    # The two envs of the batch differ from each other too.
    assert not np.allclose(starts[0][1][0], starts[0][1][1])


@pytest.mark.slow  # Brax's own wrapper, the contrast
def test_brax_stock_wrapper_would_replay_the_first_course():
    # The contrast that motivates our wrapper: Brax's AutoResetWrapper restores
    # the first state, so env 0's second episode has the same course.
    env = brax_wrap(DroneGatesEnv(dg.EnvParams()), episode_length=200)
    starts, _, _, _ = run_episodes(env, 80)
    assert len(starts) >= 2
    np.testing.assert_allclose(starts[0][1][0], starts[1][1][0])


def test_episode_metrics_of_a_crash(crash_runs):
    _, dones, truncs, metrics = crash_runs
    m = metrics[0]
    assert m["crashed"] == 1.0 and m["success"] == 0.0 and m["timeout"] == 0.0
    assert 1 <= m["length"] <= 31  # z <= 3 m at 0.1 m/s
    assert m["sum_reward"] < -100.0  # -100 collision plus time penalties
    assert truncs.max() == 0.0  # a crash is a termination, not a truncation


@pytest.mark.parametrize("penalty,expect_trunc", [(0.0, 1.0), (-100.0, 0.0)])
def test_time_limit_reaches_brax_truncation(penalty, expect_trunc):
    params = dg.EnvParams(max_steps=6.0, penalty_timeout=penalty)
    env = wrap_for_training(DroneGatesEnv(params), episode_length=6)
    hover = jnp.zeros((2, 3))
    _, dones, truncs, metrics = run_episodes(env, 13, action=hover)
    assert list(np.flatnonzero(dones[:, 0])) == [5, 11]  # every 6 steps
    np.testing.assert_array_equal(truncs[[5, 11], 0], expect_trunc)
    assert truncs[[0, 1, 2, 3, 4, 6], 0].max() == 0.0
    assert metrics[0]["timeout"] == 1.0 and metrics[0]["length"] == 6.0


def test_episode_length_must_match_the_core_time_limit():
    with pytest.raises(ValueError, match="episode_length=100 differs"):
        wrap_for_training(DroneGatesEnv(dg.EnvParams()), episode_length=100)


@pytest.mark.slow  # flies whole episodes
def test_scripted_controller_succeeds_through_the_wrapper():
    from dronegates_jax.evaluation.scripted import steer_to_prediction

    params = dg.EnvParams()
    env = wrap_for_training(DroneGatesEnv(params), episode_length=200)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.split(jax.random.PRNGKey(1), 32))
    successes = episodes = 0.0
    for _ in range(160):
        state = step(state, steer_to_prediction(state.obs, params))
        successes += float(state.metrics["success"].sum())
        episodes += float(state.done.sum())
    assert episodes >= 32 and successes / episodes > 0.9
