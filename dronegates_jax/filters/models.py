"""The IMM's motion models, per axis: transition and process-noise matrices.

State vector (all models): ``x = [y, z, vy, vz, ay, az]`` in m, m/s, m/s^2.
Every model acts on each axis alike: ``F = F3 kron I2`` with a 3x3 ``F3`` over
(position, velocity, acceleration) of one axis, so the models are written as
``F3(t)``, the exact transition over ``t`` seconds. Models (``MODELS``):

- ``cv``: constant velocity; the acceleration rows are zeroed, so mixing with
  the 3rd-order models is defined (filterpy's advice). The paper's pair, with ``ca``.
- ``ca``: constant acceleration (eq. 12-13) with ``rate`` 0 (the paper's);
  with ``rate`` > 0 (1/s) a manoeuvre that fades: the acceleration relaxes as
  exp(-rate t) and the velocity it built relaxes with it (dv/dt = a - rate v,
  da/dt = -rate a), so over a long horizon a target that keeps changing
  direction is not extrapolated as far as CA would.
- ``harmonic``: motion about a fixed centre at angular rate ``rate`` (rad/s),
  acceleration = -rate^2 (position - centre), i.e. d(acc)/dt = -rate^2 velocity:
  a circle or a sinusoid, with the centre implied by the state
  (position + acceleration / rate^2).

Process noise: Q = q g g' per axis (``noise_gain``). The plain matrices
(``model_matrices``) are what the tests hand to filterpy; the filter itself
applies ``F3`` block-wise (``kalman.apply_F``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.params import FILTER_MODELS

MODELS = FILTER_MODELS
DIM_X, DIM_Z = 6, 2
_RATE_FLOOR = 1e-4  # 1/s or rad/s: the closed forms below divide by the rate


def f3(kind: str, rate: jax.Array, t: jax.Array) -> list[list]:
    """The 3x3 per-axis transition F3 of one model over t seconds (t, rate may
    be traced), as nested lists whose structural zeros and ones are Python
    numbers (so that products with them vanish from the program): exp(A t)
    for the model's generator A (the tests compare with expm).
    F3(t1) F3(t2) = F3(t1 + t2) for every model but cv at t = 0 (its
    acceleration row is zero, not one), so k steps are F3(k dt)."""
    t = jnp.asarray(t)
    if kind == "cv":  # y += t vy; acceleration forgotten (rows zeroed)
        return [[1.0, t, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]
    r = jnp.asarray(rate, t.dtype)
    x = r * t
    if kind == "ca":  # dv/dt = a - rate v, da/dt = -rate a; rate 0: eq. 12-13 exactly
        # Where x is small the series (float32 would cancel); elsewhere the
        # closed form, fed safe values where it is not used (no NaN gradients).
        tiny = jnp.abs(x) < 1e-2
        xs, rs = jnp.where(tiny, 1.0, x), jnp.where(tiny, 1.0, r)
        decay = jnp.exp(-x)
        pv = jnp.where(tiny, t * (1.0 - 0.5 * x + x * x / 6.0), -jnp.expm1(-xs) / rs)
        pa = jnp.where(tiny, t * t * (0.5 - x / 3.0 + x * x / 8.0),  # (1 - e^-x (1 + x)) / r^2
                       (-jnp.expm1(-xs) - xs * jnp.exp(-xs)) / (rs * rs))
        return [[1.0, pv, pa], [0.0, decay, t * decay], [0.0, 0.0, decay]]
    if kind == "harmonic":  # d(acc)/dt = -rate^2 vel: about the centre pos + acc / rate^2
        r = jnp.maximum(r, _RATE_FLOOR)
        x = r * t
        c, sn = jnp.cos(x), jnp.sin(x)
        half = jnp.sin(0.5 * x)
        return [[1.0, sn / r, 2.0 * half * half / (r * r)], [0.0, c, sn / r], [0.0, -r * sn, c]]
    raise ValueError(f"unknown IMM model {kind!r}; use one of {MODELS}")


def noise_gain(kind: str, t: jax.Array) -> list:
    """g of Q = q g g' per axis (Bar-Shalom's discrete white-noise models, as
    filterpy's ``Q_discrete_white_noise``): cv, a piecewise-constant acceleration
    of variance q (m/s^2)^2; the third-order models, a piecewise-constant
    acceleration increment of variance q (m/s^2)^2 per step."""
    return [0.5 * t * t, t, 0.0] if kind == "cv" else [0.5 * t * t, t, 1.0]


def as_matrix(rows, dtype) -> jax.Array:
    """Nested lists of numbers and arrays (``f3``'s) -> one array of ``dtype``."""
    return jnp.stack([jnp.stack([jnp.asarray(v, dtype) for v in row]) for row in rows])


def transition_matrix(kind: str, rate: jax.Array, dt: jax.Array) -> jax.Array:
    """F (6, 6) of one model for a step of ``dt`` seconds."""
    dt = jnp.asarray(dt)
    return jnp.kron(as_matrix(f3(kind, rate, dt), dt.dtype), jnp.eye(2, dtype=dt.dtype))


def process_noise(kind: str, q: jax.Array, dt: jax.Array) -> jax.Array:
    """Q (6, 6) of one model: q * g g' per axis (see ``noise_gain``)."""
    dt = jnp.asarray(dt)
    g = jnp.stack([jnp.asarray(v, dt.dtype) for v in noise_gain(kind, dt)])
    return jnp.kron(q * jnp.outer(g, g), jnp.eye(2, dtype=dt.dtype))


def model_matrices(cfg) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """F (M, 6, 6), Q (M, 6, 6), H (2, 6), R (2, 2) for an ``imm.IMMConfig``'s
    models (its ``models``, ``rate(i)``, ``process_noise``, ``dt``, ``meas_std``)."""
    dt = jnp.asarray(cfg.dt)
    F = jnp.stack([transition_matrix(k, cfg.rate(i), dt) for i, k in enumerate(cfg.models)])
    Q = jnp.stack([process_noise(k, cfg.process_noise[i], dt) for i, k in enumerate(cfg.models)])
    H = jnp.eye(DIM_Z, DIM_X, dtype=F.dtype)
    R = jnp.asarray(cfg.meas_std, F.dtype) ** 2 * jnp.eye(DIM_Z, dtype=F.dtype)
    return F, Q, H, R
