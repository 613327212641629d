"""PPO's rollout, the collecting half of a training step, from Brax's own
parts (``acting.generate_unroll``, ``running_statistics.update``).

``collect_step`` runs under ``pmap(axis_name=AXIS)`` on one device's envs
(N / (D * P) of them): batch_size * num_minibatches / N unrolls of
unroll_length steps each, Brax's key splits. It returns the next env states,
the transitions as rows of one env unroll each, (unrolls * envs, T, ...), the
normaliser updated with their observations (here, where the transitions are
made, as in Brax's one program: XLA then sums them in the same order), the
SGD key and the next training step's key.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dronegates_jax._brax import acting, envs, running_statistics
from dronegates_jax.training.ppo_settings import AXIS, PPOSettings
from dronegates_jax.training.ppo_state import TrainingState

CourseSchedule = Callable[[jax.Array], dict[str, jax.Array]]  # env steps (float32) -> course values


def collect_step(env: envs.Env, make_policy: Callable, settings: PPOSettings, num_envs: int,
                 course_schedule: CourseSchedule | None, training: TrainingState, env_state: envs.State,
                 key: jax.Array):
    """A training step's rollout of ``env`` (N = ``num_envs`` in all) with the
    policy ``make_policy`` makes of ``training``'s parameters; returns
    (env states, transitions, normaliser, SGD key, next key)."""
    s = settings
    key_sgd, key_unroll, new_key = jax.random.split(key, 3)
    if course_schedule is not None:
        env_state = _with_course(env_state, training, course_schedule)
    policy = make_policy((training.normalizer_params, training.params.policy, training.params.value))

    def unroll(c, _):
        current, k = c
        k, next_k = jax.random.split(k)
        nxt, data = acting.generate_unroll(env, current, policy, k, s.unroll_length,
                                           extra_fields=("truncation", "episode_metrics", "episode_done"))
        return (nxt, next_k), data

    (env_state, _), data = jax.lax.scan(unroll, (env_state, key_unroll), (),
                                        length=s.batch_size * s.num_minibatches // num_envs)
    # (rollouts, T, envs, ...) -> (rollouts * envs, T, ...): one row per env unroll
    data = jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2), data)
    data = jax.tree.map(lambda x: jnp.reshape(x, (-1,) + x.shape[2:]), data)
    normalizer = running_statistics.update(training.normalizer_params, data.observation, pmap_axis_name=AXIS)
    return env_state, data, normalizer, key_sgd, new_key


def _with_course(env_state: envs.State, training: TrainingState, course_schedule: CourseSchedule) -> envs.State:
    """``env_state`` with the schedule's course values at the env-step count
    written into every env's ``info["course"]``."""
    steps = training.env_steps.hi.astype(jnp.float32) * 2.0**32 + training.env_steps.lo.astype(jnp.float32)
    course = {name: jnp.broadcast_to(value, env_state.info["course"][name].shape)
              for name, value in course_schedule(steps).items()}
    return env_state.replace(info={**env_state.info, "course": course})
