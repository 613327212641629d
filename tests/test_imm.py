"""The IMM filter against filterpy's IMMEstimator, step by step, in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from dronegates_jax.filters import imm, kalman


@pytest.fixture(autouse=True, scope="module")
def float64():
    # filterpy works in float64; the comparison at 1e-6 needs JAX there too,
    # but only for this module (the env is float32 everywhere else).
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)

TOL = 1e-6


def manoeuvring_track(seed: int, steps: int, meas_std: float):
    """A target that alternates constant-velocity legs and random
    constant-acceleration manoeuvres, and noisy position measurements of it."""
    rng = np.random.default_rng(seed)
    pos, vel, acc = np.array([2.0, 1.5]), np.array([0.03, -0.01]), np.zeros(2)
    truth = np.zeros((steps, 2))
    for t in range(steps):
        if t % 20 == 0:
            acc = rng.normal(0, 0.004, 2) if rng.random() < 0.6 else np.zeros(2)
        vel = vel + acc
        pos = pos + vel
        truth[t] = pos
    return truth, truth + rng.normal(0, meas_std, truth.shape)


def config64(**kw):
    base = dict(transition=np.array([[0.925, 0.075], [0.075, 0.925]]), init_mode_probs=np.array([0.5, 0.5]),
                process_noise=np.array([1e-4, 1e-5]), meas_std=np.float64(0.05),
                init_std=np.array([0.5, 0.05, 0.01]), dt=np.float64(1.0))
    base.update(kw)
    return imm.IMMConfig(**base)


def filterpy_twin(state: imm.IMMState, cfg: imm.IMMConfig) -> IMMEstimator:
    F, Q, H, R = (np.asarray(a) for a in imm.model_matrices(cfg))
    filters = []
    for i in range(len(cfg.models)):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.F, kf.Q, kf.H, kf.R = F[i], Q[i], H, R
        kf.x, kf.P = np.array(state.means[i]), np.array(state.covs[i])
        filters.append(kf)
    return IMMEstimator(filters, np.array(state.mode_probs), np.array(cfg.transition))


# One jitted filter cycle for the module: eagerly, each of its ops would compile
# on its own for every dtype and model set (about 100 small programs a test).
STEP = jax.jit(imm.step)


@pytest.fixture(scope="module")
def jit_step():
    return STEP


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_filterpy_step_by_step(seed, jit_step):
    cfg = config64()
    _, zs = manoeuvring_track(seed, 250, 0.05)
    state = imm.init(jnp.asarray(zs[0]), cfg)
    ref = filterpy_twin(state, cfg)
    worst = {"means": 0.0, "covs": 0.0, "mode_probs": 0.0, "estimate": 0.0}
    probs_seen = []
    for z in zs[1:]:
        ref.predict()
        ref.update(z)
        state = jit_step(state, jnp.asarray(z), cfg)
        for i, f in enumerate(ref.filters):
            worst["means"] = max(worst["means"], np.abs(f.x - np.asarray(state.means[i])).max())
            worst["covs"] = max(worst["covs"], np.abs(f.P - np.asarray(state.covs[i])).max())
        worst["mode_probs"] = max(worst["mode_probs"], np.abs(ref.mu - np.asarray(state.mode_probs)).max())
        x, P = imm.estimate(state)
        worst["estimate"] = max(worst["estimate"], np.abs(ref.x - np.asarray(x)).max(), np.abs(ref.P - np.asarray(P)).max())
        probs_seen.append(float(state.mode_probs[1]))
    assert all(v < TOL for v in worst.values()), worst
    # The track must actually exercise the mode switching, or the test proves little.
    assert max(probs_seen) - min(probs_seen) > 0.2


def test_missing_measurement_is_prediction_only(jit_step):
    cfg = config64()
    _, zs = manoeuvring_track(3, 60, 0.05)
    state = imm.init(jnp.asarray(zs[0]), cfg)
    follow_filterpy(filterpy_twin(state, cfg), state, zs[1:], cfg, jit_step, missing_every=3)


def follow_filterpy(ref, state, zs, cfg, step, missing_every):
    """Steps the filter and filterpy's ``ref`` on ``zs``, every ``missing_every``-th
    measurement missing, and checks every model's mean and covariance and the
    mode probabilities after each step; returns the filter's last state."""
    for t, z in enumerate(zs):
        ref.predict()
        present = t % missing_every != missing_every - 1
        if present:
            ref.update(z)
        else:  # filterpy leaves mu at its prior (before update it equals mu); cbar is the predicted one
            ref.mu = ref.cbar.copy()
            ref._compute_mixing_probabilities()
        state = step(state, jnp.asarray(z), cfg, present)
        for i, f in enumerate(ref.filters):
            np.testing.assert_allclose(np.asarray(state.means[i]), f.x, atol=TOL)
            np.testing.assert_allclose(np.asarray(state.covs[i]), f.P, atol=TOL)
        np.testing.assert_allclose(np.asarray(state.mode_probs), ref.mu, atol=TOL)
    return state


def test_identical_models_equal_single_kalman_filter(jit_step):
    cfg = config64(process_noise=np.array([1e-4, 1e-4]), models=("cv", "cv"))
    single = imm.IMMConfig.cv_only(q=1e-4, meas_std=np.float64(0.05), init_std=np.array([0.5, 0.05, 0.01]),
                                   dt=np.float64(1.0))
    _, zs = manoeuvring_track(4, 200, 0.05)
    s2, s1 = imm.init(jnp.asarray(zs[0]), cfg), imm.init(jnp.asarray(zs[0]), single)
    F, Q, H, R = (np.asarray(a)[0] if a.ndim == 3 else np.asarray(a) for a in imm.model_matrices(single))
    kf = KalmanFilter(dim_x=6, dim_z=2)
    kf.F, kf.Q, kf.H, kf.R = F, Q, H, R
    kf.x, kf.P = np.array(s1.means[0]), np.array(s1.covs[0])
    for z in zs[1:]:
        s2, s1 = jit_step(s2, jnp.asarray(z), cfg), jit_step(s1, jnp.asarray(z), single)
        kf.predict()
        kf.update(z)
        x2, P2 = imm.estimate(s2)
        np.testing.assert_allclose(np.asarray(x2), kf.x, atol=TOL)
        np.testing.assert_allclose(np.asarray(P2), kf.P, atol=TOL)
        np.testing.assert_allclose(np.asarray(s1.means[0]), kf.x, atol=TOL)
        np.testing.assert_allclose(np.asarray(s2.mode_probs), [0.5, 0.5], atol=TOL)


def test_transition_convention_row_is_from():
    # An asymmetric chain: from CV one always jumps to CA; from CA one stays.
    # With no measurement, the predicted probabilities are mu @ T (rows = from).
    cfg = config64(transition=np.array([[0.0, 1.0], [0.0, 1.0]]), init_mode_probs=np.array([0.9, 0.1]))
    state = imm.init(jnp.zeros(2), cfg)
    state = STEP(state, jnp.zeros(2), cfg, False)
    np.testing.assert_allclose(np.asarray(state.mode_probs), [0.0, 1.0], atol=1e-12)
    cfg = config64(transition=np.array([[0.8, 0.2], [0.4, 0.6]]), init_mode_probs=np.array([0.25, 0.75]))
    state = STEP(imm.init(jnp.zeros(2), cfg), jnp.zeros(2), cfg, False)
    np.testing.assert_allclose(np.asarray(state.mode_probs), np.array([0.25, 0.75]) @ cfg.transition, atol=1e-12)


@pytest.mark.parametrize("kind, rate, A", [
    ("cv", 0.0, None),
    ("ca", 0.0, [[0, 1, 0], [0, 0, 1], [0, 0, 0]]),       # eq. 12-13
    ("ca", 0.3, [[0, 1, 0], [0, -0.3, 1], [0, 0, -0.3]]),  # a fading manoeuvre
    ("harmonic", 0.4, [[0, 1, 0], [0, 0, 1], [0, -0.16, 0]]),
])
@pytest.mark.parametrize("t", [1e-4, 0.005, 0.5, 1.0, 7.0])
def test_model_transitions_are_the_exponential_of_their_generator(kind, rate, A, t):
    from jax.scipy.linalg import expm

    F3 = np.array([[float(v) for v in row] for row in imm._f3(kind, np.float64(rate), np.float64(t))])
    if A is None:  # cv: constant velocity, the acceleration forgotten (its row zeroed)
        expect = np.array([[1.0, t, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    else:
        expect = np.asarray(expm(jnp.asarray(A, jnp.float64) * t))
    np.testing.assert_allclose(F3, expect, rtol=1e-9, atol=1e-12)
    # the 6x6 model matrix is that per axis: F3 kron I2 over [y, z, vy, vz, ay, az]
    cfg = config64(models=(kind,), transition=np.ones((1, 1)), init_mode_probs=np.ones(1),
                   process_noise=np.ones(1), rates=np.asarray([rate]), dt=np.float64(t))
    np.testing.assert_allclose(np.asarray(imm.model_matrices(cfg)[0][0]), np.kron(expect, np.eye(2)), atol=1e-12)


def test_fading_acceleration_series_just_below_its_switch():
    # rate x t = 0.009 < 0.01: _f3 uses its series there (to x^2: error ~ x^3,
    # 5e-8 relative here); against the exponential
    from jax.scipy.linalg import expm

    t, rate = 0.009, 1.0
    F3 = np.array([[float(v) for v in row] for row in imm._f3("ca", np.float64(rate), np.float64(t))])
    A = jnp.asarray([[0, 1, 0], [0, -rate, 1], [0, 0, -rate]], jnp.float64)
    np.testing.assert_allclose(F3, np.asarray(expm(A * t)), rtol=5e-7, atol=1e-15)


def filtered_state(cfg, seed=5, steps=40):
    _, zs = manoeuvring_track(seed, steps, 0.05)
    state = imm.init(jnp.asarray(zs[0]), cfg)
    for z in zs[1:]:
        state = STEP(state, jnp.asarray(z), cfg)
    return state


def test_frozen_prediction_is_each_model_extrapolated_alone():
    # The paper's rule: sum_i mu_i (F_i^k m_i)[:2], with F_i the model matrices.
    cfg = config64(prediction="frozen")
    state = filtered_state(cfg)
    F = np.asarray(imm.model_matrices(cfg)[0])
    predict = jax.jit(imm.predict)  # k is traced: one compile for every k
    path = np.asarray(imm.predict_path(state, 31, cfg))
    predict(state, 0, cfg)
    # jax.jit of one function shares its cache across wrappers: count what this test adds
    compiled = predict._cache_size()
    for k in [0, 1, 7, 30]:
        expect = sum(float(state.mode_probs[i]) * (np.linalg.matrix_power(F[i], k) @ np.asarray(state.means[i]))[:2]
                     for i in range(2))
        np.testing.assert_allclose(np.asarray(predict(state, k, cfg)), expect, atol=1e-9)
        np.testing.assert_allclose(path[k], expect, atol=1e-9)
    assert predict._cache_size() == compiled


@pytest.mark.parametrize("models, rates", [(("cv", "ca"), None), (("cv", "ca", "harmonic"), [0.0, 0.4, 0.3])])
def test_switching_prediction_is_filterpy_predicting_without_measurements(models, rates):
    # k predict-only IMM cycles in filterpy (mix, predict; the mode
    # probabilities become the predicted ones, as with a missing measurement),
    # then its combined estimate.
    M = len(models)
    T = np.full((M, M), 0.1 / (M - 1))
    np.fill_diagonal(T, 0.9)
    cfg = config64(models=models, rates=None if rates is None else np.asarray(rates), transition=T,
                   init_mode_probs=np.full(M, 1.0 / M), process_noise=np.full(M, 1e-5))
    state = filtered_state(cfg)
    path = np.asarray(imm.predict_path(state, 31, cfg))
    predict = jax.jit(imm.predict)
    for k in [0, 1, 7, 30]:
        ref = filterpy_twin(state, cfg)
        ref._compute_mixing_probabilities()
        for _ in range(k):
            ref.predict()
            ref.mu = ref.cbar.copy()
            ref._compute_mixing_probabilities()
        ref._compute_state_estimate()
        np.testing.assert_allclose(path[k], ref.x[:2], atol=1e-9)
        np.testing.assert_allclose(np.asarray(predict(state, k, cfg)), ref.x[:2], atol=1e-9)


def test_covariances_stay_symmetric_positive_definite_in_float32():
    cfg = imm.IMMConfig()  # float32 defaults
    _, zs = manoeuvring_track(6, 400, 0.02)
    zs = zs.astype(np.float32)
    state = imm.init(jnp.asarray(zs[0]), cfg)
    step = jax.jit(imm.step)
    for z in zs[1:]:
        state = step(state, jnp.asarray(z), cfg)
        covs = np.asarray(state.covs, np.float64)
        np.testing.assert_array_equal(covs, np.swapaxes(covs, -1, -2))
        # CV's acceleration block is exactly zero; the rest must be positive definite.
        assert np.all(np.linalg.eigvalsh(covs[1]) > 0)
        assert np.all(np.linalg.eigvalsh(covs[0][:4, :4]) > 0)
    assert np.all(np.isfinite(np.asarray(state.means)))


def hand_matrices(kind, dt, q):
    """F and Q of one model written out (eq. 12-13; Q from filterpy's
    Q_discrete_white_noise), per axis then over [y, z, vy, vz, ay, az]."""
    from filterpy.common import Q_discrete_white_noise

    if kind == "cv":
        F3 = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
        Q3 = np.zeros((3, 3))
        Q3[:2, :2] = Q_discrete_white_noise(dim=2, dt=dt, var=q)
    else:  # ca
        F3 = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        Q3 = Q_discrete_white_noise(dim=3, dt=dt, var=q)
    return np.kron(F3, np.eye(2)), np.kron(Q3, np.eye(2))


@pytest.mark.parametrize("dt", [0.5, 2.0])
def test_model_matrices_are_the_papers_at_any_time_step(dt):
    cfg = config64(dt=np.float64(dt))
    F, Q, H, R = (np.asarray(a) for a in imm.model_matrices(cfg))
    for i, kind in enumerate(cfg.models):
        F_hand, Q_hand = hand_matrices(kind, dt, float(cfg.process_noise[i]))
        np.testing.assert_allclose(F[i], F_hand, atol=1e-15)
        np.testing.assert_allclose(Q[i], Q_hand, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(H, np.eye(2, 6))
    np.testing.assert_allclose(R, 0.05**2 * np.eye(2))


def test_matches_filterpy_with_its_own_matrices_at_half_a_second(jit_step):
    """The fused kernels against filterpy driven by hand-written F and filterpy's
    Q (not the project's model_matrices), at dt = 0.5 s, measurements missing now and then."""
    dt = 0.5
    cfg = config64(dt=np.float64(dt))
    _, zs = manoeuvring_track(7, 80, 0.05)
    state = imm.init(jnp.asarray(zs[0]), cfg)
    filters = []
    for i, kind in enumerate(cfg.models):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.F, kf.Q = hand_matrices(kind, dt, float(cfg.process_noise[i]))
        kf.H, kf.R = np.eye(2, 6), 0.05**2 * np.eye(2)
        kf.x, kf.P = np.array(state.means[i]), np.array(state.covs[i])
        filters.append(kf)
    ref = IMMEstimator(filters, np.array(state.mode_probs), np.array(cfg.transition))
    state = follow_filterpy(ref, state, zs[1:], cfg, jit_step, missing_every=5)
    # the frozen look-ahead at dt 0.5: each model's hand F to the k-th power
    F = [hand_matrices(kind, dt, 0.0)[0] for kind in cfg.models]
    frozen = cfg.replace(prediction="frozen")
    for k in [1, 6]:
        expect = sum(float(state.mode_probs[i]) * (np.linalg.matrix_power(F[i], k) @ np.asarray(state.means[i]))[:2]
                     for i in range(2))
        np.testing.assert_allclose(np.asarray(imm.predict(state, k, frozen)), expect, atol=1e-9)


def test_reflection_off_the_bounds_by_hand():
    # y left the top (3.5) by 0.5, z the bottom (0.5) by 0.3: both mirrored back,
    # their velocities and accelerations negated, the covariance through the same signs
    lo, hi = jnp.asarray([0.5, 0.5]), jnp.asarray([3.5, 2.5])
    m = jnp.asarray([4.0, 0.2, 0.3, -0.2, 0.01, 0.02])
    A = np.arange(36.0).reshape(6, 6) / 36
    P = jnp.asarray(A @ A.T + np.eye(6))
    m2, P2 = imm._reflect(m, P, lo, hi)
    np.testing.assert_allclose(np.asarray(m2), [3.0, 0.8, -0.3, 0.2, -0.01, -0.02], atol=1e-12)
    D = np.diag([-1.0, -1.0, -1.0, -1.0, -1.0, -1.0])
    np.testing.assert_allclose(np.asarray(P2), D @ np.asarray(P) @ D, atol=1e-12)
    # only y out: only y's entries flip sign
    m3, P3 = imm._reflect(jnp.asarray([4.0, 1.0, 0.3, -0.2, 0.01, 0.02]), P, lo, hi)
    np.testing.assert_allclose(np.asarray(m3), [3.0, 1.0, -0.3, -0.2, -0.01, 0.02], atol=1e-12)
    D = np.diag([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(np.asarray(P3), D @ np.asarray(P) @ D, atol=1e-12)
    # inside: unchanged
    m4, P4 = imm._reflect(jnp.asarray([2.0, 1.0, 0.3, -0.2, 0.01, 0.02]), P, lo, hi)
    np.testing.assert_allclose(np.asarray(m4), [2.0, 1.0, 0.3, -0.2, 0.01, 0.02])
    np.testing.assert_allclose(np.asarray(P4), np.asarray(P))


def test_a_bounded_filter_predicts_the_bounce():
    # one constant-velocity model 0.1 m below the top (3.5 m), 0.2 m/s up, dt 1 s, no
    # measurement: the prior would be 0.1 m above the wall; it is mirrored to 0.1 m below,
    # moving down
    cfg = imm.IMMConfig.cv_only(q=1e-4, meas_std=np.float64(0.05), init_std=np.array([0.5, 0.05, 0.01]),
                                dt=np.float64(1.0), bounds=(np.array([0.5, 0.5]), np.array([3.5, 2.5])))
    state = imm.init(jnp.asarray([3.4, 1.0]), cfg)
    state = state.replace(means=state.means.at[0, 2].set(0.2))
    after = imm.step(state, jnp.asarray([0.0, 0.0]), cfg, False)
    np.testing.assert_allclose(np.asarray(after.means[0]), [3.4, 1.0, -0.2, 0.0, 0.0, 0.0], atol=1e-12)
    unbounded = imm.step(state, jnp.asarray([0.0, 0.0]), cfg.replace(bounds=None), False)
    np.testing.assert_allclose(np.asarray(unbounded.means[0]), [3.6, 1.0, 0.2, 0.0, 0.0, 0.0], atol=1e-12)


def test_log_likelihood_is_the_gaussian_log_density():
    S = np.array([[0.05, 0.01], [0.01, 0.03]])
    r = np.array([0.1, -0.2])
    expect = -0.5 * (r @ np.linalg.solve(S, r) + np.log(np.linalg.det(S)) + 2 * np.log(2 * np.pi))
    got = imm._log_likelihood(jnp.asarray(r), imm._cholesky2(jnp.asarray(S)))
    assert float(got) == pytest.approx(expect, abs=1e-12)


@pytest.mark.parametrize("prediction", ["switching", "frozen"])
def test_a_float32_filter_stays_float32_with_float64_enabled(prediction):
    # (this module runs with jax_enable_x64) a filter built from float32 numbers
    # keeps float32 everywhere: nothing silently promotes it to float64
    cfg = imm.IMMConfig(prediction=prediction, rates=np.zeros(2, np.float32))
    z = np.asarray([2.5, 1.5], np.float32)
    state = imm.init(z, cfg)
    state = STEP(STEP(state, z + 0.01, cfg), z, cfg, False)
    assert {a.dtype for a in jax.tree.leaves(state)} == {np.dtype(np.float32)}
    assert {a.dtype for a in imm.model_matrices(cfg)} == {np.dtype(np.float32)}
    assert imm.predict(state, 5, cfg).dtype == jnp.float32
    assert imm.prediction_table(cfg, 8).dtype == jnp.float32
    assert imm.init(np.asarray([2, 1], np.int32), cfg).means.dtype == jnp.float32  # an integer measurement


def test_the_filter_keeps_its_measurements_dtype_whatever_the_config_holds():
    # float64 settings (config64) and float32 measurements: a float32 filter
    cfg = config64()
    z = np.asarray([2.5, 1.5], np.float32)
    state = imm.init(z, cfg)
    state = STEP(state, np.asarray(z, np.float64) + 0.01, cfg)  # a float64 measurement is cast to it
    assert {a.dtype for a in jax.tree.leaves(state)} == {np.dtype(np.float32)}
    assert imm.predict(state, 3, cfg).dtype == jnp.float32
    assert imm.prediction_table(cfg, 8, jnp.float32).dtype == jnp.float32
    assert imm.prediction_table(cfg.replace(prediction="frozen"), 8, jnp.float32).dtype == jnp.float32


@pytest.mark.parametrize("n", [2, 4, 6])
def test_symmetrize_pairs_is_symmetrize_bitwise(n):
    """The pairs form (each off-diagonal pair summed once, mirrored) against
    the whole (P + P') / 2, eager, on batches of unsymmetric matrices whose
    entries span many binades, and once jitted."""
    rng = np.random.default_rng(n)
    P = (rng.standard_normal((3, 5, n, n)) * 10.0 ** rng.integers(-8, 4, (3, 5, n, n))).astype(np.float32)
    full = np.asarray(kalman.symmetrize(jnp.asarray(P)))
    for pairs in (kalman.symmetrize_pairs(jnp.asarray(P)), jax.jit(kalman.symmetrize_pairs)(P)):
        np.testing.assert_array_equal(np.asarray(pairs), full)
    assert not np.array_equal(full, P)  # the inputs were not symmetric already
    np.testing.assert_array_equal(full, np.swapaxes(full, -1, -2))
