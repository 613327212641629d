"""The policy network's priors: the aim prior adds exactly aim_gain * the
crossing-point offset to the lateral means and starts the x mean at the
observation's pace, and needs no parameters of its own."""


import jax
import jax.numpy as jnp
import numpy as np

import dronegates_jax as dg
from dronegates_jax.policy.networks import make_apply_fn
from dronegates_jax.storage.run_folder import params_template
from dronegates_jax.training.run import TrainConfig


def test_default_policy_is_the_network_alone():
    """The default preset's policy is Brax's PPO network and nothing else: its
    deterministic action equals that of a network built by Brax directly, on
    observations where a steering prior would move it (crossing offsets, pace)."""
    from dronegates_jax._brax import quiet_stdout
    with quiet_stdout():
        from brax.training.acme import running_statistics
        from brax.training.agents.ppo import networks as ppo_networks
    spec = TrainConfig().resolved()
    assert spec["aim_gain"] == 0.0 and spec["forward_bias"] == 0.0
    assert tuple(spec["hidden"]) == (32, 32) and spec["activation"] == "tanh"
    nets = ppo_networks.make_ppo_networks(dg.OBS_SIZE, 3, policy_hidden_layer_sizes=(32, 32),
                                          value_hidden_layer_sizes=(32, 32), activation=jax.nn.tanh,
                                          distribution_type="tanh_normal",
                                          preprocess_observations_fn=running_statistics.normalize)
    params = params_template(spec, seed=3)
    obs = jax.random.uniform(jax.random.PRNGKey(0), (64, dg.OBS_SIZE), minval=-0.5, maxval=0.5)
    brax_action, _ = ppo_networks.make_inference_fn(nets)(params, deterministic=True)(obs, jax.random.PRNGKey(0))
    ours = jax.jit(make_apply_fn(spec))(params, obs)
    np.testing.assert_allclose(np.asarray(ours), np.clip(np.asarray(brax_action), -1, 1), atol=1e-6)
    # and a prior would show: the residual preset's network differs on the same parameters
    residual_spec = dict(TrainConfig(preset="residual").resolved(), hidden=spec["hidden"])  # the prior, on these params
    residual = jax.jit(make_apply_fn(residual_spec))(params, obs)
    assert np.abs(np.asarray(residual) - np.asarray(ours)).max() > 0.1


def test_aim_prior_adds_gain_times_offset_to_the_lateral_means():
    spec = TrainConfig(preset="residual").resolved()
    assert spec["aim_gain"] == 20.0
    plain = {**spec, "aim_gain": 0.0}
    params = params_template(spec, seed=3)
    # the prior has no parameters: both specs share one parameter layout
    assert jax.tree.structure(params) == jax.tree.structure(params_template(plain, seed=3))
    obs = jax.random.uniform(jax.random.PRNGKey(0), (64, dg.OBS_SIZE), minval=-0.05, maxval=0.05)
    with_aim = np.arctanh(np.asarray(jax.jit(make_apply_fn(spec))(params, obs), np.float64))
    without = np.arctanh(np.asarray(jax.jit(make_apply_fn(plain))(params, obs), np.float64))
    np.testing.assert_allclose(with_aim[:, 1:] - without[:, 1:], 20.0 * np.asarray(obs[:, 13:15]), atol=2e-4)
    # x: the pre-squash mean moves by atanh of the pace (2 % early, kept below 1)
    pace = np.clip(1.02 * np.asarray(obs[:, dg.env.PACE], np.float64), 0.0, 0.995)
    assert (pace > 0).sum() > 10 and (pace == 0).sum() > 10  # both sides of the clip are exercised
    np.testing.assert_allclose(with_aim[:, 0] - without[:, 0], np.arctanh(pace), atol=2e-4)


def test_untrained_residual_policy_steers_at_the_predicted_crossing_point():
    spec = TrainConfig(preset="residual").resolved()
    apply = jax.jit(make_apply_fn(spec))
    params = params_template(spec, seed=0)
    obs = jnp.zeros((2, dg.OBS_SIZE)).at[0, 13].set(0.4).at[1, 13].set(-0.4)  # gate 1 m to +y / -y
    action = np.asarray(apply(params, obs))
    assert action[0, 1] > 0.9 and action[1, 1] < -0.9


def test_priors_with_the_paper_presets_gaussian():
    # The unsquashed Gaussian's network returns (mean, std) and keeps its mean head in Dense_0.
    spec = TrainConfig(preset="paper", overrides={"aim_gain": 5.0, "forward_bias": 0.5}).resolved()
    params = params_template(spec, seed=1)
    obs = jnp.zeros((1, dg.OBS_SIZE)).at[0, 13].set(0.04).at[0, dg.env.PACE].set(0.25)
    action = np.asarray(jax.jit(make_apply_fn(spec))(params, obs))[0]
    # SB3's initialisation scales the mean head by 0.01, so the untrained network adds ~1e-4:
    # the mean is the priors (forward bias + 1.02 x the pace on x, 5 * 0.04 on y)
    np.testing.assert_allclose(action, [0.5 + 1.02 * 0.25, 0.2, 0.0], atol=1e-3)


class _Reads(dict):
    """A spec that records which of its keys are read."""

    def __init__(self, *a):
        super().__init__(*a)
        self.read = set()

    def __getitem__(self, k):
        self.read.add(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        self.read.add(k)
        return super().get(k, default)


def test_the_apply_function_is_shared_by_specs_of_one_network_only():
    from dronegates_jax.policy import networks

    for preset in ("fast", "residual", "paper"):
        spec = _Reads(TrainConfig(preset=preset).resolved())
        apply = networks._build_apply_fn(spec)
        params = params_template(dict(spec))
        apply(params, jnp.zeros((2, dg.OBS_SIZE)))
        # building, initialising and applying the network reads nothing the memo key leaves out
        assert spec.read <= set(networks.NETWORK_KEYS), spec.read - set(networks.NETWORK_KEYS)
    spec = TrainConfig().resolved()
    assert make_apply_fn(spec) is make_apply_fn(dict(spec, learning_rate=1.0, batch_size=8, num_envs=16))
    changed = dict(hidden=(8, 8), activation="relu", distribution="normal", init="sb3", forward_bias=0.5,
                   aim_gain=5.0, normalize_observations=False)
    assert set(changed) == set(networks.NETWORK_KEYS)
    assert len({id(make_apply_fn(dict(spec, **{k: v}))) for k, v in changed.items()} | {id(make_apply_fn(spec))}) == 8
