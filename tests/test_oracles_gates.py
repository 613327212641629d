"""The gate kernels against the slow references of tests/oracles.py: the fold
(a gate bounced wall by wall), one step of every motion pattern (integrated
by hand, the manoeuvre's draws hashed by hand), and the roll-out k steps ahead."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

import dronegates_jax as dg
from dronegates_jax.env import fold as fold_lib
from dronegates_jax.env import gates as gl

import oracles as orc
from conftest import jit_reset

EPS32 = float(np.finfo(np.float32).eps)
N_FOLD = 64  # points per fold call: one compile for every case

fold = jax.jit(gl.fold)
remainder = jax.jit(fold_lib.remainder)
step = jax.jit(gl.step)
rollout = jax.jit(jax.vmap(lambda g, k, p: gl.rollout_position(g, k, p), in_axes=(0, None, None)))


def _check_fold(points, box_y, box_z, radius):
    lo32 = np.float32([radius, radius])
    hi32 = np.float32([box_y, box_z]) - lo32  # what gates.bounds gives, in float32
    pts = np.zeros((N_FOLD, 2), np.float32)
    pts[: len(points)] = np.asarray(points, np.float32).reshape(-1, 2)
    got = np.asarray(fold(jnp.asarray(pts), jnp.asarray(lo32), jnp.asarray(hi32)), np.float64)
    lo, hi = lo32.astype(np.float64), hi32.astype(np.float64)
    for p, g in zip(pts[: len(points)].astype(np.float64), got):
        want = orc.fold2(p, lo, hi)
        tol = 8 * EPS32 * (np.abs(p) + 2 * (hi - lo) + hi)
        assert np.all(np.abs(g - want) <= tol), (p, g, want, lo, hi)
        assert np.all(g >= lo - tol) and np.all(g <= hi + tol)  # inside, up to round-off


def _walls_and_multiples(box_y, box_z, radius):
    """Points on the walls, whole spans away from them, and a hair either side."""
    lo = np.float32(radius)
    his = np.float32([box_y, box_z]) - lo
    out = []
    for n in (-5, -2, -1, 0, 1, 2, 3, 7):
        row = []
        for hi in his:
            span = hi - lo
            base = np.float32(lo + n * span)
            row.append([base, np.nextafter(base, np.float32(-100)), np.nextafter(base, np.float32(100))])
        out += [[row[0][i], row[1][i]] for i in range(3)]
    return out


@settings(max_examples=40, deadline=None, derandomize=True)
@given(box_y=st.floats(1.2, 12.0), box_z=st.floats(1.2, 12.0), radius=st.floats(0.05, 0.55),
       points=st.lists(st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)), min_size=1, max_size=N_FOLD - 24))
@example(box_y=5.0, box_z=3.0, radius=0.5, points=[(0.5, 0.5), (4.5, 2.5), (8.5, 4.5), (-3.5, -1.5)])
@example(box_y=5.3, box_z=3.7, radius=0.45, points=[(0.45, 0.45), (4.85, 3.25), (-50.0, 59.0)])
def test_fold_is_a_gate_bounced_wall_by_wall(box_y, box_z, radius, points):
    # spans not powers of two (the default's 4 and 2 are), at the walls, below lo
    # and whole periods away; a reference that walks the bounces in float64
    _check_fold(list(points) + _walls_and_multiples(box_y, box_z, radius), box_y, box_z, radius)


def test_remainder_is_numpy_mod_bitwise_on_spans_not_powers_of_two():
    # NumPy's float32 mod (fmodf, moved up by y where negative): the value
    # remainder promises bit for bit (but for a zero's sign), on spans whose
    # low half (Veltkamp's split) is not zero, x over +-1000 spans, near
    # whole multiples of the span, tiny negatives and the first two spans below 0.
    rng = np.random.default_rng(0)
    for y in [2 * (5.0 - 2 * 0.37), 2 * (3.0 - 2 * 0.55), 0.3, 13.7, 1.0 / 3.0]:
        y = np.float32(y)
        m = rng.integers(-60, 60, 1024).astype(np.float32) * y
        near = m + np.spacing(np.abs(m) + y) * rng.integers(-3, 4, m.size).astype(np.float32)
        x = np.concatenate([rng.uniform(-1, 1, 3072) * rng.choice([1, 3, 30, 1000], 3072) * y, near,
                            -np.logspace(-30, 0, 200) * y, rng.uniform(-2, 0, 1848) * y]).astype(np.float32)
        got = np.asarray(remainder(jnp.asarray(x), jnp.asarray(y)))
        want = np.mod(x, y)
        assert np.array_equal(got, want), (y, x[got != want][:4], got[got != want][:4], want[got != want][:4])


def only(pattern, **kw):
    probs = [0.0] * len(dg.PATTERNS)
    probs[dg.PATTERNS.index(pattern)] = 1.0
    return dg.EnvParams(pattern_probs=probs, **kw)


COURSES = [("static", 1.0, 5.0), ("bounce", 10.0, 5.0), ("bounce", 3.0, 5.3), ("sinusoid", 3.0, 5.0),
           ("circle", 5.0, 5.0), ("manoeuvre", 10.0, 5.0), ("manoeuvre", 1.0, 4.7)]


def _course(pattern, mult, box_y, seed):
    p = only(pattern, gate_speed_mult=mult, box_size=(10.0, box_y, 3.0), spawn_high=(2.0, box_y, 3.0))
    _, s = jit_reset(jax.random.PRNGKey(seed), p)
    return p, s.gates


def test_every_pattern_steps_by_its_own_law():
    # 50 steps of each pattern (x1 to x10, a box side not a power of two), each
    # step against the hand-integrated law of that pattern from the step before
    for pattern, mult, box_y in COURSES:
        p, g = _course(pattern, mult, box_y, 0)
        host = jax.device_get(g)
        for t in range(50):
            ref = [orc.gate_step(orc.gate_dict(host, i), p) for i in range(p.num_gates)]
            g = step(g, p)
            host = jax.device_get(g)
            for i, r in enumerate(ref):
                np.testing.assert_allclose(host.pos[i], r["pos"], atol=2e-5, err_msg=f"{pattern} t={t}")
                np.testing.assert_allclose(host.vel[i], r["vel"], atol=2e-5, err_msg=f"{pattern} t={t}")
                if pattern == "manoeuvre":
                    np.testing.assert_allclose(host.accel[i], r["accel"], atol=1e-5, rtol=1e-4)
                    assert int(host.timer[i]) == r["timer"] and int(host.count[i]) == r["count"]
        if pattern == "manoeuvre":
            assert int(np.sum(host.count)) > 3 * p.num_gates  # the switches were exercised


def test_rollout_position_is_k_steps_of_the_law():
    # the roll-out the observation's truth uses, k steps ahead (many manoeuvre switches at x10)
    for pattern, mult, box_y in COURSES:
        p, g = _course(pattern, mult, box_y, 2)
        host = jax.device_get(g)
        ref = [orc.gate_dict(host, i) for i in range(p.num_gates)]
        for k in (0, 1, 9, 57, 127):
            got = np.asarray(rollout(g, jnp.int32(k), p))
            for i in range(p.num_gates):
                np.testing.assert_allclose(got[i], orc.gate_after(ref[i], k, p), atol=5e-4, err_msg=f"{pattern} k={k}")


def test_a_fractional_horizon_rolls_out_whole_steps():
    # paper mode's k is clipped to max_horizon, which may be fractional (5.5):
    # the roll-out then counts whole steps, 9.5 -> 9, not 10
    p, g = _course("bounce", 3.0, 5.0, 2)
    host = jax.device_get(g)
    got = np.asarray(rollout(g, jnp.float32(9.5), p))
    for i in range(p.num_gates):
        np.testing.assert_allclose(got[i], orc.gate_after(orc.gate_dict(host, i), 9, p), atol=5e-4)
