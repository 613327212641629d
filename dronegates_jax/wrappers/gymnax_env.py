"""gymnax adapter: the course as a ``gymnax.environments.environment.Environment``.

    import jax, dronegates_jax as dg
    env, env_params = dg.make_gymnax("paper", gate_speed_mult=2.0)
    obs, state = env.reset(jax.random.PRNGKey(0), env_params)
    # gymnax 0.0.9 (what rejax 0.1.3 unpacks):
    obs, state, reward, done, info = env.step(key, state, action, env_params)
    # gymnax >= 1.0:
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, env_params)

Needs the optional extra: ``pip install -e ".[gymnax]"`` (``import dronegates_jax``
alone never imports gymnax).

What gymnax's base class supplies, and so what this module leaves to it:
``step`` (jitted, with the env a static argument), which splits the key,
calls ``step_env`` with the first half and, where the episode ended, swaps in
``reset_env(second half)``: a freshly drawn course every episode (the core
env ``dg.step`` has no auto-reset; a finished core state stays terminal).

Episode ends, mapped as ``brax_env`` maps them (``gym_env`` always reports the time limit as ``truncated``):

- ``terminated``: success, a crash (boundary, missed gate) or an infeasible
  path; with a timeout penalty (``penalty_timeout != 0``, the fast preset)
  running out of time too, because the deadline is then part of the task
  (the observation carries the elapsed-time fraction).
- ``truncated``: the time limit with the paper's ``penalty_timeout == 0``.

gymnax 0.0.9's ``step_env`` returns one ``done`` = terminated or truncated
(its base ``step`` returns five values); gymnax 1.x's ``step_env`` returns
``terminated`` alone and its ``step`` asks ``is_truncated`` for the time
limit, returning six values. Which of the two the installed gymnax is
follows from its base class (``STEP_RETURNS``), so one class serves both.

The episode limit is ``params.max_steps_in_episode`` (as in gymnax's own
params, where rejax's evaluation reads it); it is the only limit: it
overrides the course's ``max_steps`` at every reset and step.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from dronegates_jax.env import core
from dronegates_jax.env.scenarios import SCENARIOS
from dronegates_jax.params import EnvParams

ENV_NAME = "DroneGates-v0"
OBS_BOUND = 1e3
"""Observation values are O(1) (env.observation); the Box bound only has to be finite and never reached."""
STEP_RETURNS = 6 if hasattr(environment.Environment, "is_truncated") else 5
"""How many values the installed gymnax's ``Environment.step`` returns: 5 for
gymnax 0.0.x (``done``), 6 for 1.x (``terminated``, ``truncated``)."""


@struct.dataclass
class DroneGatesState(environment.EnvState):
    """gymnax's state (``time``: steps taken in the episode, int32) around the
    core ``EnvState`` of the episode (``core``)."""

    core: core.EnvState


def _as_limit(value: Any) -> Any:
    """A Python number -> an int32 NumPy scalar, so that the default and a
    ``replace(max_steps_in_episode=300)`` hit the same trace (a Python int
    would be weakly typed). Arrays and tracers pass through."""
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"max_steps_in_episode must be a whole number, got {value!r}")
    if isinstance(value, (int, float, np.integer, np.floating)):
        if value != int(value):
            raise ValueError(f"max_steps_in_episode must be a whole number, got {value!r}")
        return np.int32(value)
    return value


@struct.dataclass
class DroneGatesParams(environment.EnvParams):
    """gymnax params: ``max_steps_in_episode`` (int32, steps; the episode
    limit) and ``course`` (the core ``EnvParams``; its ``max_steps`` is kept
    equal to the limit and otherwise ignored). Both are pytrees of leaves, so
    params vmap and change without recompiling.

    ``replace`` takes gymnax's field, ``course=``, or any ``EnvParams`` field
    by name (``params.replace(gate_speed_mult=2.0)``); ``max_steps`` and
    ``max_steps_in_episode`` are the same number."""

    max_steps_in_episode: int = struct.field(default_factory=lambda: np.int32(200))
    course: EnvParams = struct.field(default_factory=EnvParams)

    def __post_init__(self):
        object.__setattr__(self, "max_steps_in_episode", _as_limit(self.max_steps_in_episode))


def _replace(self: DroneGatesParams, **changes) -> DroneGatesParams:
    """``dataclasses.replace`` that routes ``EnvParams`` field names into ``course``
    and keeps ``course.max_steps`` equal to ``max_steps_in_episode``."""
    top = {name: changes.pop(name) for name in ("max_steps_in_episode", "course") if name in changes}
    if "max_steps" in changes:
        if "max_steps_in_episode" in top and not np.array_equal(top["max_steps_in_episode"], changes["max_steps"]):
            raise ValueError(f"max_steps={changes['max_steps']} and max_steps_in_episode="
                             f"{top['max_steps_in_episode']} differ; they are the same limit, give one")
        top["max_steps_in_episode"] = changes["max_steps"]
    course = top.get("course", self.course)
    if changes:
        course = course.replace(**changes)
    limit = _as_limit(top.get("max_steps_in_episode", self.max_steps_in_episode))
    # NumPy stays NumPy (no device copy outside jit); a traced limit stays traced.
    course = course.replace(max_steps=np.float32(limit) if isinstance(limit, np.generic)
                            else jnp.asarray(limit, jnp.float32))
    return dataclasses.replace(self, max_steps_in_episode=limit, course=course)


# flax.struct.dataclass installs its own ``replace`` on the class it decorates;
# this one goes on afterwards (rejax's craftax adapter does the same).
DroneGatesParams.replace = _replace


def _course(params: DroneGatesParams) -> EnvParams:
    """The core params with the episode limit of the gymnax params (traced or not)."""
    return params.course.replace(max_steps=jnp.asarray(params.max_steps_in_episode, jnp.float32))


def _timeout_terminal(course: EnvParams) -> jax.Array:
    """Whether running out of time is a terminal failure (a timeout penalty) rather than a truncation."""
    return jnp.asarray(course.penalty_timeout) != 0.0


class DroneGatesGymnax(environment.Environment):
    """The moving-gate course as a gymnax ``Environment``.

    Observation: ``Box(-1e3, 1e3, (20,), float32)``, scaled to O(1) (see
    ``dronegates_jax.env.core.observation``). Action: ``Box(-1, 1, (3,), float32)``,
    velocity as a fraction of v_max per axis. Reward: eq. 6 (``dg.step``'s).
    ``info``: the core env's info (success, crashed, outcome (index into
    ``dg.OUTCOMES``), gates_passed, the reward terms, pred_error, ...) with
    ``terminated`` / ``truncated`` as mapped in the module docstring.

    ``course`` (an ``EnvParams``, default the paper's course) is what
    ``default_params`` holds; every call takes its params as an argument."""

    def __init__(self, course: EnvParams | None = None):
        super().__init__()
        self._course = (course if course is not None else EnvParams()).validate()

    @property
    def default_params(self) -> DroneGatesParams:
        limit = int(self._course.max_steps)
        return DroneGatesParams(max_steps_in_episode=limit, course=self._course)

    def reset_env(self, key: jax.Array, params: DroneGatesParams) -> tuple[jax.Array, DroneGatesState]:
        """A fresh episode, every gate re-drawn: (obs (20,) float32, state)."""
        obs, state = core.reset(key, _course(params))
        return obs, DroneGatesState(time=state.steps, core=state)

    def step_env(self, key: jax.Array, state: DroneGatesState, action: jax.Array, params: DroneGatesParams):
        """One core step of dt seconds: (obs (20,), state, reward (), done or
        terminated () bool, info). Never resets (gymnax's ``step`` does)."""
        course = _course(params)
        obs, new, reward, done, info = core.step(key, state.core, action, course)
        truncated = info["truncated"] & ~_timeout_terminal(course)
        terminated = done & ~truncated
        info = {**info, "terminated": terminated, "truncated": truncated}
        ended = terminated if STEP_RETURNS == 6 else done
        return obs, DroneGatesState(time=new.steps, core=new), reward, ended, info

    def is_truncated(self, state: DroneGatesState, params: DroneGatesParams) -> jax.Array:
        """The time limit, where it is a truncation (gymnax 1.x's ``step`` asks
        this after ``step_env``). The core's flag, not ``time >= limit``: an
        episode that succeeds or crashes on its last step is not truncated."""
        return state.core.truncated & ~_timeout_terminal(_course(params))

    def is_terminated(self, state: DroneGatesState, params: DroneGatesParams) -> jax.Array:
        """A natural end of the episode (see the module docstring)."""
        return state.core.done & ~self.is_truncated(state, params)

    def is_terminal(self, state: DroneGatesState, params: DroneGatesParams) -> jax.Array:
        """gymnax 0.0.9: any end, the time limit included; 1.x: ``is_terminated``."""
        return state.core.done if STEP_RETURNS == 5 else self.is_terminated(state, params)

    @property
    def name(self) -> str:
        return ENV_NAME

    @property
    def num_actions(self) -> int:
        return 3  # continuous: the action dimension, as gymnax's continuous envs report it

    def action_space(self, params: DroneGatesParams | None = None) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (3,), jnp.float32)

    def observation_space(self, params: DroneGatesParams | None = None) -> spaces.Box:
        return spaces.Box(-OBS_BOUND, OBS_BOUND, (core.OBS_SIZE,), jnp.float32)


def make_gymnax(scenario: str = "paper", **changes) -> tuple[DroneGatesGymnax, DroneGatesParams]:
    """(env, env_params) for a named course of ``dg.SCENARIOS`` with ``changes``
    (``EnvParams`` fields, or ``max_steps_in_episode``) applied on top, checked
    by ``EnvParams.validate()``.

        env, env_params = make_gymnax("intercept", meas_dropout=0.5, max_steps_in_episode=300)"""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; one of {sorted(SCENARIOS)}")
    base = DroneGatesParams(max_steps_in_episode=int(SCENARIOS[scenario].max_steps), course=SCENARIOS[scenario])
    params = base.replace(**changes)
    env = DroneGatesGymnax(params.course)
    return env, env.default_params
