"""The crossing-time search the step runs (``crossing.bisected_intercept``)
against the exhaustive one (``crossing.intercept`` over every row of
``crossing.predicted_path``), on filter states collected from rollouts: a
slow course where every path is certified monotone (the halving answers) and
fast gates where many are not (the window is searched row by row)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.env import core as env_lib
from dronegates_jax.env import crossing
from dronegates_jax.filters import imm

N, T = 64, 40


def _collect(params, seed):
    """Every state (T x N) of a rollout with forward-biased random actions."""
    def run(key):
        _, s = jax.vmap(dg.reset, in_axes=(0, None))(jax.random.split(key, N), params)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.uniform(ka, (N, 3), minval=-1.0, maxval=1.0) + jnp.array([0.6, 0.0, 0.0])
            s = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, N), s, a, params)[1]
            return s, s

        return jax.lax.scan(body, s, jax.random.split(key, T))[1]

    return jax.jit(run)(jax.random.PRNGKey(seed))


def _compare(params, states):
    """(k of the step's search, k of the exhaustive one, the two centres, the
    certificate, the excess along the window, the window) per state."""
    p = env_lib._as_jax(params)
    cfg = crossing.filter_config(p)

    def one(s):
        k, centre = crossing.bisected_intercept(s, p)
        path = crossing.predicted_path(s, p)
        k_ref = crossing.intercept(path, s, p)
        first, last = crossing.search_window(s, p)
        table = imm.prediction_table(cfg, crossing.HORIZON_GRID)
        weighted = imm.weighted_means(s.filt)
        ks = jnp.arange(crossing.HORIZON_GRID)
        excess = crossing.reach_excess(ks.astype(jnp.float32), crossing.path_rows(table, weighted, ks, *dg.gates.bounds(p)),
                                       s, p)
        size = jnp.max(jnp.abs(table) @ jnp.abs(weighted))
        return (k, k_ref, centre, path[k_ref.astype(jnp.int32)], crossing.monotone(table, weighted, last, p), excess,
                first, last, size)

    live = ~states.done & (states.gates_passed < params.num_gates)
    out = jax.jit(jax.vmap(jax.vmap(one)))(states)
    return [np.asarray(x)[np.asarray(live)] for x in out]


CASES = {"slow": (dg.EnvParams(), 0), "fast": (dg.EnvParams(gate_speed_mult=6.0), 1),
         "slow drone": (dg.SCENARIOS["intercept"].replace(drone_speed_mult=0.5), 2)}


@pytest.fixture(scope="module", params=list(CASES))
def compared(request):
    params, seed = CASES[request.param]
    return request.param, _compare(params, _collect(params, seed))


def test_the_search_finds_the_exhaustive_searchs_crossing_time(compared):
    name, (k, k_ref, centre, centre_ref, certified, *_, size) = compared
    assert k.size > 500
    np.testing.assert_array_equal(k, k_ref)
    # the row read on its own against the matrix product's row: the round-off of a 6-term sum
    assert (np.abs(centre - centre_ref).max(axis=-1) <= 1e-6 * size + 1e-7).all()
    # both searches are exercised where they are meant to be
    if name == "slow":
        assert certified.all()
    else:
        assert 0.05 < certified.mean() < 0.95, certified.mean()


def test_a_certified_path_has_an_excess_that_never_rises_in_its_window(compared):
    _, (_, _, _, _, certified, excess, first, last, _) = compared
    for e, f, l in zip(excess[certified], first[certified], last[certified]):
        assert (np.diff(e[f:l + 1]) <= 0).all()


def test_the_certificate_is_not_given_to_a_path_that_outruns_the_drone():
    # a gate estimated at 0.2 m a step (twice the drone's lateral 0.1 m): no certificate
    p = env_lib._as_jax(dg.EnvParams())
    cfg = crossing.filter_config(p)
    table = imm.prediction_table(cfg, crossing.HORIZON_GRID)
    for v, expect in ((0.2, False), (0.05, True)):
        st = imm.init(jnp.array([2.5, 1.5]), cfg)
        st = st.replace(means=st.means.at[:, 2].set(v))
        assert bool(crossing.monotone(table, imm.weighted_means(st), jnp.int32(40), p)) is expect
