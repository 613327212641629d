"""PPO's update, the learning half of a training step, from Brax's own parts:
the optax chain (clip, Adam, a constant or linearly annealed learning rate)
and the passes of minibatch SGD over a rollout, with the loss and its
gradients of ``ppo_loss``.

``learn_step`` runs under ``pmap(axis_name=ppo_settings.AXIS)``: ``data`` holds one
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

from dronegates_jax.training.ppo_settings import PPOSettings
from dronegates_jax.training.ppo_state import TrainingState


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
