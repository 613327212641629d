"""Shared fixtures: jitted functions compiled once per session, and a way to
build hand-made states for exact cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg

# Every EnvParams passed as an argument, so one compile serves all values.
jit_reset = jax.jit(dg.reset)
jit_step = jax.jit(dg.step)


def static_params(**kw) -> dg.EnvParams:
    """Static gates and a perfect sensor: every number in a case can be computed by hand."""
    base = dict(pattern_probs=(1.0, 0.0, 0.0, 0.0, 0.0), meas_noise_std=0.0)
    base.update(kw)
    return dg.EnvParams(**base)


def hand_state(params: dg.EnvParams, pos, gate_yz=((2.5, 1.5),) * 3, gates_passed=0, steps=0):
    """A state with the drone at pos and static gates at gate_yz (one (y, z) per gate)."""
    _, state = jit_reset(jax.random.PRNGKey(0), params)
    g = state.gates.replace(pos=jnp.asarray(gate_yz, jnp.float32), pattern=jnp.zeros(len(gate_yz), jnp.int32))
    idx = min(gates_passed, len(gate_yz) - 1)
    return state.replace(pos=jnp.asarray(pos, jnp.float32), gates=g,
                         gates_passed=jnp.asarray(gates_passed, jnp.int32),
                         steps=jnp.asarray(steps, jnp.int32), meas=jnp.asarray(gate_yz[idx], jnp.float32))


@pytest.fixture(scope="session")
def key():
    return jax.random.PRNGKey(0)


def tree_allclose(a, b, **kw):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), **kw)
