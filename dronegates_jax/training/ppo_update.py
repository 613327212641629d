"""PPO's update, the learning half of a training step, from Brax's own parts:
the loss (``ppo.losses.compute_ppo_loss`` with the settings bound), its
gradients averaged across the pmap axis ``AXIS``, the optax chain (clip,
Adam, a constant or linearly annealed learning rate) and the passes of
minibatch SGD over a rollout.

``learn_step`` runs under ``pmap(axis_name=AXIS)``: ``data`` holds one
device's transitions, (rows, unroll_length, ...) with rows divisible by
``num_minibatches``; it returns the next TrainingState and the step's mean
loss metrics (scalars per device). Key splits, scans and reductions are
Brax's, in Brax's order, so the parameters are Brax's bit for bit.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from dronegates_jax._brax import gradients, ppo_losses
from dronegates_jax.training.ppo_settings import AXIS, PPOSettings
from dronegates_jax.training.ppo_state import TrainingState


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


def make_optimizer(settings: PPOSettings, anneal_env_steps: int | None) -> optax.GradientTransformation:
    """Brax's optax chain: global-norm clipping (unless ``max_grad_norm`` is
    None), then Adam; with a linear schedule the learning rate falls to 0 over
    the gradient steps of ``anneal_env_steps`` env steps (rounded up to whole
    training steps) and stays 0 beyond."""
    s = settings
    lr = s.learning_rate
    if s.learning_rate_schedule == "linear":
        gradient_steps = -(-int(anneal_env_steps) // s.env_steps_per_training_step) * s.gradient_steps_per_training_step
        lr = optax.linear_schedule(s.learning_rate, 0.0, gradient_steps)
    adam = optax.adam(learning_rate=lr)
    return optax.chain(optax.clip_by_global_norm(s.max_grad_norm), adam) if s.max_grad_norm is not None else adam


def learn_step(settings: PPOSettings, optimizer: optax.GradientTransformation, loss_and_grad: Callable,
               training: TrainingState, data, normalizer, key_sgd: jax.Array):
    """A training step's learning: num_updates_per_batch passes of minibatch
    SGD over ``data`` with the updated ``normalizer``; the next
    TrainingState and the step's mean loss metrics."""
    s = settings
    minibatch = functools.partial(_minibatch, optimizer=optimizer, loss_and_grad=loss_and_grad)
    sgd_pass = functools.partial(_sgd_pass, data=data, normalizer=normalizer, num_minibatches=s.num_minibatches,
                                 minibatch=minibatch)
    (opt_state, params, _), metrics = jax.lax.scan(
        sgd_pass, (training.optimizer_state, training.params, key_sgd), (), length=s.num_updates_per_batch)
    training = TrainingState(optimizer_state=opt_state, params=params, normalizer_params=normalizer,
                             env_steps=training.env_steps + s.env_steps_per_training_step)
    return training, jax.tree.map(jnp.mean, metrics)


def _sgd_pass(carry, _, data, normalizer, num_minibatches: int, minibatch: Callable):
    """One pass over ``data``, shuffled and cut into ``num_minibatches`` minibatches."""
    opt_state, params, key = carry
    key, key_perm, key_grad = jax.random.split(key, 3)
    mbs = num_minibatches
    shuffled = jax.tree.map(lambda x: jax.random.permutation(key_perm, x).reshape((mbs, -1) + x.shape[1:]), data)
    (opt_state, params, _), metrics = jax.lax.scan(
        functools.partial(minibatch, normalizer=normalizer), (opt_state, params, key_grad), shuffled, length=mbs)
    return (opt_state, params, key), metrics


def _minibatch(carry, data, normalizer, optimizer: optax.GradientTransformation, loss_and_grad: Callable):
    """One optimiser update on one minibatch."""
    opt_state, params, key = carry
    key, key_loss = jax.random.split(key)
    (_, metrics), grads = loss_and_grad(params, normalizer, data, key_loss)
    updates, opt_state = optimizer.update(grads, opt_state)
    return (opt_state, optax.apply_updates(params, updates), key), metrics
