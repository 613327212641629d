"""A scripted controller, for tests, baselines and figures: it reads only the
observation and steers at the predicted crossing point, slowing in x while the
lateral gap is large. With the default course it succeeds in nearly every
episode, so the course is solvable and a learned policy has a target to meet."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.env.core import CROSSING_OFFSET, GATES_PASSED, PACE, PACE_EARLY, full_step
from dronegates_jax.params import EnvParams


def steer_to_prediction(obs: jax.Array, params: EnvParams, gap_slow: float = 0.25) -> jax.Array:
    """Action (..., 3) in [-1, 1] for observation(s) (..., OBS_SIZE).

    Lateral: close the gap to the predicted crossing point at full speed.
    Forward: the observation's pace, so that the drone reaches the plane at the
    crossing time, when the gate is predicted to be there. With Algorithm 2's
    horizon (``horizon_mode="paper"``), which is no arrival time, full speed
    when the gap is under ``gap_slow`` m, otherwise slower (down to 20 %) in
    proportion to the gap, so the drone does not reach the plane before it has
    lined up."""
    box = jnp.asarray(params.box_size)
    offset = obs[..., CROSSING_OFFSET] * box / 2.0  # predicted crossing point - drone, m
    per_step = full_step(params)
    lateral = jnp.clip(offset[..., 1:] / per_step[1:], -1.0, 1.0)
    if params.horizon_mode == "paper":
        gap = jnp.linalg.norm(offset[..., 1:], axis=-1)
        forward = jnp.where(gap > gap_slow, jnp.clip(1.0 - gap, 0.2, 1.0), 1.0)
    else:
        # Reach the plane at the crossing time the observation gives (its
        # pace: the earliest step at which the predicted centre is within
        # reach), a little early; full speed once every gate is passed.
        forward = jnp.clip(PACE_EARLY * obs[..., PACE], 0.0, 1.0)
        forward = jnp.where(obs[..., GATES_PASSED] >= 1.0, 1.0, forward)
    return jnp.concatenate([forward[..., None], lateral], axis=-1)
