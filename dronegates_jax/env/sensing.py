"""The sensor and the gate filter: noisy measurements of the active gate's
centre that may drop out (``measure``), the filter each observation mode asks
for (``filter_config``), and one step's sense-and-filter update (``sense``).

Measurements are (2,) m [y, z]; a dropped one leaves the last valid one in
place and ages it. A newly active gate is always seen and restarts the filter
(the deliberately poor initialisation of section 2.4).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env.types import EnvState
from dronegates_jax.filters import imm
from dronegates_jax.params import EnvParams


def filter_config(params: EnvParams) -> imm.IMMConfig | None:
    """The gate filter the observation mode asks for (None for none / oracle).
    Its measurement std is floored at 1 mm so that a noiseless sensor keeps the
    innovation covariance positive definite."""
    common = dict(meas_std=jnp.maximum(params.meas_noise_std, 1e-3),
                  init_std=params.imm_init_std, dt=params.dt, bounds=gates_lib.bounds(params),
                  prediction=params.imm_prediction)
    if params.obs_mode == "imm":
        M = len(params.imm_models)
        return imm.IMMConfig(transition=params.imm_transition, init_mode_probs=jnp.full(M, 1.0 / M, jnp.float32),
                             process_noise=params.imm_q, rates=params.imm_rates, models=tuple(params.imm_models),
                             **common)
    if params.obs_mode == "cv":
        return imm.IMMConfig.cv_only(q=params.cv_q, **common)
    return None


def measure(key: jax.Array, centre: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """Noisy measurement (2,) of a gate centre and whether it arrived."""
    # One draw of three uniforms (Box-Muller for the noise, one for dropout):
    # splitting the key first would double the cost of the step's RNG.
    u = jax.random.uniform(key, (3,), centre.dtype, minval=jnp.finfo(centre.dtype).tiny)
    radius = jnp.sqrt(-2.0 * jnp.log(u[0]))
    noise = radius * jnp.stack([jnp.cos(2 * jnp.pi * u[1]), jnp.sin(2 * jnp.pi * u[1])])
    return centre + params.meas_noise_std * noise, u[2] >= params.meas_dropout


class Sensed(NamedTuple):
    """The ``EnvState`` fields a step's sensing sets: meas (2,) m, meas_age
    steps, meas_vel (2,) m/s, filt (``imm.IMMState`` or None)."""

    meas: jax.Array
    meas_age: jax.Array
    meas_vel: jax.Array
    filt: imm.IMMState | None


def sense(key: jax.Array, state: EnvState, course: gates_lib.GateState, gates_passed: jax.Array,
          passed: jax.Array, params: EnvParams) -> Sensed:
    """Measures the gate active after the move (``course`` moved, ``gates_passed``
    counted, ``passed`` this step) and runs the filter on it: a new gate is
    always seen and restarts the filter; otherwise a dropped measurement is a
    predict-only filter step and keeps the last one, one step older. meas_vel
    is the finite difference of the last two valid measurements (0 at a new gate)."""
    new_idx = jnp.minimum(gates_passed, params.num_gates - 1)
    z, valid = measure(key, course.pos[new_idx], params)
    valid = valid | passed
    age = jnp.where(passed, 1.0, state.meas_age)
    meas_vel = jnp.where(passed, 0.0, jnp.where(valid, (z - state.meas) / (age * params.dt), state.meas_vel))
    filt = state.filt
    if filt is not None:
        cfg = filter_config(params)
        filt = jax.tree.map(lambda a, b: jnp.where(passed, a, b), imm.init(z, cfg),
                            imm.step(filt, z, cfg, valid))
    return Sensed(meas=jnp.where(valid, z, state.meas), meas_age=jnp.where(valid, 1.0, state.meas_age + 1.0),
                  meas_vel=meas_vel, filt=filt)
