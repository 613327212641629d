"""Geometry checks of section 2.1: inside the box, and gate passage.

Gate passage is a swept test on the segment the drone flew during one step,
not on the sampled positions alone: at 3x speed a 1 s step moves 0.45 m, more
than a gate is deep, so a point test would let the drone tunnel through.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def is_inside_boundaries(pos: jax.Array, box_size: jax.Array) -> jax.Array:
    """True where every coordinate of pos (..., 3) lies in [0, box_size] (m), bounds included."""
    return jnp.all((pos >= 0.0) & (pos <= box_size), axis=-1)


def gate_crossing(p0: jax.Array, p1: jax.Array, g0: jax.Array, g1: jax.Array,
                  gate_x: jax.Array, radius: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Swept passage test of one step against one ring.

    p0, p1 (3,): drone position (m) at the start and end of the step; g0, g1
    (2,): ring centre [y, z] (m) at the start and end of the step; gate_x: the
    ring's plane x = gate_x; radius (m).

    The drone crosses the plane (forwards) when p0.x < gate_x <= p1.x. Both the
    drone and the ring are taken to move linearly during the step, so at the
    crossing fraction s = (gate_x - p0.x) / (p1.x - p0.x) the drone is at
    p0 + s (p1 - p0) and the centre at g0 + s (g1 - g0).

    Returns (crossed, passed): crossed the plane this step, and did so within
    the ring (distance to the centre <= radius). crossed & ~passed is a hit.
    """
    dx = p1[0] - p0[0]
    crossed = (p0[0] < gate_x) & (gate_x <= p1[0])
    s = jnp.where(crossed, (gate_x - p0[0]) / jnp.where(crossed, dx, 1.0), 0.0)
    at = p0[1:] + s * (p1[1:] - p0[1:])
    centre = g0 + s * (g1 - g0)
    passed = crossed & (jnp.sum((at - centre) ** 2) <= radius**2)
    return crossed, passed
