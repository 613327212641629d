"""Gymnasium wrapper: one episode of the course, NumPy in and out.

    import gymnasium as gym
    import dronegates_jax.wrappers.gym_env  # registers DroneGates-v0
    env = gym.make("DroneGates-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Each call runs the jitted core reset/step (one compile per EnvParams shape,
reused across instances). The time limit is the core env's ``max_steps``, so
``truncated`` comes from the env itself, not a TimeLimit wrapper.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import numpy as np
from gymnasium import spaces

from dronegates_jax.env import core
from dronegates_jax.params import EnvParams

ENV_ID = "DroneGates-v0"
OBS_BOUND = 1e3
_reset = jax.jit(core.reset)
_step = jax.jit(core.step)


class DroneGatesGymEnv(gym.Env):
    """The moving-gate course as a ``gymnasium.Env``.

    Observation: Box(-1e3, 1e3, (20,), float32), scaled to O(1) (see
    ``dronegates_jax.env.core.observation``). Action: Box(-1, 1, (3,), float32),
    velocity as a fraction of v_max per axis. ``info`` holds the core env's
    info (success, crashed, gates_passed, the reward terms, pred_error, ...)
    as Python scalars."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, params: EnvParams | None = None, render_mode: str | None = None, **overrides):
        params = params or EnvParams()
        if overrides:
            params = params.replace(**overrides)
        self.params = params.validate()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported; use 'rgb_array' or None")
        self.render_mode = render_mode
        # Values are O(1) (velocities scale with the speed multipliers); the
        # bound only needs to be finite and never reached.
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (core.OBS_SIZE,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._state = None
        self._key = None

    def _next_key(self):
        self._key, sub = jax.random.split(self._key)
        return sub

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        obs, self._state = _reset(self._next_key(), self.params)
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32).reshape(3)
        obs, self._state, reward, done, info = _step(self._next_key(), self._state, action, self.params)
        info = {k: np.asarray(v).item() for k, v in info.items()}
        return (np.asarray(obs, np.float32), float(reward), bool(info["terminated"]), bool(info["truncated"]),
                info)

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        # matplotlib loads only when a frame is drawn, not with the env
        from dronegates_jax.viz.plots import render_state

        return render_state(self._state, self.params)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="dronegates_jax.wrappers.gym_env:DroneGatesGymEnv")
