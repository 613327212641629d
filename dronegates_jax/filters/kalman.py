"""Kalman kernels of one model, pure, in the style of dynamax's: ``predict``,
``condition_on`` a position measurement (a closed-form 2x2 Cholesky solve and
the Joseph-form, symmetrised covariance), ``log_likelihood``, and ``reflect``
(a prior bounced back into the box).

Shapes: a mean m (6,) = [y, z, vy, vz, ay, az] (m, m/s, m/s^2), a covariance
P (6, 6), a measurement z (2,) m of the position [y, z], its noise R (2, 2);
``F3`` is a model's per-axis transition as ``models.f3`` gives it (nested
lists, F = F3 kron I2).

Written with slices and broadcast products rather than ``@``: under vmap a
batch of tiny matmuls, Choleskys and triangular solves is dispatched one
matrix at a time on the CPU, while these forms fuse into a few vectorised
loops. ``models.model_matrices`` gives the same operators as plain matrices;
the tests check one against the other via filterpy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.filters.models import DIM_Z


def symmetrize(P: jax.Array) -> jax.Array:
    """(P + P') / 2 over the last two axes."""
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def symmetrize_pairs(P: jax.Array) -> jax.Array:
    """``symmetrize``'s values (bitwise: a float sum commutes), each pair
    (i, j), (j, i) summed once and mirrored: n (n + 1) / 2 sums of (..., n, n)
    instead of n^2."""
    n = P.shape[-1]
    upper = [0.5 * (P[..., i, i:] + P[..., i:, i]) for i in range(n)]  # row i from its diagonal on
    rows = [jnp.concatenate([upper[j][..., i - j:i - j + 1] for j in range(i)] + [upper[i]], axis=-1)
            for i in range(n)]
    return jnp.stack(rows, axis=-2)


def apply_F(X: jax.Array, F3: list[list], axis: int) -> jax.Array:
    """F X along ``axis`` (of size 2 len(F3[0])) without forming F: F = F3 kron
    I2 acts on the (position, velocity[, acceleration]) blocks of two entries
    each (F3 may be a leading square block of a model's, see ``leading_block``)."""
    blocks = [jax.lax.slice_in_dim(X, 2 * i, 2 * i + 2, axis=axis) for i in range(len(F3[0]))]
    parts = []
    for row in F3:
        terms = [b if isinstance(f, float) and f == 1.0 else f * b
                 for f, b in zip(row, blocks) if not (isinstance(f, float) and f == 0.0)]
        parts.append(sum(terms[1:], terms[0]) if terms else jnp.zeros_like(blocks[0]))
    return jnp.concatenate(parts, axis=axis)


def predict(m: jax.Array, P: jax.Array, F3: list[list], Q: jax.Array):
    """One model's prior F m, F P F' + Q: (6,), (6, 6)."""
    FP = apply_F(P, F3, axis=-2)
    return apply_F(m, F3, axis=-1), symmetrize(apply_F(FP, F3, axis=-1) + Q)


def reflect(m: jax.Array, P: jax.Array, lo: jax.Array, hi: jax.Array):
    """A prior (6,), (6, 6) whose position left [lo, hi] reflected back, as an
    elastic bounce does to the target: position mirrored, velocity and
    acceleration of that axis negated; the covariance through the same sign
    flips (the reflection's Jacobian), so it stays what it was inside."""
    pos = m[:DIM_Z]
    above, below = pos > hi, pos < lo
    flip = jnp.where(above | below, -1.0, 1.0).astype(m.dtype)  # (2,)
    pos = jnp.where(above, 2.0 * hi - pos, jnp.where(below, 2.0 * lo - pos, pos))
    sign = jnp.tile(flip, m.shape[-1] // DIM_Z)  # (6,) or (4,): [y, z] of each block
    m = jnp.concatenate([pos, m[DIM_Z:] * sign[DIM_Z:]])
    return m, P * sign[:, None] * sign[None, :]


def leading_block(F3: list[list]) -> list[list]:
    """The leading square block of F3 a model's predict and update need: all
    of it, or its first two rows and columns where the last row and column
    are structural zeros (cv forgets the acceleration). That block's mean and
    covariance are then exactly zero after the predict, so the filter can run
    on the others alone and put the zeros back (the same numbers: the dropped
    terms are products with those zeros)."""
    zero = lambda f: isinstance(f, float) and f == 0.0  # noqa: E731
    if all(zero(f) for f in F3[2]) and all(zero(row[2]) for row in F3):
        return [row[:2] for row in F3[:2]]
    return F3


def cholesky2(S: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Lower Cholesky factor [[l11, 0], [l21, l22]] of a 2x2 SPD matrix."""
    l11 = jnp.sqrt(S[..., 0, 0])
    l21 = S[..., 1, 0] / l11
    l22 = jnp.sqrt(S[..., 1, 1] - l21 * l21)
    return l11, l21, l22


def forward2(L, b: jax.Array) -> jax.Array:
    """Solve L w = b for b (2, ...)."""
    l11, l21, l22 = L
    w0 = b[0] / l11
    return jnp.stack([w0, (b[1] - l21 * w0) / l22])


def cho_solve2(L, b: jax.Array) -> jax.Array:
    """Solve (L L') x = b for b (2, ...): forward then back substitution."""
    l11, l21, l22 = L
    w = forward2(L, b)
    x1 = w[1] / l22
    return jnp.stack([(w[0] - l21 * x1) / l11, x1])


def log_likelihood(resid: jax.Array, L) -> jax.Array:
    """log N(resid; 0, S) from the Cholesky factor L of S."""
    w = forward2(L, resid)
    logdet = 2.0 * (jnp.log(L[0]) + jnp.log(L[2]))
    return -0.5 * (jnp.sum(w * w) + logdet + DIM_Z * jnp.log(2.0 * jnp.pi))


def condition_on(m: jax.Array, P: jax.Array, R: jax.Array, z: jax.Array):
    """One model's posterior given measurement z (2,) of the position (H = [I 0 0]),
    and the log-likelihood log N(z; Hm, HPH' + R).

    The gain K = P H' S^-1 comes from a Cholesky solve (S is 2x2, factored in
    closed form). The covariance uses the Joseph form (I - KH) P (I - KH)' +
    K R K', a sum of positive semi-definite terms, written with slices
    (H picks the position block): the shorter P - K H P goes negative in
    float32 under a near-exact sensor (benchmarks/soak.py drives it there)."""
    S = symmetrize(P[:DIM_Z, :DIM_Z] + R)
    L = cholesky2(S)
    HP = P[:DIM_Z, :]  # (2, 6)
    K = cho_solve2(L, HP).T  # (6, 2)
    resid = z - m[:DIM_Z]
    m_post = m + jnp.sum(K * resid, axis=-1)
    outer = lambda A, B: jnp.sum(A[:, :, None] * B[None, :, :], axis=1)  # noqa: E731  (6,2)x(2,6)
    A = P - outer(K, HP)  # (I - KH) P
    P_post = A - outer(A[:, :DIM_Z], K.T) + outer(K, outer(R, K.T))  # A (I - KH)' + K R K'
    # The pairs form here only: in predict and S, which XLA fuses into each
    # consumer of S, it moves where products are contracted into FMAs, and
    # with them the last bit of the filter's state.
    return m_post, symmetrize_pairs(P_post), log_likelihood(resid, L)
