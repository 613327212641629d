"""Folding positions back into a box, exactly: ``fold`` maps a point that left
[lo, hi] to where elastic bounces off the edges would put it (a triangle
wave), and ``remainder`` is the bitwise ``jnp.mod`` it is built on.

Shapes: positions (..., 2) m [y, z], bounds lo, hi (2,) m. The env folds
every predicted gate centre this way, since a gate never leaves [lo, hi] and
bounces off its edges.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_SPLIT = 4097.0  # 2^12 + 1: Veltkamp's constant, splits a float32 into two halves of <= 12 bits


def remainder(x: jax.Array, y: jax.Array) -> jax.Array:
    """``jnp.mod(x, y)`` for y > 0 and |x / y| < 2^12, bitwise (but for the
    sign of a zero), without a library call: XLA:CPU lowers ``jnp.mod`` to one
    scalar ``fmodf`` call per element, this to a few vector instructions.

    ``jnp.mod`` is fmod's exact r = x - trunc(x / y) y, moved up by y (one
    rounding) where negative: in both cases the exact x - f y rounded once,
    f = floor of the exact quotient. n = floor(fl(x / y)) is f or f + 1
    (rounding never crosses the representable f downwards). y = yh + yl
    (Veltkamp: <= 12 significant bits each), so n yh and n yl are exact for
    |n| < 2^12, x - n yh is exact (Sterbenz; n = -1, where it need not be, is
    taken directly as x + y) and the second subtraction rounds the exact
    x - n y once. Where n = f + 1 that is the tiny negative x - n y, exact,
    and adding y gives x - f y rounded once, as fmod then the move do. A
    power-of-two span (the default course) has yl = 0."""
    c = _SPLIT * y
    yh = c - (c - y)
    yl = y - yh
    n = jnp.floor(x / y)
    r = (x - n * yh) - n * yl
    r = jnp.where(n == -1.0, x + y, r)
    return jnp.where(r < 0, r + y, r)


def fold(p: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Folds positions p (..., 2) back into [lo, hi] as elastic bounces at its
    edges would (a triangle wave); p inside is unchanged."""
    span = hi - lo
    u = remainder(p - lo, 2.0 * span)
    return lo + span - jnp.abs(u - span)
