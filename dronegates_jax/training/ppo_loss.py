"""PPO's loss and its gradients: Brax's ``ppo.losses.compute_ppo_loss`` with the
settings bound, and its gradients averaged across the pmap axis ``AXIS``
(across processes as one packed vector)."""

from __future__ import annotations

import functools
from typing import Callable

import jax
from jax.flatten_util import ravel_pytree

from dronegates_jax._brax import gradients, ppo_losses
from dronegates_jax.training.ppo_settings import AXIS, PPOSettings


def make_loss_fn(settings: PPOSettings, network) -> Callable:
    """Brax's PPO loss for ``network`` with ``settings`` bound:
    (params, normaliser, data, key) -> (loss, metrics)."""
    s = settings
    return functools.partial(
        ppo_losses.compute_ppo_loss, ppo_network=network, entropy_cost=s.entropy_cost,
        discounting=s.discounting, reward_scaling=s.reward_scaling, gae_lambda=s.gae_lambda,
        clipping_epsilon=s.clipping_epsilon, normalize_advantage=s.normalize_advantage,
        vf_coefficient=s.vf_loss_coefficient)


def make_loss_and_grad(loss_fn: Callable, processes: int) -> Callable:
    """``loss_fn``'s value and its gradients averaged across the pmap axis:
    Brax's ``loss_and_pgrad`` in one process, one packed all-reduce across several."""
    if processes == 1:
        return gradients.loss_and_pgrad(loss_fn, pmap_axis_name=AXIS, has_aux=True)
    return _loss_and_flat_pgrad(loss_fn)


def _loss_and_flat_pgrad(loss_fn: Callable):
    """Brax's ``loss_and_pgrad`` with the gradients averaged across the pmap
    axis as one vector: one all-reduce per minibatch instead of one per
    parameter array. Across processes (gloo on CPU) an all-reduce costs
    milliseconds whatever its size, and each waits for the slower process,
    so one packed all-reduce beats one per array (benchmarks/bench_scale.py
    measures both). The same averages (the elements are summed alike), only packed."""
    value_and_grad = jax.value_and_grad(loss_fn, has_aux=True)

    def loss_and_grad(*args, **kwargs):
        value, grad = value_and_grad(*args, **kwargs)
        flat, unravel = ravel_pytree(grad)
        return value, unravel(jax.lax.pmean(flat, axis_name=AXIS))

    return loss_and_grad
