"""The PPO networks for a resolved preset: Brax's ``make_ppo_networks`` with the
preset's sizes, activation, distribution, initialisation, initial forward
bias and aim prior, and the deterministic policy a run's parameters give.

Parameters are (normaliser state, policy params, value params), Brax's layout;
observations are (..., OBS_SIZE) float32, actions (..., 3) in [-1, 1].
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dronegates_jax._brax import ppo_networks, running_statistics
from dronegates_jax.env import core

PACE_CAP = 0.995  # the tanh-Gaussian's pre-squash mean for the pace stays finite: atanh(0.995) = 3.0
ACTIVATIONS = {"tanh": jax.nn.tanh, "swish": jax.nn.swish, "relu": jax.nn.relu}
DISTRIBUTIONS = ("normal", "tanh_normal")  # Brax's: an unsquashed Gaussian (SB3's), a tanh-squashed one
INITS = ("lecun", "sb3")  # Brax's default (lecun uniform), or SB3's orthogonal initialisation


def check_network_spec(spec: dict[str, Any]) -> None:
    """Raises ValueError (one line) when the preset's network settings cannot build a network."""
    hidden = spec["hidden"]
    if not (isinstance(hidden, (list, tuple)) and hidden and all(isinstance(h, int) and h >= 1 for h in hidden)):
        raise ValueError(f"hidden must be one or more layer widths (whole numbers >= 1, e.g. 64,64), got {hidden}")
    for name, choices in (("activation", tuple(ACTIVATIONS)), ("distribution", DISTRIBUTIONS), ("init", INITS)):
        if spec[name] not in choices:
            raise ValueError(f"{name} {spec[name]!r} is unknown; use one of {', '.join(choices)}")
    for name in ("forward_bias", "aim_gain"):
        if not math.isfinite(float(spec.get(name, 0.0))):
            raise ValueError(f"{name} must be finite, got {spec[name]}")


def network_factory(spec: dict[str, Any]) -> Callable:
    """Brax ``network_factory`` for a resolved preset: hidden sizes, activation,
    action distribution, initialisation, the initial forward bias and the aim
    prior (``aim_gain``: lateral pre-squash action per unit of
    observation[13:15], and the x action starting at the pace, observation[19];
    0 = off)."""
    kw = dict(policy_hidden_layer_sizes=tuple(spec["hidden"]), value_hidden_layer_sizes=tuple(spec["hidden"]),
              activation=ACTIVATIONS[spec["activation"]], distribution_type=spec["distribution"])
    if spec["distribution"] == "normal":
        kw.update(noise_std_type="log", init_noise_std=1.0)
    if spec["init"] == "sb3":
        ortho = jax.nn.initializers.orthogonal
        kw.update(policy_network_kernel_init_fn=ortho, policy_network_kernel_init_kwargs={"scale": math.sqrt(2)},
                  value_network_kernel_init_fn=ortho, value_network_kernel_init_kwargs={"scale": math.sqrt(2)},
                  mean_kernel_init_fn=ortho, mean_kernel_init_kwargs={"scale": 0.01})
    bias = float(spec.get("forward_bias", 0.0))
    aim = float(spec.get("aim_gain", 0.0))

    def make(observation_size, action_size, preprocess_observations_fn=None, **extra):
        if preprocess_observations_fn is not None:
            extra["preprocess_observations_fn"] = preprocess_observations_fn
        nets = ppo_networks.make_ppo_networks(observation_size, action_size, **kw, **extra)
        policy = nets.policy_network
        apply, init = policy.apply, policy.init
        if aim:
            def apply(processor_params, policy_params, obs):
                # A residual policy: the lateral (y, z) means, before the
                # squash, are aim * (the predicted crossing point - drone,
                # raw observation, not normalised) plus what the network
                # learns. Without it a seed may spend most of its 300k steps
                # learning which way to steer (README, "Making the course learnable").
                # And in time: the x mean starts at the observation's pace,
                # which reaches the gate's plane when the prediction says the
                # gate will be at that point (core.PACE_EARLY: a little early).
                out = policy.apply(processor_params, policy_params, obs)
                lateral = aim * obs[..., core.CROSSING_OFFSET][..., 1:]
                pace = jnp.clip(core.PACE_EARLY * obs[..., core.PACE], 0.0, PACE_CAP)
                if isinstance(out, tuple):  # "normal": (mean, std), the mean is the action
                    prior = jnp.concatenate([pace[..., None], lateral], axis=-1)
                    return out[0] + prior, out[1]
                prior = jnp.concatenate([jnp.arctanh(pace)[..., None], lateral], axis=-1)
                return out.at[..., :3].add(prior)  # "tanh_normal": [loc (3), scale (3)], squashed by tanh

        if bias:
            # The Gaussian's mean head is Dense_0; the tanh-Gaussian's is its MLP's last layer.
            head = "Dense_0" if spec["distribution"] == "normal" else f"hidden_{len(spec['hidden'])}"

            def init(key):
                # The mean of the x action starts at `bias` (pre-squash) instead of
                # ~0: a zero-mean start drifts into walls before it ever meets a
                # gate (0.3 % of random episodes pass one; 5 % with this bias).
                params = policy.init(key)
                params["params"][head]["bias"] = params["params"][head]["bias"].at[0].add(bias)
                return params

        return dataclasses.replace(nets, policy_network=dataclasses.replace(policy, apply=apply, init=init))

    return make


def make_apply_fn(spec: dict[str, Any]) -> Callable[[Any, jax.Array], jax.Array]:
    """Deterministic, jittable apply(params, obs (..., OBS_SIZE)) -> action in [-1, 1].
    Parameters are an argument, so one compile serves every checkpoint. Specs
    equal in ``NETWORK_KEYS`` give the same function object, so that policies of
    one network are one program to jit (``make_policy_fn``), whatever the
    training settings were."""
    key = json.dumps([spec.get(k) for k in NETWORK_KEYS], default=float)  # tuples as lists
    if key not in _APPLY_FNS:
        _APPLY_FNS[key] = _build_apply_fn(spec)
    return _APPLY_FNS[key]


# What network_factory and the apply function read of a spec: nothing else may
# change the network (tests/test_networks.py checks each one does).
NETWORK_KEYS = ("hidden", "activation", "distribution", "init", "forward_bias", "aim_gain", "normalize_observations")
_APPLY_FNS: dict[str, Callable[[Any, jax.Array], jax.Array]] = {}


def _build_apply_fn(spec: dict[str, Any]) -> Callable[[Any, jax.Array], jax.Array]:
    preprocess = running_statistics.normalize if spec["normalize_observations"] else None
    nets = network_factory(spec)(core.OBS_SIZE, 3, preprocess_observations_fn=preprocess)
    make_inference = ppo_networks.make_inference_fn(nets)
    key = jax.random.PRNGKey(0)  # unused by a deterministic policy

    def apply(params, obs: jax.Array) -> jax.Array:
        action, _ = make_inference(params, deterministic=True)(jnp.asarray(obs, jnp.float32), key)
        return jnp.clip(action, -1.0, 1.0)

    return apply


def make_policy_fn(spec: dict[str, Any], params) -> Callable[[jax.Array], jax.Array]:
    """Deterministic, jittable policy obs (..., OBS_SIZE) -> action (..., 3) in [-1, 1]:
    a ``jax.tree_util.Partial`` of ``make_apply_fn(spec)`` over ``params``, i.e. a
    pytree whose leaves are the parameters, so a jitted function that takes it
    as an argument (``evaluation.evaluate``) compiles once for every policy of
    that spec instead of once per set of parameters. Its leaves are device
    arrays of fixed dtype: a NumPy leaf (a loaded run's) or a weakly typed one
    (a fresh initialisation's) would be another signature, another compile."""
    fixed = jax.tree.map(lambda x: x if isinstance(x, jax.core.Tracer) else jnp.asarray(np.asarray(x)), params)
    return jax.tree_util.Partial(make_apply_fn(spec), fixed)
