"""Gate motion patterns, pure: sample a course at reset, advance it one step.

Gates are rings with their axis along x at fixed ``gate_x``; they move in the
(y, z) plane and their centres stay in ``[r, box - r]`` on y and z (r = gate
radius), so a ring never leaves the box.

Every pattern is stored in units of the gate speed ``s = gate_speed *
gate_speed_mult`` and scaled at step time, so a multiplier changed between
steps (or vmapped over) takes effect without retracing. Each gate carries its
own seed for its random manoeuvre switches: the motion is a deterministic
function of the state, which is what lets the oracle observation roll it
forward exactly. Those draws use a counter-based integer hash (lowbias32 of
seed and switch count) rather than threefry: a key split per gate per step
cost more than the whole rest of the environment step, and the hash's
statistical quality is ample for picking manoeuvre targets.

Patterns (``params.PATTERNS``; peak speed s for every moving pattern):
0 static; 1 bounce: constant velocity, reflected at the bounds; 2 sinusoid
along a random direction; 3 circle; 4 manoeuvre: piecewise-constant
acceleration that switches at random times (the case the IMM's CA model is
for), bouncing off the bounds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dronegates_jax.env.fold import fold, remainder  # noqa: F401  (gates.fold / gates.remainder, re-exported)
from dronegates_jax.env.masked import masked_map
from dronegates_jax.params import PATTERNS, EnvParams

STATIC, BOUNCE, SINUSOID, CIRCLE, MANOEUVRE = range(len(PATTERNS))


@struct.dataclass
class GateState:
    """All gates of one course; leading axis G (number of gates).

    pattern (G,) int32; pos (G, 2) m, centre [y, z]; vel (G, 2) m/s, true
    velocity over the last step; anchor (G, 2) m, centre of a sinusoid or
    circle; unit (G, 2), bounce direction / sinusoid axis / manoeuvre velocity
    (all in units of s); accel (G, 2), manoeuvre acceleration in units of
    s per second; size (G,) m, sinusoid amplitude or circle radius; phase (G,)
    rad; spin (G,) +-1 circle sense; timer (G,) steps to the next manoeuvre
    switch; seed (G,) uint32 and count (G,) uint32, the manoeuvre draws'
    seed and the number of switches so far."""

    pattern: jax.Array
    pos: jax.Array
    vel: jax.Array
    anchor: jax.Array
    unit: jax.Array
    accel: jax.Array
    size: jax.Array
    phase: jax.Array
    spin: jax.Array
    timer: jax.Array
    seed: jax.Array
    count: jax.Array


def bounds(params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """Lowest and highest gate centre (2,) [y, z] that keeps the ring in the box."""
    r = params.gate_radius
    box_yz = jnp.asarray(params.box_size)[1:]
    return jnp.stack([r, r]), box_yz - r


def speed(params: EnvParams) -> jax.Array:
    """Gate speed s in m/s."""
    return params.gate_speed * params.gate_speed_mult


def _angle_vector(angle: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _in_disc(u_radius: jax.Array, u_angle: jax.Array) -> jax.Array:
    """Uniform point in the unit disc from two uniforms in [0, 1)."""
    return jnp.sqrt(u_radius) * _angle_vector(2 * jnp.pi * u_angle)


def _lowbias32(x: jax.Array) -> jax.Array:
    """Chris Wellons' lowbias32 integer hash (uint32 -> uint32)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _hash_uniforms(seed: jax.Array, count: jax.Array, n: int) -> jax.Array:
    """n uniforms in [0, 1) determined by (seed, count)."""
    base = _lowbias32(seed ^ _lowbias32(count * jnp.uint32(0x9E3779B9)))
    bits = _lowbias32(base + jnp.arange(n, dtype=jnp.uint32))
    return (bits >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


def _sample_one(key: jax.Array, params: EnvParams) -> GateState:
    # One threefry draw per gate: every random call is a full threefry in the
    # compiled program, and reset runs inside every auto-reset step.
    bits = jax.random.bits(key, (11,), jnp.uint32)
    u = (bits[:10] >> 8).astype(jnp.float32) * (1.0 / (1 << 24))  # uniforms in [0, 1)
    seed = bits[10]
    lo, hi = bounds(params)
    half = 0.5 * (hi - lo)
    cdf = jnp.cumsum(jnp.asarray(params.pattern_probs))
    pattern = jnp.minimum(jnp.sum(u[0] >= cdf[:-1]), len(PATTERNS) - 1).astype(jnp.int32)
    pos = lo + u[1:3] * (hi - lo)
    unit = _angle_vector(2 * jnp.pi * u[3])
    phase = 2 * jnp.pi * u[4]
    # Sinusoid: amplitude drawn in its range, shrunk so anchor +- amp*unit fits.
    amp_lo, amp_hi = params.sinusoid_amp[0], params.sinusoid_amp[1]
    amp_fit = jnp.min(half / jnp.maximum(jnp.abs(unit), 1e-6))
    amp = jnp.minimum(amp_lo + u[5] * (amp_hi - amp_lo), amp_fit)
    # Circle: radius drawn in its range, shrunk to fit the narrower axis.
    rad_lo, rad_hi = params.circle_radius[0], params.circle_radius[1]
    rad = jnp.minimum(rad_lo + u[5] * (rad_hi - rad_lo), jnp.min(half))
    size = jnp.where(pattern == SINUSOID, amp, jnp.where(pattern == CIRCLE, rad, 0.0))
    reach = jnp.where(pattern == SINUSOID, amp * jnp.abs(unit), size)  # (2,)
    anchor = lo + reach + u[6:8] * (hi - lo - 2 * reach)
    spin = jnp.where(u[8] < 0.5, 1.0, -1.0)
    orbit = jnp.where(pattern == SINUSOID, anchor + amp * jnp.sin(phase) * unit,
                      anchor + rad * _angle_vector(phase))
    pos = jnp.where((pattern == SINUSOID) | (pattern == CIRCLE), orbit, pos)
    gate = GateState(
        pattern=pattern, pos=pos, vel=jnp.zeros(2, jnp.float32), anchor=anchor,
        unit=jnp.where(pattern == MANOEUVRE, _in_disc(u[9], u[3]), unit),
        accel=jnp.zeros(2, jnp.float32), size=size, phase=phase, spin=spin, timer=jnp.zeros((), jnp.int32),
        seed=seed, count=jnp.zeros((), jnp.uint32))
    # The first manoeuvre segment is drawn now, so step() only ever continues.
    return _switch(gate, params)


def sample(key: jax.Array, params: EnvParams) -> GateState:
    """A fresh course: every gate's pattern and (y, z) re-drawn (Algorithm 1)."""
    keys = jax.random.split(key, params.num_gates)
    return jax.vmap(_sample_one, in_axes=(0, None))(keys, params)


def _switch(gate: GateState, params: EnvParams) -> GateState:
    """Starts a new manoeuvre segment where the timer has run out: a target
    velocity in the unit disc, reached by constant acceleration over a random
    number of steps, so speed never exceeds s."""
    due = (gate.pattern == MANOEUVRE) & (gate.timer <= 0)
    # Drawn only where due (~2 % of gates a step): the draw's sqrt, sin, cos
    # are library calls, paid per element evaluated.
    accel, n = masked_map(_segment_start, due, gate.seed, gate.count, params.manoeuvre_interval[0],
                          params.manoeuvre_interval[1], gate.unit, params.dt)
    return gate.replace(
        accel=jnp.where(due, accel, gate.accel),
        timer=jnp.where(due, n.astype(jnp.int32), gate.timer),
        count=gate.count + due.astype(jnp.uint32),
    )


def _reflect(pos, unit, accel, lo, hi):
    """Mirror a centre that left [lo, hi] back inside, flipping the motion on
    that axis (an elastic bounce)."""
    above, below = pos > hi, pos < lo
    pos = jnp.where(above, 2 * hi - pos, jnp.where(below, 2 * lo - pos, pos))
    flip = jnp.where(above | below, -1.0, 1.0)
    return jnp.clip(pos, lo, hi), unit * flip, accel * flip


def step_one(gate: GateState, params: EnvParams) -> GateState:
    """Advance one gate (unbatched leaves) by one time step."""
    lo, hi = bounds(params)
    s, dt = speed(params), params.dt
    # bounce / manoeuvre: integrate in units of s, then bounce.
    accel = jnp.where(gate.pattern == MANOEUVRE, gate.accel, 0.0)
    lin_pos = gate.pos + s * (gate.unit * dt + 0.5 * accel * dt**2)
    lin_unit = gate.unit + accel * dt
    lin_pos, lin_unit, lin_accel = _reflect(lin_pos, lin_unit, gate.accel, lo, hi)
    # sinusoid / circle: advance the phase so the peak speed is s.
    size = jnp.maximum(gate.size, 1e-6)
    phase = gate.phase + jnp.where(gate.pattern == CIRCLE, gate.spin, 1.0) * s * dt / size
    p = gate.pattern
    # sin and cos of the phase (library calls) only for the patterns that read them.
    sin_phase = masked_map(jnp.sin, (p == SINUSOID) | (p == CIRCLE), phase)
    cos_phase = masked_map(jnp.cos, p == CIRCLE, phase)
    sin_pos = gate.anchor + gate.size * sin_phase * gate.unit
    circ_pos = gate.anchor + gate.size * jnp.stack([cos_phase, sin_phase])
    pos = jnp.select([p == STATIC, (p == BOUNCE) | (p == MANOEUVRE), p == SINUSOID],
                     [gate.pos, lin_pos, sin_pos], circ_pos)
    pos = jnp.clip(pos, lo, hi)  # float round-off only; every pattern stays inside
    moving_lin = (p == BOUNCE) | (p == MANOEUVRE)
    gate = gate.replace(
        pos=pos, vel=(pos - gate.pos) / dt,
        unit=jnp.where(moving_lin, lin_unit, gate.unit),
        accel=jnp.where(p == MANOEUVRE, lin_accel, gate.accel),
        phase=jnp.where((p == SINUSOID) | (p == CIRCLE), phase, gate.phase),
        timer=gate.timer - (p == MANOEUVRE).astype(jnp.int32))
    return _switch(gate, params)


def step(gates: GateState, params: EnvParams) -> GateState:
    """Advance every gate by one time step ``params.dt``."""
    return jax.vmap(step_one, in_axes=(0, None))(gates, params)


def _segment_start(seed: jax.Array, count: jax.Array, n_lo: jax.Array, n_hi: jax.Array, unit: jax.Array,
                   dt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The acceleration (2,) (units of s per second) that takes the velocity
    ``unit`` (2,) to switch ``count``'s target over its length n, and n (steps).
    The division is inside the masked function, with the draw it divides:
    XLA rounds it differently where its operands come from another loop."""
    n, target = _segment(seed, count, n_lo, n_hi)
    return (target - unit) / (n * dt), n


def _segment(seed: jax.Array, count: jax.Array, n_lo: jax.Array, n_hi: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The segment ``_switch`` starts at switch number ``count``: its length n
    (steps, float, in the manoeuvre interval [n_lo, n_hi]) and its target
    velocity (2,) in units of s."""
    u = _hash_uniforms(seed, count, 3)
    n = jnp.clip(jnp.floor(n_lo + u[0] * (n_hi - n_lo + 1.0)), n_lo, n_hi)
    return n, _in_disc(u[1], u[2])


ROLLOUT_DRAWS = 8
"""Manoeuvre segments ``rollout_position`` draws ahead at a time (a batch of
gates draws again, all together, only where one of them runs out)."""


def rollout_position(gate: GateState, k: jax.Array, params: EnvParams, k_max: int | None = None) -> jax.Array:
    """True centre (2,) of one gate after k more steps (k traced, ``k_max``
    caps it): bitwise ``step_one`` applied k times, without its cost per step.

    Only the position is carried: a sinusoid's or circle's position k steps on
    depends on its phase alone, so the loop adds the phase increment k times
    and takes sin / cos once at the end; bounce and manoeuvre integrate and
    reflect step by step (a few flops); the manoeuvre's random segments
    (hash, sqrt, sin, cos each) are drawn ROLLOUT_DRAWS at a time before the
    steps that use them, not at every step."""
    lo, hi = bounds(params)
    s, dt = speed(params), params.dt
    k = jnp.asarray(k, jnp.int32)
    if k_max is not None:
        k = jnp.minimum(k, k_max)
    p = gate.pattern
    man = p == MANOEUVRE
    moving_lin = (p == BOUNCE) | man
    size = jnp.maximum(gate.size, 1e-6)
    dphase = jnp.where(p == CIRCLE, gate.spin, 1.0) * s * dt / size
    js = jnp.arange(ROLLOUT_DRAWS, dtype=jnp.uint32)

    def lin_step(c, n, target):
        """One step of step_one's bounce / manoeuvre branch and its switch."""
        i, pos, unit, accel, phase, timer, count = c
        a = jnp.where(man, accel, 0.0)
        lin_pos = pos + s * (unit * dt + 0.5 * a * dt**2)
        lin_unit = unit + a * dt
        lin_pos, lin_unit, lin_accel = _reflect(lin_pos, lin_unit, accel, lo, hi)
        pos = jnp.where(moving_lin, jnp.clip(lin_pos, lo, hi), pos)
        unit = jnp.where(moving_lin, lin_unit, unit)
        accel = jnp.where(man, lin_accel, accel)
        timer = timer - man.astype(jnp.int32)
        due = man & (timer <= 0)
        accel = jnp.where(due, (target - unit) / (n * params.dt), accel)
        timer = jnp.where(due, n.astype(jnp.int32), timer)
        return i + 1, pos, unit, accel, phase + dphase, timer, count + due.astype(jnp.uint32)

    def chunk(c):
        count0 = c[6]
        ns, targets = jax.vmap(_segment, in_axes=(None, 0, None, None))(
            gate.seed, count0 + js, params.manoeuvre_interval[0], params.manoeuvre_interval[1])  # (J,), (J, 2)

        def more(c):
            i, timer, count = c[0], c[5], c[6]
            need = man & (timer - 1 <= 0)  # the next step switches
            return (i < k) & ~(need & (count - count0 >= ROLLOUT_DRAWS))

        def body(c):
            j = jnp.minimum(c[6] - count0, ROLLOUT_DRAWS - 1).astype(jnp.int32)
            return lin_step(c, ns[j], targets[j])

        return jax.lax.while_loop(more, body, c)

    init = (jnp.zeros((), jnp.int32), gate.pos, gate.unit, gate.accel, gate.phase, gate.timer, gate.count)
    _, lin_pos, _, _, phase, _, _ = jax.lax.while_loop(lambda c: c[0] < k, chunk, init)
    sin_pos = gate.anchor + gate.size * jnp.sin(phase) * gate.unit
    circ_pos = gate.anchor + gate.size * _angle_vector(phase)
    pos = jnp.select([p == STATIC, moving_lin, p == SINUSOID], [gate.pos, lin_pos, sin_pos], circ_pos)
    return jnp.where(k > 0, jnp.clip(pos, lo, hi), gate.pos)
