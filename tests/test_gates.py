"""Gate motion: every pattern stays in the box, moves at the configured speed,
is re-drawn at reset, and follows its own law."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.env import gates as gl

N, T = 128, 400


def only(pattern: str, **kw) -> dg.EnvParams:
    probs = [0.0] * len(dg.PATTERNS)
    probs[dg.PATTERNS.index(pattern)] = 1.0
    return dg.EnvParams(pattern_probs=probs, **kw)


# EnvParams an argument, not a closure: one compile serves every pattern and speed of a shape.
sample, step, step_one = jax.jit(gl.sample), jax.jit(gl.step), jax.jit(gl.step_one)


@functools.partial(jax.jit, static_argnames=("n", "steps"))
def tracks(key, params, n, steps):
    """n fresh courses (leaves (n, G, ...)) and their next ``steps`` states (leaves (steps, n, G, ...))."""
    g = jax.vmap(gl.sample, in_axes=(0, None))(jax.random.split(key, n), params)

    def body(g, _):
        g2 = jax.vmap(gl.step, in_axes=(0, None))(g, params)
        return g2, g2

    return g, jax.lax.scan(body, g, None, length=steps)[1]


def trajectories(params):
    g0, gs = tracks(jax.random.PRNGKey(0), params, n=N, steps=T)
    return g0, np.concatenate([np.asarray(g0.pos)[None], np.asarray(gs.pos)])  # pos (T + 1, N, G, 2)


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
    g = jax.jit(jax.vmap(gl.sample, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(1), 4000), p)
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
    g = sample(jax.random.PRNGKey(2), p1)
    lo, hi = gl.bounds(p1)
    g = g.replace(pos=jnp.broadcast_to(0.5 * (lo + hi), g.pos.shape))  # away from the walls: no bounce
    a = step(g, p1).pos - g.pos
    b = step(g, p1.replace(gate_speed_mult=2.0)).pos - g.pos
    np.testing.assert_allclose(b, 2 * a, rtol=1e-4, atol=1e-7)


# --- each pattern's own law, off the default course (dt 0.5 s, 2 gates, another box) -------

ODD = dict(dt=0.5, box_size=(8.0, 4.0, 2.5), spawn_high=(2.0, 4.0, 2.5), gate_x=(3.0, 5.0), end_x=7.5,
           gate_radius=0.4, gate_speed_mult=2.0)
S, DT = 0.03 * 2.0, 0.5  # gate speed m/s, step s


def odd_run(pattern, steps=120, n=64):
    p = only(pattern, **ODD).validate()
    g0, gs = tracks(jax.random.PRNGKey(4), p, n=n, steps=steps)
    pos = np.concatenate([np.asarray(g0.pos)[None], np.asarray(gs.pos)]).astype(np.float64)  # (T+1, n, 2, 2)
    assert pos.shape[2] == 2  # two gates
    # the ring inside the box: centre within radius 0.4 of every wall of the 4 x 2.5 m cross-section
    assert pos[..., 0].min() >= 0.4 - 1e-5 and pos[..., 0].max() <= 4.0 - 0.4 + 1e-5
    assert pos[..., 1].min() >= 0.4 - 1e-5 and pos[..., 1].max() <= 2.5 - 0.4 + 1e-5
    return jax.tree.map(np.asarray, g0), pos


def test_sinusoid_moves_on_a_line_through_its_anchor_at_peak_speed_s():
    g0, pos = odd_run("sinusoid")
    t = np.arange(pos.shape[0])[:, None, None]
    # x(t) = anchor + A sin(phase0 + (s / A) t) u: the peak speed is s
    phase = g0.phase[None] + S / g0.size[None] * DT * t
    expect = g0.anchor[None] + (g0.size[None] * np.sin(phase))[..., None] * g0.unit[None]
    np.testing.assert_allclose(pos, expect, atol=2e-4)
    assert (g0.size >= 0.3 - 1e-6).all() and (g0.size <= 1.0 + 1e-6).all()


def test_circle_keeps_its_radius_and_turns_at_s_over_radius():
    g0, pos = odd_run("circle")
    r = np.linalg.norm(pos - g0.anchor[None], axis=-1)
    np.testing.assert_allclose(r, np.broadcast_to(g0.size, r.shape), atol=1e-4)
    t = np.arange(pos.shape[0])[:, None, None]
    angle = g0.phase[None] + g0.spin[None] * S / g0.size[None] * DT * t
    expect = g0.anchor[None] + g0.size[None, ..., None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    np.testing.assert_allclose(pos, expect, atol=3e-4)
    assert set(np.unique(g0.spin)) == {-1.0, 1.0}


def test_bounce_moves_s_dt_a_step_in_a_straight_line_between_reflections():
    g0, pos = odd_run("bounce")
    d = np.diff(pos, axis=0)
    step = np.linalg.norm(d, axis=-1)
    lo, hi = np.array([0.4, 0.4]), np.array([3.6, 2.1])
    # a step that ends away from every wall (and started away from one) is a plain s * dt move
    clear = (np.abs(pos[1:] - lo).min(-1) > S * DT) & (np.abs(pos[1:] - hi).min(-1) > S * DT)
    clear &= (np.abs(pos[:-1] - lo).min(-1) > S * DT) & (np.abs(pos[:-1] - hi).min(-1) > S * DT)
    assert clear.mean() > 0.9
    np.testing.assert_allclose(step[clear], S * DT, rtol=1e-4)
    # the first step is along the drawn direction
    np.testing.assert_allclose(d[0][clear[0]], (S * DT * g0.unit)[clear[0]], atol=1e-5)
    # between reflections the direction is constant: consecutive clear steps are equal
    both = clear[1:] & clear[:-1]
    np.testing.assert_allclose(d[1:][both], d[:-1][both], atol=1e-5)


def test_manoeuvre_integrates_a_piecewise_constant_acceleration():
    p = only("manoeuvre", **ODD)
    g = jax.tree.map(lambda a: a[0], sample(jax.random.PRNGKey(3), p))
    # by hand, one step: velocity s * unit, acceleration s * accel (m/s^2), kinematics of dt
    g = g.replace(pos=jnp.asarray([2.0, 1.2]), unit=jnp.asarray([0.6, -0.2]), accel=jnp.asarray([-0.4, 0.3]),
                  timer=jnp.int32(5))
    g1 = step_one(g, p)
    v, a = S * np.array([0.6, -0.2]), S * np.array([-0.4, 0.3])
    np.testing.assert_allclose(g1.pos, np.array([2.0, 1.2]) + v * DT + 0.5 * a * DT**2, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g1.unit) * S, v + a * DT, atol=1e-6)
    np.testing.assert_allclose(g1.vel, (np.asarray(g1.pos) - [2.0, 1.2]) / DT, atol=1e-5)
    assert int(g1.timer) == 4
    # over a run: the second difference of position (s * accel * dt^2) is constant between
    # switches, changes now and then, and the speed never exceeds s
    g0, pos = odd_run("manoeuvre")
    v = np.diff(pos, axis=0) / DT
    assert np.linalg.norm(v, axis=-1).max() <= S * (1 + 1e-3)
    acc = np.diff(v, axis=0) / DT
    changed = np.abs(np.diff(acc, axis=0)).max(-1) > 1e-4
    assert 0.03 < changed.mean() < 0.4 and np.abs(acc).max() > 1e-3
