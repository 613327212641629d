"""Interacting Multiple Model (IMM) Kalman filter for a gate centre in the (y, z) plane.

Pure functions over explicit pytrees, dynamax-style: the per-axis motion
models live in ``models`` (``MODELS``, ``model_matrices``), the one-model
Kalman kernels in ``kalman``; this module holds the settings (``IMMConfig``),
the posterior (``IMMState``, the models stacked on a leading axis ``M``), the
interaction (mode probabilities mixed in log space) and the filter's public
API: ``init``, ``step``, ``estimate``, and the look-ahead ``predict``,
``predict_path``, ``prediction_table``, ``weighted_means``.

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

from dronegates_jax.filters import kalman
from dronegates_jax.filters.models import (  # noqa: F401  (MODELS, DIM_X, model_matrices: imm's names too)
    DIM_X, DIM_Z, MODELS, as_matrix, f3, model_matrices)
# The names tests/ reach the models and kernels by, through imm.
from dronegates_jax.filters.kalman import cholesky2 as _cholesky2  # noqa: F401
from dronegates_jax.filters.kalman import log_likelihood as _log_likelihood  # noqa: F401
from dronegates_jax.filters.kalman import reflect as _reflect  # noqa: F401
from dronegates_jax.filters.models import f3 as _f3  # noqa: F401
from dronegates_jax.filters.models import noise_gain as _noise_gain  # noqa: F401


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
    # (M,) per model, see models.process_noise
    meas_std: jax.Array = struct.field(default_factory=lambda: np.float32(0.01))  # m, per axis
    init_std: jax.Array = struct.field(
        default_factory=lambda: np.asarray([0.5, 0.05, 0.001], np.float32))  # prior std (pos, vel, acc)
    dt: jax.Array = struct.field(default_factory=lambda: np.float32(1.0))  # s
    models: tuple[str, ...] = struct.field(pytree_node=False, default=("cv", "ca"))
    # (M,) each model's rate: ca 1/s (0 = the paper's CA), harmonic rad/s; unused by cv (None: zeros)
    rates: jax.Array | None = None
    # How ``predict`` looks ahead: "switching" (the models keep switching by
    # ``transition`` over the horizon) or "frozen" (the paper's: each model
    # extrapolated alone, weighted by today's mode probabilities).
    prediction: str = struct.field(pytree_node=False, default="switching")
    # ((2,), (2,)) m: the target bounces off the box [lo, hi] in (y, z), as the
    # env's gates do; None: an unbounded plane (filterpy's model, the tests')
    bounds: tuple[jax.Array, jax.Array] | None = None

    @classmethod
    def cv_only(cls, q: float = 1e-5, **kwargs) -> "IMMConfig":
        """A single constant-velocity Kalman filter (M = 1), the ``cv`` ablation."""
        return cls(transition=jnp.ones((1, 1)), init_mode_probs=jnp.ones(1),
                   process_noise=jnp.reshape(jnp.asarray(q), (1,)), models=("cv",), **kwargs)

    def rate(self, i: int) -> jax.Array:
        """Model i's rate (0 where ``rates`` is None)."""
        return jnp.zeros(()) if self.rates is None else jnp.asarray(self.rates)[i]


@struct.dataclass
class IMMState:
    """Posterior of every model after the last step.

    means (M, 6), covs (M, 6, 6), mode_probs (M,) summing to 1."""

    means: jax.Array
    covs: jax.Array
    mode_probs: jax.Array


# --- interaction ----------------------------------------------------------------


def _mix(state: IMMState, log_T: jax.Array):
    """Interaction step, in log space: mixed initial means (M, 6), covs
    (M, 6, 6) and the log of the predicted mode probabilities c_j = sum_i
    T_ij mu_i. ``log_T`` (M, M) is the log transition matrix, row i = from,
    column j = to, so the mixing weight mu_{i|j} = T_ij mu_i / c_j."""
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
    bounds = None if cfg.bounds is None else tuple(jnp.asarray(b, dtype) for b in cfg.bounds)
    means, covs, ll = [], [], []
    for i, kind in enumerate(cfg.models):
        F3 = kalman.leading_block(f3(kind, cfg.rate(i), dt))
        d = DIM_Z * len(F3)  # 4 for cv: its acceleration block stays zero
        m_pred, P_pred = kalman.predict(means0[i][:d], covs0[i][:d, :d], F3, Q[i][:d, :d])
        if bounds is not None:
            m_pred, P_pred = kalman.reflect(m_pred, P_pred, *bounds)
        m_post, P_post, lik = kalman.condition_on(m_pred, P_pred, R, z)
        pad = DIM_X - d
        means.append(jnp.pad(jnp.where(has, m_post, m_pred), (0, pad)))
        covs.append(jnp.pad(jnp.where(has, P_post, P_pred), ((0, pad), (0, pad))))
        ll.append(lik)
    log_mu = log_cbar + jnp.stack(ll)
    log_mu = log_mu - jax.nn.logsumexp(log_mu)
    # normalised too: rows of a transition matrix given to 4 digits sum to
    # 1 +- 1e-4, which would compound over a run of missing measurements
    log_cbar = log_cbar - jax.nn.logsumexp(log_cbar)
    return IMMState(means=jnp.stack(means), covs=jnp.stack(covs),
                    mode_probs=jnp.exp(jnp.where(has, log_mu, log_cbar)))


def estimate(state: IMMState) -> tuple[jax.Array, jax.Array]:
    """Combined estimate: mean (6,) and covariance (6, 6), moment-matched."""
    mu = state.mode_probs
    x = jnp.sum(mu[:, None] * state.means, axis=0)
    dx = state.means - x
    P = jnp.sum(mu[:, None, None] * (state.covs + dx[:, :, None] * dx[:, None, :]), axis=0)
    return x, kalman.symmetrize(P)


def _per_axis_chain(cfg: IMMConfig, dtype) -> jax.Array:
    """G (3M, 3M): one predict-only IMM cycle on the probability-weighted means
    y_j = mu_j m_j of one axis (blocks (position, velocity, acceleration) per
    model). Mixing then predicting without a measurement maps them linearly:
    y_j' = F3_j sum_i T_ij y_i (the mixing weights' normaliser cancels), so k
    cycles are G^k and the combined mean is the sum of the y_j."""
    T = jnp.asarray(cfg.transition, dtype)
    dt = jnp.asarray(cfg.dt, dtype)
    rows = []
    for j, kind in enumerate(cfg.models):
        F3 = as_matrix(f3(kind, cfg.rate(j), dt), dtype)
        rows.append(jnp.concatenate([T[i, j] * F3 for i in range(len(cfg.models))], axis=1))
    return jnp.concatenate(rows, axis=0)


def weighted_means(state: IMMState) -> jax.Array:
    """(3M, 2): mu_j m_j, one (position, velocity, acceleration) row block per
    model, columns y, z: what ``prediction_table`` applies to."""
    y = state.mode_probs[:, None] * state.means  # (M, 6)
    return jnp.reshape(y, (-1, DIM_Z))


def prediction_table(cfg: IMMConfig, num_steps: int, dtype=jnp.float32) -> jax.Array:
    """H (num_steps, 3M) with ``H[k] @ weighted_means(state)`` the predicted
    centre (2,) k steps ahead (``predict``), for k = 0..num_steps-1 (static).
    It depends on ``cfg`` alone, so a batch of filters shares one table."""
    M = len(cfg.models)
    if cfg.prediction == "frozen":  # row 0 of each model's F3(k dt)
        ts = jnp.arange(num_steps, dtype=dtype) * jnp.asarray(cfg.dt, dtype)
        return jnp.stack([jnp.broadcast_to(jnp.asarray(v, dtype), ts.shape)
                          for i, kind in enumerate(cfg.models) for v in f3(kind, cfg.rate(i), ts)[0]], axis=-1)
    G = _per_axis_chain(cfg, dtype)
    h0 = jnp.tile(jnp.asarray([1.0, 0.0, 0.0], dtype), M)  # sums the models' positions
    # h_k = h0 G^k, the powers by prefix products (log depth, no num_steps-long loop)
    powers = jax.lax.associative_scan(lambda a, b: b @ a, jnp.broadcast_to(G, (num_steps - 1, 3 * M, 3 * M)))
    return jnp.concatenate([h0[None], jnp.einsum("c,kcd->kd", h0, powers)], axis=0)


def predict_path(state: IMMState, num_steps: int, cfg: IMMConfig) -> jax.Array:
    """Predicted gate centres (num_steps, 2), k = 0..num_steps-1 steps ahead
    (``predict`` for every k at once; num_steps static)."""
    return prediction_table(cfg, num_steps, state.means.dtype) @ weighted_means(state)


def predict(state: IMMState, k: jax.Array, cfg: IMMConfig) -> jax.Array:
    """Predicted gate centre (y, z), shape (2,), ``k`` steps ahead (k traced,
    not static; k = 0 gives the current combined estimate).

    "switching" (default): k predict-only IMM cycles (mix, predict, no update),
    so a model's share of the prediction flows to the others over the horizon
    as ``transition`` says (a CA manoeuvre is expected to end). "frozen" (the
    paper's): each model's mean propagated with its own k-step transition (for
    these models F(dt)^k = F(k dt) exactly) and weighted by the current mode
    probabilities."""
    dtype = state.means.dtype
    if cfg.prediction == "switching":
        G = _per_axis_chain(cfg, dtype)
        y = jax.lax.fori_loop(0, jnp.asarray(k, jnp.int32), lambda _, y: G @ y, weighted_means(state))
        return jnp.sum(y.reshape(-1, 3, DIM_Z)[:, 0], axis=0)
    dt_k = (jnp.asarray(k, dtype) * jnp.asarray(cfg.dt, dtype)).astype(dtype)
    pos = jnp.stack([kalman.apply_F(state.means[i], f3(kind, cfg.rate(i), dt_k)[:1], axis=-1)
                     for i, kind in enumerate(cfg.models)])  # (M, 2)
    return jnp.sum(state.mode_probs[:, None] * pos, axis=0)
