"""Gate motion: every pattern stays in the box, moves at the configured speed,
is re-drawn at reset, and follows its own law."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax import gates as gl

N, T = 512, 400


def only(pattern: str, **kw) -> dg.EnvParams:
    probs = [0.0] * len(dg.PATTERNS)
    probs[dg.PATTERNS.index(pattern)] = 1.0
    return dg.EnvParams(pattern_probs=probs, **kw)


def trajectories(params):
    @jax.jit
    def run(key):
        g = jax.vmap(gl.sample, in_axes=(0, None))(jax.random.split(key, N), params)
        def body(g, _):
            g2 = jax.vmap(gl.step, in_axes=(0, None))(g, params)
            return g2, g2.pos
        _, pos = jax.lax.scan(body, g, None, length=T)
        return g, pos  # pos (T, N, G, 2)
    g0, pos = run(jax.random.PRNGKey(0))
    return g0, np.concatenate([np.asarray(g0.pos)[None], np.asarray(pos)])


@pytest.mark.parametrize("pattern", dg.PATTERNS)
@pytest.mark.parametrize("mult", [1.0, 10.0])
def test_pattern_stays_inside_and_keeps_its_speed(pattern, mult):
    p = only(pattern, gate_speed_mult=mult)
    g0, pos = trajectories(p)
    lo, hi = (np.asarray(b) for b in gl.bounds(p))
    assert np.all(pos >= lo - 1e-5) and np.all(pos <= hi + 1e-5)
    assert np.all(np.asarray(g0.pattern) == dg.PATTERNS.index(pattern))
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1)  # m per 1 s step
    s = 0.03 * mult
    if pattern == "static":
        assert speed.max() == 0.0
    else:
        assert speed.max() <= s * (1 + 1e-3)  # never faster than the gate speed
        assert np.median(speed) > 0.3 * s  # ...and actually moving
    if pattern == "circle":  # constant speed (a chord is a little shorter than its arc)
        assert np.percentile(speed, 5) > 0.8 * s
    if pattern == "bounce":  # constant speed but on the steps that fold at a wall
        assert np.median(speed) > 0.99 * s


def test_bounce_is_a_straight_line_between_walls():
    p = only("bounce")
    _, pos = trajectories(p)
    d = np.diff(pos[:, :, 0], axis=0)  # gate 0, (T, N, 2)
    dd = np.abs(np.diff(d, axis=0)).max(axis=-1)
    # velocity is constant except at the few steps with a bounce
    assert np.mean(dd < 1e-6) > 0.95


def test_manoeuvre_has_piecewise_constant_acceleration_that_switches():
    p = only("manoeuvre")
    _, pos = trajectories(p)
    v = np.diff(pos[:, :, 0], axis=0)
    a = np.diff(v, axis=0)  # (T-2, N, 2)
    jumps = np.abs(np.diff(a, axis=0)).max(axis=-1) > 1e-6  # acceleration changed
    rate = jumps.mean()
    # switches every 4..15 steps (plus bounces): a change on roughly 1 step in 10
    assert 0.04 < rate < 0.35
    assert np.abs(a).max() > 1e-4  # it really accelerates


def test_reset_redraws_every_gate():
    p = dg.EnvParams()
    g = jax.vmap(gl.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(1), 4000), p)
    pos = np.asarray(g.pos)
    lo, hi = (np.asarray(b) for b in gl.bounds(p))
    assert np.all(pos >= lo - 1e-6) and np.all(pos <= hi + 1e-6)
    # Positions spread across the whole allowed range, independently per gate.
    for axis in range(2):
        assert pos[..., axis].min() < lo[axis] + 0.1 and pos[..., axis].max() > hi[axis] - 0.1
    assert abs(np.corrcoef(pos[:, 0, 0], pos[:, 1, 0])[0, 1]) < 0.1
    counts = np.bincount(np.asarray(g.pattern).ravel(), minlength=5) / g.pattern.size
    np.testing.assert_allclose(counts, 0.2, atol=0.02)


def test_gate_speed_multiplier_applies_without_resampling():
    p1 = only("bounce")
    g = gl.sample(jax.random.PRNGKey(2), p1)
    lo, hi = gl.bounds(p1)
    g = g.replace(pos=jnp.broadcast_to(0.5 * (lo + hi), g.pos.shape))  # away from the walls: no bounce
    a = gl.step(g, p1).pos - g.pos
    b = gl.step(g, p1.replace(gate_speed_mult=2.0)).pos - g.pos
    np.testing.assert_allclose(b, 2 * a, rtol=1e-4, atol=1e-7)
