"""Hand-computed cases of the boundary and swept gate tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dronegates_jax.env.geometry import gate_crossing, is_inside_boundaries

BOX = np.array([10.0, 5.0, 3.0], np.float32)  # NumPy: importing a test module starts no JAX backend


@pytest.mark.parametrize("pos,inside", [
    ((0.0, 0.0, 0.0), True), ((10.0, 5.0, 3.0), True), ((5.0, 2.5, 1.5), True),
    ((-0.01, 1.0, 1.0), False), ((5.0, 5.01, 1.0), False), ((5.0, 1.0, 3.001), False), ((10.2, 1, 1), False),
])
def test_is_inside_boundaries(pos, inside):
    assert bool(is_inside_boundaries(jnp.array(pos), BOX)) is inside


def cross(p0, p1, g0=(2.5, 1.5), g1=None, gx=3.5, r=0.5):
    g1 = g0 if g1 is None else g1
    c, p = gate_crossing(jnp.array(p0), jnp.array(p1), jnp.array(g0), jnp.array(g1), gx, r)
    return bool(c), bool(p)


def test_straight_through_centre():
    assert cross((3.4, 2.5, 1.5), (3.6, 2.5, 1.5)) == (True, True)


def test_fast_segment_jumps_over_the_gate_depth():
    # 0.75 m in one step (5x speed): neither end point is near the plane, the segment crosses it.
    assert cross((3.2, 2.5, 1.5), (3.95, 2.5, 1.5)) == (True, True)
    assert cross((3.2, 3.5, 1.5), (3.95, 3.5, 1.5)) == (True, False)  # 1 m off the centre: a hit


def test_crossing_point_is_interpolated():
    # From y = 3.3 to y = 2.5 over x 3.0 -> 4.0: at x = 3.5 the drone is at y = 2.9, 0.4 m
    # from the centre (inside r = 0.5), although the start is 0.8 m off.
    assert cross((3.0, 3.3, 1.5), (4.0, 2.5, 1.5)) == (True, True)
    # The opposite diagonal reaches the plane at y = 3.1: 0.6 m off, a hit.
    assert cross((3.0, 3.7, 1.5), (4.0, 2.5, 1.5)) == (True, False)


def test_gate_motion_during_the_step_is_interpolated():
    # The ring moves from y = 1.8 to 2.8 during the step; at the crossing (s = 0.5) it is at 2.3,
    # 0.2 m from a drone flying straight along y = 2.5; the end positions alone are 0.7 / 0.3 m off.
    assert cross((3.3, 2.5, 1.5), (3.7, 2.5, 1.5), g0=(1.8, 1.5), g1=(2.8, 1.5)) == (True, True)
    # Same ring motion, drone at y = 1.6: 0.7 m from the interpolated centre, although the ring
    # started 0.2 m from it.
    assert cross((3.3, 1.6, 1.5), (3.7, 1.6, 1.5), g0=(1.8, 1.5), g1=(2.8, 1.5)) == (True, False)


def test_radius_boundary_and_no_crossing_cases():
    assert cross((3.4, 3.0, 1.5), (3.6, 3.0, 1.5)) == (True, True)  # exactly on the ring: passes
    assert cross((3.0, 2.5, 1.5), (3.4, 2.5, 1.5)) == (False, False)  # stops short
    assert cross((3.6, 2.5, 1.5), (3.4, 2.5, 1.5)) == (False, False)  # backwards
    assert cross((3.4, 2.5, 1.5), (3.4, 2.5, 1.5)) == (False, False)  # hovering
    assert cross((3.4, 2.5, 1.5), (3.5, 2.5, 1.5)) == (True, True)  # touching the plane counts once
    assert cross((3.5, 2.5, 1.5), (3.7, 2.5, 1.5)) == (False, False)  # ...and not again



def test_a_segment_that_does_not_cross_divides_by_nothing():
    # hovering on the plane: dx = 0; the crossing fraction must not be computed from it
    # (a 0 / 0 there would be a NaN: jax_debug_nans raises on one)
    with jax.debug_nans(True):
        for p in [(3.5, 2.5, 1.5), (0.0, 0.0, 0.0)]:
            c, ps = gate_crossing(jnp.array(p), jnp.array(p), jnp.zeros(2), jnp.zeros(2), jnp.float32(p[0]), 0.5)
            assert (bool(c), bool(ps)) == (False, False)


def test_inside_boundaries_is_per_position_over_a_batch():
    pos = np.array([[5.0, 2.5, 1.5], [5.0, 5.5, 1.5], [0.0, 0.0, 0.0], [-0.1, 1.0, 1.0]], np.float32)
    np.testing.assert_array_equal(np.asarray(is_inside_boundaries(pos, BOX)), [True, False, True, False])
    grid = np.broadcast_to(pos, (2, 4, 3))  # any leading shape
    assert np.asarray(is_inside_boundaries(grid, BOX)).shape == (2, 4)
