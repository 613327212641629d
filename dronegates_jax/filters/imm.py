"""Interacting Multiple Model (IMM) Kalman filter for a gate centre in the (y, z) plane.

Pure functions over explicit pytrees, in the style of dynamax's Kalman code:
small kernels (``_predict``, ``_condition_on`` with a Cholesky solve and a
Joseph-form, symmetrised covariance, ``_log_likelihood``), mode probabilities
mixed in log space, and the models stacked on a leading axis ``M``.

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

from dronegates_jax.params import FILTER_MODELS

MODELS = FILTER_MODELS
DIM_X, DIM_Z = 6, 2
_RATE_FLOOR = 1e-4  # 1/s or rad/s: the closed forms below divide by the rate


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


# --- model matrices ------------------------------------------------------------


def _f3(kind: str, rate: jax.Array, t: jax.Array) -> list[list]:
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


def _noise_gain(kind: str, t: jax.Array) -> list:
    """g of Q = q g g' per axis (Bar-Shalom's discrete white-noise models, as
    filterpy's ``Q_discrete_white_noise``): cv, a piecewise-constant acceleration
    of variance q (m/s^2)^2; the third-order models, a piecewise-constant
    acceleration increment of variance q (m/s^2)^2 per step."""
    return [0.5 * t * t, t, 0.0] if kind == "cv" else [0.5 * t * t, t, 1.0]


def _as_matrix(rows, dtype) -> jax.Array:
    return jnp.stack([jnp.stack([jnp.asarray(v, dtype) for v in row]) for row in rows])


def _transition_matrix(kind: str, rate: jax.Array, dt: jax.Array) -> jax.Array:
    """F (6, 6) of one model for a step of ``dt`` seconds."""
    dt = jnp.asarray(dt)
    return jnp.kron(_as_matrix(_f3(kind, rate, dt), dt.dtype), jnp.eye(2, dtype=dt.dtype))


def _process_noise(kind: str, q: jax.Array, dt: jax.Array) -> jax.Array:
    """Q (6, 6) of one model: q * g g' per axis (see ``_noise_gain``)."""
    dt = jnp.asarray(dt)
    g = jnp.stack([jnp.asarray(v, dt.dtype) for v in _noise_gain(kind, dt)])
    return jnp.kron(q * jnp.outer(g, g), jnp.eye(2, dtype=dt.dtype))


def model_matrices(cfg: IMMConfig) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """F (M, 6, 6), Q (M, 6, 6), H (2, 6), R (2, 2) for ``cfg.models``."""
    dt = jnp.asarray(cfg.dt)
    F = jnp.stack([_transition_matrix(k, cfg.rate(i), dt) for i, k in enumerate(cfg.models)])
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


def _apply_F(X: jax.Array, F3: list[list], axis: int) -> jax.Array:
    """F X along ``axis`` (of size 6) without forming F: F = F3 kron I2 acts on
    the (position, velocity, acceleration) blocks of two entries each."""
    blocks = [jax.lax.slice_in_dim(X, 2 * i, 2 * i + 2, axis=axis) for i in range(3)]
    parts = []
    for row in F3:
        terms = [b if isinstance(f, float) and f == 1.0 else f * b
                 for f, b in zip(row, blocks) if not (isinstance(f, float) and f == 0.0)]
        parts.append(sum(terms[1:], terms[0]) if terms else jnp.zeros_like(blocks[0]))
    return jnp.concatenate(parts, axis=axis)


def _predict(m: jax.Array, P: jax.Array, F3: list[list], Q: jax.Array):
    """One model's prior F m, F P F' + Q: (6,), (6, 6)."""
    FP = _apply_F(P, F3, axis=-2)
    return _apply_F(m, F3, axis=-1), _symmetrize(_apply_F(FP, F3, axis=-1) + Q)


def _reflect(m: jax.Array, P: jax.Array, lo: jax.Array, hi: jax.Array):
    """A prior (6,), (6, 6) whose position left [lo, hi] reflected back, as an
    elastic bounce does to the target: position mirrored, velocity and
    acceleration of that axis negated; the covariance through the same sign
    flips (the reflection's Jacobian), so it stays what it was inside."""
    pos = m[:DIM_Z]
    above, below = pos > hi, pos < lo
    flip = jnp.where(above | below, -1.0, 1.0).astype(m.dtype)  # (2,)
    pos = jnp.where(above, 2.0 * hi - pos, jnp.where(below, 2.0 * lo - pos, pos))
    sign = jnp.tile(flip, 3)  # (6,): [y, z] of each block
    m = jnp.concatenate([pos, m[DIM_Z:] * sign[DIM_Z:]])
    return m, P * sign[:, None] * sign[None, :]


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
    bounds = None if cfg.bounds is None else tuple(jnp.asarray(b, dtype) for b in cfg.bounds)
    means, covs, ll = [], [], []
    for i, kind in enumerate(cfg.models):
        m_pred, P_pred = _predict(means0[i], covs0[i], _f3(kind, cfg.rate(i), dt), Q[i])
        if bounds is not None:
            m_pred, P_pred = _reflect(m_pred, P_pred, *bounds)
        m_post, P_post, lik = _condition_on(m_pred, P_pred, R, z)
        means.append(jnp.where(has, m_post, m_pred))
        covs.append(jnp.where(has, P_post, P_pred))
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
    return x, _symmetrize(P)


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
        F3 = _as_matrix(_f3(kind, cfg.rate(j), dt), dtype)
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
                          for i, kind in enumerate(cfg.models) for v in _f3(kind, cfg.rate(i), ts)[0]], axis=-1)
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
    pos = jnp.stack([_apply_F(state.means[i], _f3(kind, cfg.rate(i), dt_k)[:1], axis=-1)
                     for i, kind in enumerate(cfg.models)])  # (M, 2)
    return jnp.sum(state.mode_probs[:, None] * pos, axis=0)
