"""The PPO loop is Brax's: same parameters as brax.training.agents.ppo.train for
the same settings, and a LoopState saved and restored continues bit for bit.

A small point-mass Brax env keeps the compiles short; the loop does not know
which env it drives (the drone env goes through it in tests/test_training.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dronegates_jax._brax import quiet_stdout
from dronegates_jax.training.ppo_loop import PPOLoop, PPOSettings

with quiet_stdout():
    from brax.envs.base import Env, State
    from brax.envs.wrappers.training import wrap
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

SETTINGS = PPOSettings(learning_rate=3e-3, discounting=0.97, gae_lambda=0.95, clipping_epsilon=0.2,
                       entropy_cost=1e-3, normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5,
                       reward_scaling=1.0, unroll_length=4, batch_size=8, num_minibatches=4,
                       num_updates_per_batch=2, normalize_observations=True)
NUM_ENVS, EPISODE = 16, 25
NETWORK = dict(policy_hidden_layer_sizes=(16,), value_hidden_layer_sizes=(16,))


class PointMass(Env):
    """A 2-D point pushed toward the origin; ends when it leaves |x| < 2."""

    def reset(self, rng):
        pos = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=pos, obs=pos, reward=zero, done=zero, metrics={"dist": jnp.linalg.norm(pos)})

    def step(self, state, action):
        pos = state.pipeline_state + 0.2 * action
        state.metrics.update(dist=jnp.linalg.norm(pos))
        return state.replace(pipeline_state=pos, obs=pos, reward=-jnp.linalg.norm(pos),
                             done=jnp.float32(jnp.max(jnp.abs(pos)) > 2.0))

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 2

    @property
    def backend(self):
        return "none"


def factory(obs_size, act_size, preprocess_observations_fn=None, **kw):
    if preprocess_observations_fn is not None:
        kw["preprocess_observations_fn"] = preprocess_observations_fn
    return ppo_networks.make_ppo_networks(obs_size, act_size, **NETWORK, **kw)


@pytest.fixture(scope="module")
def loop():
    env = wrap(PointMass(), episode_length=EPISODE, action_repeat=1)
    return PPOLoop(env, SETTINGS, factory, NUM_ENVS, devices=1, training_steps_per_epoch=3)


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_loop_gives_brax_ppo_train_parameters(loop):
    s = dataclasses.asdict(SETTINGS)
    assert s.pop("learning_rate_schedule") == "constant"  # ppo.train's only schedule
    epochs = 2
    _, expect, _ = ppo.train(PointMass(), num_timesteps=epochs * loop.env_steps_per_epoch, num_envs=NUM_ENVS,
                             episode_length=EPISODE, seed=7, network_factory=factory, num_evals=epochs + 1,
                             run_evals=False, **s)
    state = loop.init(7)
    for _ in range(epochs):
        state, metrics = loop.epoch(state)
    assert loop.env_steps(state) == epochs * loop.env_steps_per_epoch == 2 * 3 * 8 * 4 * 4
    assert np.isfinite(metrics["total_loss"])
    leaves_equal(loop.params(state), expect)  # bit for bit


def test_saved_state_continues_exactly(loop):
    straight, _ = loop.epoch(loop.init(1))
    straight, _ = loop.epoch(straight)
    first, _ = loop.epoch(loop.init(1))
    data = loop.to_bytes(first)
    restored = loop.from_bytes(data, loop.init(0))
    # the optimiser's moments travel: Adam's mu is non-zero after an epoch and restored as saved
    mu = jax.tree.leaves(PPOLoop.optimizer_state(restored))
    assert any(np.abs(np.asarray(m)).max() > 0 for m in mu)
    leaves_equal(PPOLoop.optimizer_state(restored), PPOLoop.optimizer_state(first))
    assert loop.env_steps(restored) == loop.env_steps(first)
    resumed, _ = loop.epoch(restored)
    leaves_equal(loop.params(resumed), loop.params(straight))
    leaves_equal(PPOLoop.optimizer_state(resumed), PPOLoop.optimizer_state(straight))


def test_state_from_other_settings_is_refused(loop):
    data = loop.to_bytes(loop.init(0))
    env = wrap(PointMass(), episode_length=EPISODE, action_repeat=1)
    other = PPOLoop(env, dataclasses.replace(SETTINGS, batch_size=16), factory, 2 * NUM_ENVS, devices=1,
                    training_steps_per_epoch=3)
    with pytest.raises(ValueError, match="shape"):
        other.from_bytes(data, other.init(0))
    with pytest.raises(ValueError, match="not a (readable )?trainer state"):
        loop.from_bytes(b"\x93\x01\x02\x03", loop.init(0))


def test_linear_learning_rate_reaches_zero_at_the_planned_steps(loop):
    env = wrap(PointMass(), episode_length=EPISODE, action_repeat=1)
    linear = dataclasses.replace(SETTINGS, learning_rate_schedule="linear")
    annealed = PPOLoop(env, linear, factory, NUM_ENVS, devices=1, training_steps_per_epoch=3,
                       anneal_env_steps=loop.env_steps_per_epoch)
    first, _ = annealed.epoch(annealed.init(3))
    constant, _ = loop.epoch(loop.init(3))
    _, policy, value = annealed.params(first)
    # a smaller learning rate within the first epoch: other parameters than the constant one's
    assert not np.allclose(np.asarray(jax.tree.leaves(policy)[0]),
                           np.asarray(jax.tree.leaves(loop.params(constant)[1])[0]))
    second, _ = annealed.epoch(first)
    # past the planned steps the rate is 0: the networks stay as they were (the normaliser still counts)
    leaves_equal(annealed.params(second)[1:], (policy, value))
    assert annealed.env_steps(second) == 2 * annealed.env_steps_per_epoch
    with pytest.raises(ValueError, match="anneal_env_steps"):
        PPOLoop(env, linear, factory, NUM_ENVS, devices=1, training_steps_per_epoch=3)
