"""Interacting Multiple Model (IMM) Kalman filter for a gate centre in the (y, z) plane.

Pure functions over explicit pytrees, in the style of dynamax's Kalman code:
small kernels (``_predict``, ``_condition_on`` with a Cholesky solve and a
Joseph-form, symmetrised covariance, ``_log_likelihood``), mode probabilities
mixed in log space, and the models stacked on a leading axis ``M``.

State vector (all models): ``x = [y, z, vy, vz, ay, az]`` in m, m/s, m/s^2.
The constant-velocity (CV) model lives in the same 6-dim space with its
acceleration rows zeroed, so mixing with the constant-acceleration (CA) model is
defined (filterpy's advice).

Transition-matrix convention: ``transition[i, j] = P(model j at k+1 | model i at k)``,
row = from, column = to; each row sums to 1 (eq. 14).

One ``step`` is a full cycle on the next measurement, identical to filterpy's
``IMMEstimator.predict(); IMMEstimator.update(z)``: mix -> per-model predict ->
per-model update -> mode probabilities -> (combine, via ``estimate``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

MODELS = ("cv", "ca")
DIM_X, DIM_Z = 6, 2


@struct.dataclass
class IMMConfig:
    """Filter settings. Defaults are usable as is (the paper's eq. 15 transition
    matrix; noise levels matched to the default course)."""

    transition: jax.Array = struct.field(
        default_factory=lambda: np.asarray([[0.925, 0.075], [0.075, 0.925]], np.float32))  # (M, M)
    init_mode_probs: jax.Array = struct.field(
        default_factory=lambda: np.full(2, 0.5, np.float32))  # (M,)
    process_noise: jax.Array = struct.field(
        default_factory=lambda: np.asarray([1e-5, 1e-7], np.float32))
    # (M,) per model, see _process_noise
    meas_std: jax.Array = struct.field(default_factory=lambda: np.float32(0.01))  # m, per axis
    init_std: jax.Array = struct.field(
        default_factory=lambda: np.asarray([0.5, 0.05, 0.001], np.float32))  # prior std (pos, vel, acc)
    dt: jax.Array = struct.field(default_factory=lambda: np.float32(1.0))  # s
    models: tuple[str, ...] = struct.field(pytree_node=False, default=MODELS)

    @classmethod
    def cv_only(cls, q: float = 1e-5, **kwargs) -> "IMMConfig":
        """A single constant-velocity Kalman filter (M = 1), the ``cv`` ablation."""
        return cls(transition=jnp.ones((1, 1)), init_mode_probs=jnp.ones(1),
                   process_noise=jnp.reshape(jnp.asarray(q), (1,)), models=("cv",), **kwargs)


@struct.dataclass
class IMMState:
    """Posterior of every model after the last step.

    means (M, 6), covs (M, 6, 6), mode_probs (M,) summing to 1."""

    means: jax.Array
    covs: jax.Array
    mode_probs: jax.Array


# --- model matrices ------------------------------------------------------------


def _transition_matrix(kind: str, dt: jax.Array) -> jax.Array:
    """F (6, 6) of one model for a step of ``dt`` seconds (dt may be traced)."""
    dt = jnp.asarray(dt)
    i2, z2 = jnp.eye(2, dtype=dt.dtype), jnp.zeros((2, 2), dt.dtype)
    if kind == "cv":  # y += dt vy; acceleration forgotten (rows zeroed)
        rows = [[i2, dt * i2, z2], [z2, i2, z2], [z2, z2, z2]]
    elif kind == "ca":  # eq. 12-13
        rows = [[i2, dt * i2, 0.5 * dt**2 * i2], [z2, i2, dt * i2], [z2, z2, i2]]
    else:
        raise ValueError(f"unknown IMM model {kind!r}; use one of {MODELS}")
    return jnp.block(rows)


def _process_noise(kind: str, q: jax.Array, dt: jax.Array) -> jax.Array:
    """Q (6, 6), per axis q * g g' (Bar-Shalom's discrete white-noise models, the
    same as filterpy's ``Q_discrete_white_noise``): CV, a piecewise-constant
    acceleration of variance q (m/s^2)^2; CA, a piecewise-constant acceleration
    increment of variance q (m/s^2)^2 per step."""
    if kind == "cv":
        g = jnp.stack([0.5 * dt**2, dt, 0.0 * dt])
    else:
        g = jnp.stack([0.5 * dt**2, dt, 1.0 + 0.0 * dt])
    block = q * jnp.outer(g, g)  # (3, 3) over (pos, vel, acc) of one axis
    return jnp.kron(block, jnp.eye(2, dtype=block.dtype))


def model_matrices(cfg: IMMConfig) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """F (M, 6, 6), Q (M, 6, 6), H (2, 6), R (2, 2) for ``cfg.models``."""
    dt = jnp.asarray(cfg.dt)
    F = jnp.stack([_transition_matrix(k, dt) for k in cfg.models])
    Q = jnp.stack([_process_noise(k, cfg.process_noise[i], dt) for i, k in enumerate(cfg.models)])
    H = jnp.eye(DIM_Z, DIM_X, dtype=F.dtype)
    R = jnp.asarray(cfg.meas_std, F.dtype) ** 2 * jnp.eye(DIM_Z, dtype=F.dtype)
    return F, Q, H, R


# --- kernels -----------------------------------------------------------------
# Written with slices and broadcast products rather than ``@``: under vmap a
# batch of tiny matmuls, Choleskys and triangular solves is dispatched one
# matrix at a time on the CPU (20 ms for 16k 6x6 products), while these forms
# fuse into a few vectorised loops. model_matrices() gives the same operators
# as plain matrices; the tests check one against the other via filterpy.


def _symmetrize(P: jax.Array) -> jax.Array:
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def _apply_F(X: jax.Array, kind: str, dt: jax.Array, axis: int) -> jax.Array:
    """F X along ``axis`` (of size 6) without forming F: F = F3 kron I2 acts on
    the (position, velocity, acceleration) blocks of two entries each."""
    block = lambda i: jax.lax.slice_in_dim(X, 2 * i, 2 * i + 2, axis=axis)  # noqa: E731
    p, v, a = block(0), block(1), block(2)
    if kind == "cv":
        parts = [p + dt * v, v, jnp.zeros_like(a)]
    elif kind == "ca":
        parts = [p + dt * v + (0.5 * dt * dt) * a, v + dt * a, a]
    else:
        raise ValueError(f"unknown IMM model {kind!r}; use one of {MODELS}")
    return jnp.concatenate(parts, axis=axis)


def _predict(m: jax.Array, P: jax.Array, kind: str, dt: jax.Array, Q: jax.Array):
    """One model's prior F m, F P F' + Q: (6,), (6, 6)."""
    FP = _apply_F(P, kind, dt, axis=-2)
    return _apply_F(m, kind, dt, axis=-1), _symmetrize(_apply_F(FP, kind, dt, axis=-1) + Q)


def _cholesky2(S: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Lower Cholesky factor [[l11, 0], [l21, l22]] of a 2x2 SPD matrix."""
    l11 = jnp.sqrt(S[..., 0, 0])
    l21 = S[..., 1, 0] / l11
    l22 = jnp.sqrt(S[..., 1, 1] - l21 * l21)
    return l11, l21, l22


def _forward2(L, b: jax.Array) -> jax.Array:
    """Solve L w = b for b (2, ...)."""
    l11, l21, l22 = L
    w0 = b[0] / l11
    return jnp.stack([w0, (b[1] - l21 * w0) / l22])


def _cho_solve2(L, b: jax.Array) -> jax.Array:
    """Solve (L L') x = b for b (2, ...): forward then back substitution."""
    l11, l21, l22 = L
    w = _forward2(L, b)
    x1 = w[1] / l22
    return jnp.stack([(w[0] - l21 * x1) / l11, x1])


def _log_likelihood(resid: jax.Array, L) -> jax.Array:
    """log N(resid; 0, S) from the Cholesky factor L of S."""
    w = _forward2(L, resid)
    logdet = 2.0 * (jnp.log(L[0]) + jnp.log(L[2]))
    return -0.5 * (jnp.sum(w * w) + logdet + DIM_Z * jnp.log(2.0 * jnp.pi))


def _condition_on(m: jax.Array, P: jax.Array, R: jax.Array, z: jax.Array):
    """One model's posterior given measurement z (2,) of the position (H = [I 0 0]),
    and the log-likelihood log N(z; Hm, HPH' + R).

    The gain K = P H' S^-1 comes from a Cholesky solve (S is 2x2, factored in
    closed form). The covariance uses the Joseph form (I - KH) P (I - KH)' +
    K R K', a sum of positive semi-definite terms, written with slices
    (H picks the position block): the shorter P - K H P went negative in
    float32 under a near-exact sensor (benchmarks/soak.py found it)."""
    S = _symmetrize(P[:DIM_Z, :DIM_Z] + R)
    L = _cholesky2(S)
    HP = P[:DIM_Z, :]  # (2, 6)
    K = _cho_solve2(L, HP).T  # (6, 2)
    resid = z - m[:DIM_Z]
    m_post = m + jnp.sum(K * resid, axis=-1)
    outer = lambda A, B: jnp.sum(A[:, :, None] * B[None, :, :], axis=1)  # noqa: E731  (6,2)x(2,6)
    A = P - outer(K, HP)  # (I - KH) P
    P_post = A - outer(A[:, :DIM_Z], K.T) + outer(K, outer(R, K.T))  # A (I - KH)' + K R K'
    return m_post, _symmetrize(P_post), _log_likelihood(resid, L)


def _mix(state: IMMState, log_T: jax.Array):
    """Interaction step: mixed initial means (M, 6), covs (M, 6, 6) and the
    log of the predicted mode probabilities c_j = sum_i T_ij mu_i."""
    M = state.means.shape[0]
    log_mu = jnp.log(jnp.maximum(state.mode_probs, jnp.finfo(state.means.dtype).tiny))
    joint = log_mu[:, None] + log_T  # (from i, to j)
    log_cbar = jax.nn.logsumexp(joint, axis=0)
    omega = jnp.exp(joint - log_cbar[None, :])  # mixing weights mu_{i|j}
    # Loops over the (few) models keep each mixed covariance one fused
    # expression instead of an (M, M, 6, 6) intermediate.
    means0, covs0 = [], []
    for j in range(M):
        m0 = sum(omega[i, j] * state.means[i] for i in range(M))
        P0 = 0.0
        for i in range(M):
            dx = state.means[i] - m0
            P0 = P0 + omega[i, j] * (state.covs[i] + dx[:, None] * dx[None, :])
        means0.append(m0)
        covs0.append(P0)
    return means0, covs0, log_cbar


# --- public API ----------------------------------------------------------------


def init(z0: jax.Array, cfg: IMMConfig) -> IMMState:
    """Prior from the first measurement z0 (2,) of a gate: position = z0,
    velocity and acceleration zero, a wide diagonal covariance. This is the
    deliberately poor initialisation of section 2.4, used at every gate change."""
    z0 = jnp.asarray(z0)
    dtype = z0.dtype if jnp.issubdtype(z0.dtype, jnp.floating) else jnp.float32
    M = len(cfg.models)
    mean = jnp.concatenate([z0.astype(dtype), jnp.zeros(4, dtype)])
    var = jnp.repeat(jnp.asarray(cfg.init_std, dtype) ** 2, 2)
    probs = jnp.asarray(cfg.init_mode_probs, dtype)
    return IMMState(
        means=jnp.broadcast_to(mean, (M, DIM_X)),
        covs=jnp.broadcast_to(jnp.diag(var), (M, DIM_X, DIM_X)),
        mode_probs=probs / jnp.sum(probs),
    )


def step(state: IMMState, z: jax.Array, cfg: IMMConfig, has_measurement: jax.Array | bool = True) -> IMMState:
    """One IMM cycle on measurement z (2,). With ``has_measurement`` False (may
    be traced) the update is skipped: the posterior is the mixed prior and the
    mode probabilities are the predicted ones."""
    dtype = state.means.dtype
    _, Q, _, R = (a.astype(dtype) for a in model_matrices(cfg))
    dt = jnp.asarray(cfg.dt, dtype)
    log_T = jnp.log(jnp.asarray(cfg.transition, dtype))
    means0, covs0, log_cbar = _mix(state, log_T)
    z = jnp.asarray(z, dtype)
    has = jnp.asarray(has_measurement)
    means, covs, ll = [], [], []
    for i, kind in enumerate(cfg.models):
        m_pred, P_pred = _predict(means0[i], covs0[i], kind, dt, Q[i])
        m_post, P_post, lik = _condition_on(m_pred, P_pred, R, z)
        means.append(jnp.where(has, m_post, m_pred))
        covs.append(jnp.where(has, P_post, P_pred))
        ll.append(lik)
    log_mu = log_cbar + jnp.stack(ll)
    log_mu = log_mu - jax.nn.logsumexp(log_mu)
    return IMMState(means=jnp.stack(means), covs=jnp.stack(covs),
                    mode_probs=jnp.exp(jnp.where(has, log_mu, log_cbar)))


def estimate(state: IMMState) -> tuple[jax.Array, jax.Array]:
    """Combined estimate: mean (6,) and covariance (6, 6), moment-matched."""
    mu = state.mode_probs
    x = jnp.sum(mu[:, None] * state.means, axis=0)
    dx = state.means - x
    P = jnp.sum(mu[:, None, None] * (state.covs + dx[:, :, None] * dx[:, None, :]), axis=0)
    return x, _symmetrize(P)


def predict(state: IMMState, k: jax.Array, cfg: IMMConfig) -> jax.Array:
    """Predicted gate centre (y, z), shape (2,), ``k`` steps ahead (k traced,
    not static; k = 0 gives the current combined estimate).

    Each model's mean is propagated with its own k-step transition (for these
    kinematic models F(dt)^k = F(k dt) exactly, so no loop is needed) and the
    results are weighted by the current mode probabilities."""
    dtype = state.means.dtype
    dt_k = (jnp.asarray(k, dtype) * jnp.asarray(cfg.dt, dtype)).astype(dtype)
    pos = jnp.stack([_apply_F(state.means[i], kind, dt_k, axis=-1)[:DIM_Z]
                     for i, kind in enumerate(cfg.models)])  # (M, 2)
    return jnp.sum(state.mode_probs[:, None] * pos, axis=0)
