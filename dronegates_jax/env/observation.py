"""The observation (eq. 16 plus progress): a float32 vector (OBS_SIZE,) of
O(1) values, one slot per name of ``constants.OBS_SLOTS``, from the state and
the crossing prediction (``crossing.crossing_prediction``'s pred, k).

Positions map the box [0, box] to [-1, 1]; offsets are 2 * m / box. Also
here: ``lateral_shortfall``, the slot that says whether full speed can still
line the gate up, and ``PACE_EARLY``, what a flyer that follows the PACE
slot multiplies it by.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.constants import (
    AVERAGE_SPEED, CROSSING_OFFSET, GATE, GATE_DISTANCE, GATE_VELOCITY, GATES_PASSED, HORIZON, LATERAL_SHORTFALL,
    OBS_SIZE, PACE, POSITION, PREDICTED_GATE, STEPS)
from dronegates_jax.env import target as target_lib
from dronegates_jax.env.types import EnvState
from dronegates_jax.params import EnvParams

PACE_EARLY = 1.02
"""What flying at the pace multiplies it by (the scripted flyer, the aim prior):
2 % early, so that float round-off does not leave the drone a hair short of
the plane at the crossing time."""


def lateral_shortfall(offset: jax.Array, params: EnvParams) -> jax.Array:
    """How far (m) the drone would miss the ring flying at full speed on every
    axis: the lateral gap to ``offset`` (3,) m (crossing point - drone) minus
    the ring's radius and the lateral distance full lateral speed covers before
    full x speed reaches the gate's plane; 0 when the gate can be lined up
    without slowing down."""
    v = params.v_max  # the ratio of lateral to x speed, whatever the speed multiplier
    reach = jnp.maximum(offset[0], 0.0) * jnp.minimum(v[1], v[2]) / v[0]
    return jnp.maximum(jnp.linalg.norm(offset[1:]) - params.gate_radius - reach, 0.0)


def observation(state: EnvState, params: EnvParams, pred: jax.Array, k: jax.Array) -> jax.Array:
    """Eq. 16 plus progress, scaled to O(1), shape (OBS_SIZE,), by slot:

    POSITION drone position, GATE active gate centre (measured), both mapped
    from [0, box] to [-1, 1]; GATE_DISTANCE distance to the gate / box x;
    AVERAGE_SPEED average speed / |v_max| (nominal); GATE_VELOCITY gate
    velocity (finite difference of measurements) / nominal gate speed;
    PREDICTED_GATE predicted gate centre ``pred`` (y, z) at the crossing time,
    mapped like positions; CROSSING_OFFSET predicted crossing point minus
    drone position / box; HORIZON k / max_horizon; GATES_PASSED gates passed
    / number of gates; STEPS steps / max_steps; LATERAL_SHORTFALL how far full
    speed would miss the ring at the predicted crossing point
    (``lateral_shortfall``) / box y; PACE x distance to the plane / (k x full
    x speed a step), clipped to [0, 1] (the x action that reaches the plane at
    the crossing time k). After the last gate the "gate" is the point
    straight ahead on x = end_x."""
    box = params.box_size
    scale = lambda p: 2.0 * p / box - 1.0  # noqa: E731
    target = target_lib.target(state, params, true=False)
    done_all = state.gates_passed >= params.num_gates
    pred3 = jnp.concatenate([target[:1], pred])
    avg = state.path_length / jnp.maximum(state.steps, 1) / params.dt
    gate_vel = jnp.where(done_all, 0.0, state.meas_vel)
    per_step_x = target_lib.full_step(params)[0]
    return _by_slot([
        (POSITION, scale(state.pos)), (GATE, scale(target)),
        (GATE_DISTANCE, (jnp.linalg.norm(target - state.pos) / box[0])[None]),
        (AVERAGE_SPEED, (avg / jnp.linalg.norm(params.v_max))[None]),
        (GATE_VELOCITY, gate_vel / jnp.maximum(params.gate_speed, 1e-3)),
        (PREDICTED_GATE, scale(pred3)[1:]),
        (CROSSING_OFFSET, 2.0 * (pred3 - state.pos) / box),
        (HORIZON, (k / params.max_horizon)[None]),
        (GATES_PASSED, (state.gates_passed / params.num_gates)[None]),
        (STEPS, (state.steps / params.max_steps)[None]),
        (LATERAL_SHORTFALL, (lateral_shortfall(pred3 - state.pos, params) / box[1])[None]),
        (PACE, jnp.clip((pred3[0] - state.pos[0]) / (jnp.maximum(k, 1.0) * per_step_x), 0.0, 1.0)[None]),
    ])


def _by_slot(parts: list[tuple[slice | int, jax.Array]]) -> jax.Array:
    """The float32 observation from (slot, value) pairs listed in slot order:
    one concatenation; checks, while tracing, that each value fills its slot
    exactly and the whole fills OBS_SIZE."""
    flat, start = [], 0
    for slot, value in parts:
        value = jnp.asarray(value, jnp.float32).reshape(-1)
        first, stop = (slot.start, slot.stop) if isinstance(slot, slice) else (slot, slot + 1)
        if (first, stop) != (start, start + value.shape[0]):
            raise ValueError(f"observation part of size {value.shape[0]} at {start} does not fill slot {slot}")
        flat.append(value)
        start = stop
    if start != OBS_SIZE:
        raise ValueError(f"observation parts fill {start} of {OBS_SIZE} slots")
    return jnp.concatenate(flat)
