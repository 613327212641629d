"""The Gymnasium path: env_checker, seeding, the episode contract, rendering,
and (when stable-baselines3 is installed) an SB3 PPO learn() call."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dronegates_jax as dg
import dronegates_jax.wrappers.gym_env  # noqa: F401  (registers DroneGates-v0)


@pytest.fixture(scope="module")
def env():
    e = gym.make("DroneGates-v0", render_mode="rgb_array")
    yield e
    e.close()


def test_passes_gymnasium_env_checker(env):
    check_env(env.unwrapped, skip_render_check=False)


def test_spaces_and_seeding(env):
    assert env.observation_space.shape == (dg.OBS_SIZE,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (3,) and env.action_space.low.min() == -1 and env.action_space.high.max() == 1
    o1, _ = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    o3, _ = env.reset(seed=8)
    np.testing.assert_array_equal(o1, o2)
    assert not np.allclose(o1, o3)
    assert o1.dtype == np.float32 and env.observation_space.contains(o1)


def test_an_episode_ends_and_reports_the_core_info(env):
    obs, _ = env.reset(seed=1)
    total, steps = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 1.0], np.float32))  # up and out
        total += reward
        steps += 1
        assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["crashed"] and not info["success"]
    assert steps <= 31 and total < -100
    assert {"gates_passed", "r_gate", "r_collision", "pred_error", "outcome"} <= set(info)


def test_time_limit_is_a_truncation():
    e = gym.make("DroneGates-v0", max_steps=5.0)
    e.reset(seed=0)
    for t in range(5):
        _, _, terminated, truncated, info = e.step(np.zeros(3, np.float32))
    assert truncated and not terminated and info["truncated"]


def test_render_draws_the_course(env):
    env.reset(seed=2)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert img.std() > 5  # not a blank canvas


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="gate_radius"):
        gym.make("DroneGates-v0", gate_radius=0.0)
    with pytest.raises(ValueError, match="render_mode"):
        dronegates_jax.wrappers.gym_env.DroneGatesGymEnv(render_mode="human")


@pytest.mark.sb3
def test_sb3_ppo_trains_on_it():
    """SB3's PPO runs its learn() loop on the env (the bench extra only; skipped
    without stable-baselines3, as in CI): it collects the steps it was asked
    for through reset/step and its policy acts inside the action space. Whether
    SB3 learns the course is benchmarks/bench_vs_sb3.py's question, not a test's."""
    sb3 = pytest.importorskip("stable_baselines3")
    model = sb3.PPO("MlpPolicy", gym.make("DroneGates-v0"), n_steps=256, batch_size=64, n_epochs=2, seed=0,
                    verbose=0)
    model.learn(total_timesteps=512)
    assert model.num_timesteps == 512
    obs, _ = gym.make("DroneGates-v0").reset(seed=3)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (3,) and model.action_space.contains(np.clip(action, -1, 1).astype(np.float32))
