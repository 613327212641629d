"""Trajectory analysis (section 2.1): smoothness and feasibility of a flown path.

The drone's commanded velocity changes at each step, so a path's acceleration
is the finite difference of velocity and its jerk the difference of
acceleration. A path is feasible when its peak acceleration stays within
``max_accel`` (m/s^2) and its RMS jerk within ``max_jerk_rms`` (m/s^3).

The same update serves both uses: ``update`` runs online inside the
environment (one step at a time), ``analyse`` over a recorded path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class PathStats:
    """Running smoothness statistics of one path.

    vel (3,) m/s and accel (3,) m/s^2 of the last step; peak_accel m/s^2;
    jerk_sq_sum (m/s^3)^2 summed; count, number of steps seen."""

    vel: jax.Array
    accel: jax.Array
    peak_accel: jax.Array
    jerk_sq_sum: jax.Array
    count: jax.Array

    @classmethod
    def zero(cls, dtype=jnp.float32) -> "PathStats":
        """A path starting at rest (hovering)."""
        z3 = jnp.zeros(3, dtype)
        z = jnp.zeros((), dtype)
        return cls(vel=z3, accel=z3, peak_accel=z, jerk_sq_sum=z, count=z)


def update(stats: PathStats, vel: jax.Array, dt: jax.Array) -> PathStats:
    """Adds one step flown at velocity vel (3,) m/s for dt s."""
    accel = (vel - stats.vel) / dt
    jerk = (accel - stats.accel) / dt
    return PathStats(
        vel=vel, accel=accel,
        peak_accel=jnp.maximum(stats.peak_accel, jnp.linalg.norm(accel)),
        jerk_sq_sum=stats.jerk_sq_sum + jnp.sum(jerk * jerk),
        count=stats.count + 1.0,
    )


def rms_jerk(stats: PathStats) -> jax.Array:
    return jnp.sqrt(stats.jerk_sq_sum / jnp.maximum(stats.count, 1.0))


def is_feasible(stats: PathStats, max_accel: jax.Array, max_jerk_rms: jax.Array) -> jax.Array:
    return (stats.peak_accel <= max_accel) & (rms_jerk(stats) <= max_jerk_rms)


def analyse(positions: jax.Array, dt: jax.Array, mask: jax.Array | None = None,
            max_accel: jax.Array = 0.25, max_jerk_rms: jax.Array = 0.2) -> dict[str, jax.Array]:
    """Smoothness of a recorded path from rest.

    positions (T+1, 3) m: the start and the position after each step; mask (T,)
    bool, steps that count (e.g. before the episode ended). Returns peak_accel
    (m/s^2), rms_jerk (m/s^3), feasible, path_length (m)."""
    positions = jnp.asarray(positions)
    vels = jnp.diff(positions, axis=0) / dt
    if mask is None:
        mask = jnp.ones(vels.shape[0], bool)

    def body(stats, inp):
        vel, m = inp
        new = update(stats, vel, dt)
        return jax.tree.map(lambda a, b: jnp.where(m, a, b), new, stats), None

    stats, _ = jax.lax.scan(body, PathStats.zero(vels.dtype), (vels, mask))
    steps = jnp.linalg.norm(jnp.diff(positions, axis=0), axis=-1)
    return {
        "peak_accel": stats.peak_accel,
        "rms_jerk": rms_jerk(stats),
        "feasible": is_feasible(stats, max_accel, max_jerk_rms),
        "path_length": jnp.sum(jnp.where(mask, steps, 0.0)),
    }
