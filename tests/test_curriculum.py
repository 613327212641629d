"""The course curriculum: a linear ramp from the start value to the course's own,
handed to every env through ``info["course"]`` by the PPO loop, read by the
Brax adapter at each step and at each auto-reset; nothing else changes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.env import core
from dronegates_jax._brax import quiet_stdout
from dronegates_jax.wrappers.brax_env import DroneGatesEnv, wrap_for_training
from dronegates_jax.training.curriculum import Curriculum, check_curriculum_spec, make_curriculum
from dronegates_jax.training.ppo_loop import PPOLoop
from dronegates_jax.training.run import TrainConfig, ConfigError

with quiet_stdout():
    from brax.envs.base import Env, State
    from brax.envs.wrappers.training import wrap

from tests.test_ppo_loop import EPISODE, NUM_ENVS, SETTINGS, factory


def test_ramp_is_linear_then_holds_the_course_value():
    c = Curriculum(field="gate_radius", start=0.9, target=0.5, ramp_env_steps=1000.0)
    got = [float(c.values(jnp.float32(s))["gate_radius"]) for s in (0, 250, 500, 1000, 5000)]
    np.testing.assert_allclose(got, [0.9, 0.8, 0.7, 0.5, 0.5], atol=1e-6)


def test_make_curriculum_reads_the_preset_and_ends_at_its_fraction_of_the_run():
    params = dg.EnvParams()
    spec = {"curriculum_field": "gate_radius", "curriculum_start": 0.9, "curriculum_fraction": 0.25}
    c = make_curriculum(spec, params, planned_env_steps=800_000)
    assert (c.field, c.start, c.ramp_env_steps) == ("gate_radius", 0.9, 200_000.0)
    assert c.target == pytest.approx(float(params.gate_radius))
    assert make_curriculum({**spec, "curriculum_fraction": 0.0}, params, 800_000) is None
    assert make_curriculum({**spec, "curriculum_field": "none"}, params, 800_000) is None


@pytest.mark.parametrize("change, needle", [
    ({"curriculum_field": "drone_speed_mult"}, "curriculum_field 'drone_speed_mult' is unknown"),
    ({"curriculum_fraction": 1.5}, "curriculum_fraction must be in [0, 1]"),
    ({"curriculum_start": 1.6}, "curriculum_start=1.6 for gate_radius"),  # no room for the ring in a 3 m box
])
def test_bad_curriculum_is_refused_in_one_line(change, needle):
    spec = {"curriculum_field": "gate_radius", "curriculum_start": 0.9, "curriculum_fraction": 0.5, **change}
    with pytest.raises(ValueError) as err:
        check_curriculum_spec(spec, dg.EnvParams())
    assert needle in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="curriculum"):
        TrainConfig(overrides=spec).resolved()


def test_adapter_steps_on_the_course_in_its_info():
    params = dg.EnvParams()
    env = DroneGatesEnv(params, course_start={"gate_radius": 0.9})
    state = jax.jit(env.reset)(jax.random.PRNGKey(4))
    assert float(state.info["course"]["gate_radius"]) == pytest.approx(0.9)
    wide = params.replace(gate_radius=jnp.float32(0.9))
    # the same episode as the core env's on the wider course, and not as on the course itself
    key_reset, _ = jax.random.split(jax.random.PRNGKey(4))
    obs, es = core.reset(key_reset, wide)
    close = dict(rtol=1e-5, atol=1e-6)  # one program against another: XLA may round differently
    np.testing.assert_allclose(np.asarray(state.obs), np.asarray(obs), **close)
    narrow_obs, _ = core.reset(key_reset, params)
    assert np.abs(np.asarray(narrow_obs) - np.asarray(obs)).max() > 1e-3
    action = jnp.array([0.6, 0.3, -0.2])
    nxt = jax.jit(env.step)(state, action)
    key_step = jax.random.split(state.info["rng"])[1]
    obs2, _, reward, _, _ = core.step(key_step, es, action, wide)
    np.testing.assert_allclose(np.asarray(nxt.obs), np.asarray(obs2), **close)
    np.testing.assert_allclose(np.asarray(nxt.reward), np.asarray(reward), **close)
    # a reset given another course value carries it
    other = jax.jit(env.reset)(jax.random.PRNGKey(4), {"gate_radius": jnp.float32(0.6)})
    assert float(other.info["course"]["gate_radius"]) == pytest.approx(0.6)
    assert not np.array_equal(np.asarray(other.obs), np.asarray(state.obs))


def test_auto_reset_keeps_each_envs_course():
    inner = DroneGatesEnv(dg.EnvParams(), course_start={"gate_radius": 0.9})
    env = wrap_for_training(inner, episode_length=inner.episode_length)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    state = state.replace(info={**state.info, "course": {"gate_radius": jnp.array([0.5, 0.6, 0.7, 0.8])}})
    step = jax.jit(env.step)
    crash = jnp.tile(jnp.array([[1.0, 1.0, 1.0]]), (4, 1))  # into the wall: every episode ends soon
    ended = np.zeros(4, bool)
    for _ in range(inner.episode_length):
        state = step(state, crash)
        ended |= np.asarray(state.info["episode_done"]) > 0.5
    assert ended.all()
    np.testing.assert_allclose(np.asarray(state.info["course"]["gate_radius"]), [0.5, 0.6, 0.7, 0.8], atol=1e-7)


class ScaledPointMass(Env):
    """A point pushed by ``info["course"]["scale"]`` times the action."""

    def reset(self, rng):
        pos = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=pos, obs=pos, reward=zero, done=zero, metrics={},
                     info={"course": {"scale": jnp.float32(-1.0)}})

    def step(self, state, action):
        pos = state.pipeline_state + 0.01 * state.info["course"]["scale"] * action
        return state.replace(pipeline_state=pos, obs=pos, reward=-jnp.linalg.norm(pos),
                             done=jnp.float32(jnp.max(jnp.abs(pos)) > 2.0))

    observation_size = 2
    action_size = 2
    backend = "none"


def test_loop_hands_the_schedule_to_every_env_at_each_rollout():
    env = wrap(ScaledPointMass(), episode_length=EPISODE, action_repeat=1)
    loop = PPOLoop(env, SETTINGS, factory, NUM_ENVS, devices=1, training_steps_per_epoch=3,
                   course_schedule=lambda steps: {"scale": steps})
    state, _ = loop.epoch(loop.init(0))
    # the last of the epoch's 3 rollouts started after 2 training steps' env steps
    expected = 2 * loop.env_steps_per_epoch // 3
    np.testing.assert_array_equal(np.asarray(state.env_state.info["course"]["scale"]), expected)
