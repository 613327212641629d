"""Brax adapter: the core env as a ``brax.envs.Env``, and the one wrapper that
owns auto-reset.

    from brax.training.agents.ppo import train as ppo
    env = DroneGatesEnv(EnvParams())
    make_policy, params, metrics = ppo.train(env, num_timesteps=300_000, episode_length=env.episode_length,
                                             wrap_env_fn=wrap_for_training, ...)

Brax's own ``AutoResetWrapper`` restores the *first* state saved at reset, so
every env would replay one course forever. ``AutoReset`` below instead
re-draws the course from a fresh key (carried in ``state.info["rng"]``) at
every episode end, and it also does the episode bookkeeping Brax's
``EpisodeWrapper`` would do (``steps``, ``truncation``, ``episode_done``,
``episode_metrics``), with the time limit taken from the core env's
``max_steps`` so there is one source of truth for it.

Timeouts: with ``penalty_timeout == 0`` (the paper) the time limit is a
truncation: ``info["truncation"] = 1`` and PPO masks that step instead of
treating it as terminal. With a timeout penalty the deadline is part of the
task (the observation carries the elapsed-time fraction), so running out of
time is a terminal failure and ``truncation`` stays 0.

The adapter holds its ``EnvParams`` (Brax's API has no params argument);
evaluation sweeps use the functional API, where params are arguments. A
curriculum (``course_start``) is the exception: those fields of the
course are read from ``state.info["course"]`` (one value per env), which the
trainer moves towards the course's own values as training goes on
(``curriculum.py``), so changing them recompiles nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.env import core
from dronegates_jax._brax import Env, State, VmapWrapper, Wrapper
from dronegates_jax.params import EnvParams

METRICS = ("success", "crashed", "timeout", "gate_passed")
"""Per-step events in ``state.metrics``; summed over an episode by Brax they
give success (0/1), crashed (0/1), timeout (0/1) and gates passed."""


def _metrics(info: dict, done: jax.Array) -> dict:
    return {
        "success": info["success"].astype(jnp.float32) * done,
        "crashed": info["crashed"].astype(jnp.float32) * done,
        "timeout": info["truncated"].astype(jnp.float32) * done,
        "gate_passed": info["gate_passed"].astype(jnp.float32),
    }


class DroneGatesEnv(Env):
    """One episode of the course as a Brax env (no auto-reset; see AutoReset).

    ``pipeline_state`` is the core ``EnvState``; ``info["rng"]`` the key the
    next step (and the next reset) draws from. With ``course_start`` (scalar
    EnvParams field -> its value at the start of a curriculum),
    ``info["course"]`` maps each of those fields to the value this env's
    course has now (float32: ``course_start``'s at a reset unless ``reset`` is
    given others), and every step uses those values."""

    def __init__(self, params: EnvParams | None = None, course_start: dict[str, float] | None = None):
        self._params = (params or EnvParams()).validate()
        self._jparams = jax.tree.map(jnp.asarray, self._params)
        self.course_start = dict(course_start or {})

    @property
    def params(self) -> EnvParams:
        return self._params

    @property
    def episode_length(self) -> int:
        return int(self._params.max_steps)

    @property
    def observation_size(self) -> int:
        return core.OBS_SIZE

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "jax"  # no physics pipeline; Brax requires the property

    @property
    def timeout_is_terminal(self) -> bool:
        return float(self._params.penalty_timeout) != 0.0

    def course_params(self, course: dict[str, jax.Array] | None) -> EnvParams:
        """The EnvParams an episode runs on: the env's, with ``course``'s values
        (curriculum field -> float32 scalar) in place of its own."""
        return self._jparams.replace(**course) if course else self._jparams

    def reset(self, rng: jax.Array, course: dict[str, jax.Array] | None = None) -> State:
        """A fresh episode; ``course`` (curriculum field -> value) defaults to ``course_start``."""
        key_reset, key_next = jax.random.split(rng)
        if self.course_start:
            course = {name: jnp.asarray((course or self.course_start)[name], jnp.float32)
                      for name in self.course_start}
        obs, es = core.reset(key_reset, self.course_params(course))
        zero = jnp.zeros((), jnp.float32)
        info = {"rng": key_next, "truncation": zero}
        if self.course_start:
            info["course"] = course
        return State(pipeline_state=es, obs=obs, reward=zero, done=zero,
                     metrics={name: zero for name in METRICS}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        key_next, key_step = jax.random.split(state.info["rng"])
        params = self.course_params(state.info.get("course"))
        obs, es, reward, done, info = core.step(key_step, state.pipeline_state, action, params)
        done_f = done.astype(jnp.float32)
        truncation = info["truncated"] & (not self.timeout_is_terminal)
        state.metrics.update(_metrics(info, done_f))  # in place: Brax's eval scan adds keys to this dict
        state.info.update(rng=key_next, truncation=truncation.astype(jnp.float32))
        return state.replace(pipeline_state=es, obs=obs, reward=reward, done=done_f)


class AutoReset(Wrapper):
    """Episode bookkeeping and auto-reset with a fresh course, over a batched env.

    On the step an episode ends, the returned state carries that step's
    reward, done = 1 and the final metrics, while its ``obs`` and
    ``pipeline_state`` already belong to a new episode drawn from a fresh key:
    the convention of Brax's wrappers, so PPO bootstraps from the right
    observation."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = jnp.zeros_like(state.reward)
        state.info["steps"] = zero
        state.info["episode_done"] = zero
        state.info["episode_metrics"] = {"sum_reward": zero, "length": zero,
                                         **{name: zero for name in state.metrics}}
        return state

    def step(self, state: State, action: jax.Array) -> State:
        # A state whose episode ended last step was already replaced by a new episode.
        state = self.env.step(state, action)
        prev_done = state.info["episode_done"]
        keep = 1.0 - prev_done
        ep = state.info["episode_metrics"]
        ep["sum_reward"] = ep["sum_reward"] * keep + state.reward
        ep["length"] = ep["length"] * keep + 1.0
        for name, value in state.metrics.items():
            if name in ep and name not in ("sum_reward", "length"):
                ep[name] = ep[name] * keep + value
        steps = state.info["steps"] * keep + 1.0
        done = state.done
        state.info.update(steps=steps, episode_done=done)

        # Fresh episodes for the finished ones: reset from each env's own key
        # (and its curriculum's course, if any), then keep the key stream
        # going (reset consumed one split of it).
        if "course" in state.info:
            fresh = jax.vmap(self.env.unwrapped.reset)(state.info["rng"], state.info["course"])
        else:
            fresh = jax.vmap(self.env.unwrapped.reset)(state.info["rng"])

        def where_done(new, old):
            mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim)) > 0.5
            return jnp.where(mask, new, old)

        pipeline_state = jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state)
        obs = where_done(fresh.obs, state.obs)
        state.info["rng"] = where_done(fresh.info["rng"], state.info["rng"])
        state.info["steps"] = jnp.where(done > 0.5, 0.0, steps)
        return state.replace(pipeline_state=pipeline_state, obs=obs)


def wrap_for_training(env: Env, episode_length: int | None = None, action_repeat: int = 1,
                      randomization_fn=None) -> Wrapper:
    """``wrap_env_fn`` for ``brax.training.agents.ppo.train``: vmap, then AutoReset.

    ``episode_length`` must equal the env's ``max_steps`` (the core env owns the
    time limit); action repeat and domain randomisation are not supported."""
    if action_repeat != 1:
        raise ValueError(f"action_repeat={action_repeat} is not supported; use 1")
    if randomization_fn is not None:
        raise ValueError("randomization_fn is not supported; vary EnvParams instead")
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    if episode_length is not None and episode_length != base.episode_length:
        raise ValueError(f"episode_length={episode_length} differs from the env's max_steps="
                         f"{base.episode_length}; pass episode_length=env.episode_length")
    return AutoReset(VmapWrapper(env))
