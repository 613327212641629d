"""masked_map: under vmap (one level or two, chunked or whole) it gives, where
the mask holds, bitwise what evaluating everywhere gives; and the gates'
step, which draws and takes sin / cos through it, is the same vmapped over a
batch large enough to be chunked as mapped one env at a time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.env import gates
from dronegates_jax.env.masked import MIN_CHUNK, masked_map


def _fn(x, a):
    return jnp.sin(x) * a, jnp.stack([jnp.cos(x), jnp.sqrt(jnp.abs(x))])


def _masked(x, a, m):
    return masked_map(_fn, m, x, a)


@pytest.mark.parametrize("shape", [(), (3,), (MIN_CHUNK,), (4 * MIN_CHUNK + 7,), (5, 3 * MIN_CHUNK // 2)])
@pytest.mark.parametrize("rate", [0.0, 0.02, 0.4, 1.0])
def test_masked_map_equals_evaluating_everywhere(shape, rate):
    kx, km = jax.random.split(jax.random.PRNGKey(len(shape) + int(100 * rate)))
    x = 20.0 * jax.random.normal(kx, shape)
    m = jax.random.uniform(km, shape) < rate
    fn = _masked
    for _ in shape:
        fn = jax.vmap(fn, in_axes=(0, None, 0))  # the setting a stays unbatched, as params do
    got_s, got_v = jax.jit(fn)(x, jnp.float32(1.5), m)
    want_s, want_v = jax.jit(lambda x: jax.vmap(_fn, in_axes=(0, None))(x.reshape(-1), jnp.float32(1.5)))(x)
    mask = np.asarray(m).reshape(-1)
    assert got_s.shape == shape and got_v.shape == shape + (2,)
    np.testing.assert_array_equal(np.asarray(got_s).reshape(-1)[mask], np.asarray(want_s)[mask])
    np.testing.assert_array_equal(np.asarray(got_v).reshape(-1, 2)[mask], np.asarray(want_v)[mask])


def test_masked_map_unbatched_is_fn():
    out = jax.jit(_masked)(jnp.float32(0.7), jnp.float32(2.0), jnp.bool_(True))
    want = _fn(jnp.float32(0.7), jnp.float32(2.0))
    np.testing.assert_array_equal(out[0], want[0])
    np.testing.assert_array_equal(out[1], want[1])


def test_gate_step_batched_equals_one_env_at_a_time():
    """1,024 envs x 3 gates (chunked: > MIN_CHUNK elements), every pattern,
    40 steps: vmap over envs against lax.map (each env unbatched, evaluated
    everywhere), leaf by leaf, bitwise."""
    params = dg.EnvParams(gate_speed_mult=3.0)
    keys = jax.random.split(jax.random.PRNGKey(3), 1024)

    def run(one_env_at_a_time: bool):
        over = (lambda f, *xs: jax.lax.map(lambda a: f(*a), xs)) if one_env_at_a_time else \
            (lambda f, *xs: jax.vmap(f)(*xs))
        g = over(lambda k: gates.sample(k, params), keys)
        step = lambda g, _: (over(lambda x: gates.step(x, params), g),) * 2  # noqa: E731
        return jax.lax.scan(step, g, None, 40)[1]

    batched, mapped = jax.jit(lambda: run(False))(), jax.jit(lambda: run(True))()
    assert {int(p) for p in np.unique(np.asarray(batched.pattern))} == set(range(len(gates.PATTERNS)))
    assert int(jnp.sum(batched.count[-1] - batched.count[0])) > 1000  # manoeuvre switches were drawn
    for name, a, b in zip(batched.__dataclass_fields__, jax.tree.leaves(batched), jax.tree.leaves(mapped)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
