"""What the drone chases and how fast it can chase it: ``target``, the point
(3,) m it is headed for (the active gate's centre, true or as measured, or,
after the last gate, the point straight ahead on x = end_x), and
``full_step``, the distance (3,) m one step at full speed covers per axis.

The crossing-time search, the observation and the reward all start from these two.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.env.types import EnvState
from dronegates_jax.params import EnvParams


def target(state: EnvState, params: EnvParams, true: bool) -> jax.Array:
    """Where the drone is headed (3,) m: the active gate's centre (true or as
    measured), or, after the last gate, the point straight ahead on x = end_x."""
    idx = jnp.minimum(state.gates_passed, params.num_gates - 1)
    yz = state.gates.pos[idx] if true else state.meas
    gate = jnp.concatenate([params.gate_x[idx][None], yz])
    end = jnp.concatenate([params.end_x[None], state.pos[1:]])
    return jnp.where(state.gates_passed >= params.num_gates, end, gate)


def full_step(params: EnvParams) -> jax.Array:
    """Distance (3,) m the drone covers in one step at full speed on each axis."""
    return jnp.asarray(params.v_max) * params.drone_speed_mult * params.dt
