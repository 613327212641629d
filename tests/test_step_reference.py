"""The rewritten env step against the frozen one it replaced (tests/reference_1e9cd85):
observations, rewards, outcomes, the crossing time and the next state,
bitwise, on states the reference itself collected; the observation's
predicted centre within the round-off of a 6-term dot product.

Each case rolls a batch of episodes forward with the reference (forward-biased
random actions, every gate pattern drawn, the given gate speed, sensor noise
and dropout) and at every step feeds the same state, key and action to both
steps. Bitwise equality is asked of everything (observations, rewards,
outcomes, the crossing time, the next state) but the true centre at the
crossing time, which only ``info["pred_error"]`` sees: ``gates.rollout_position``
carries only what the position needs, takes a circle's sin / cos once at
the end and draws a manoeuvre's segments ahead; where the compiled
reference rounds a manoeuvre's switch or a circle's sin differently (at the
switches checked, a NumPy float32 replay of ``step_one``'s formula agrees
with the rewrite), the two drift apart by float32 round-off, so that error
is compared within one float32 spacing of the box's size per step of the
crossing time (the drift grows with the steps rolled forward). The
predicted centre is read row by row (``crossing.path_rows``: one dot
product per row) where the reference took rows of one matrix product,
which sums in another order: the slots that carry it (PREDICTED_GATE,
the y, z of CROSSING_OFFSET, LATERAL_SHORTFALL) are compared within 1e-6
of the sum of the dot product's terms' sizes (the filter's state itself,
bitwise), the crossing time still bitwise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from conftest import XLA_DEFAULTS
from dronegates_jax.constants import CROSSING_OFFSET, LATERAL_SHORTFALL, OBS_SIZE, PREDICTED_GATE
from dronegates_jax.env import crossing
from dronegates_jax.filters import imm
from reference_1e9cd85 import env as ref_env

N, T = 192, 48  # 576 gates a step: more than masked.MIN_CHUNK, so the gates' masked library calls run chunked


def _rollouts(params, n=N, t=T, seed=0):
    """(reference outputs, rewritten outputs) stacked over t steps of n envs."""
    new_def = jax.tree.structure(jax.eval_shape(lambda k: dg.reset(k, params)[1], jax.random.PRNGKey(0)))
    as_new = lambda s: jax.tree.unflatten(new_def, jax.tree.leaves(s))  # noqa: E731
    step_r = jax.vmap(ref_env.step, in_axes=(0, 0, 0, None))
    step_n = jax.vmap(dg.step, in_axes=(0, 0, 0, None))

    def run(key, params):
        keys = jax.random.split(key, n)
        obs_r, s = jax.vmap(ref_env.reset, in_axes=(0, None))(keys, params)
        obs_n, s_n = jax.vmap(dg.reset, in_axes=(0, None))(keys, params)
        first = (obs_r, obs_n, jax.tree.leaves(s), jax.tree.leaves(s_n), jax.vmap(lambda s: _dot_size(s, params))(s_n))

        def body(s, k):
            ka, ks = jax.random.split(k)
            action = jax.random.uniform(ka, (n, 3), minval=-1.0, maxval=1.0) + jnp.array([0.6, 0.0, 0.0])
            keys = jax.random.split(ks, n)
            out_r = step_r(keys, s, action, params)
            out_n = step_n(keys, as_new(s), action, params)
            return out_r[1], (out_r, out_n)

        _, (out_r, out_n) = jax.lax.scan(body, s, jax.random.split(key, t))
        return first, out_r, out_n, jax.vmap(jax.vmap(lambda s: _dot_size(as_new(s), params)))(out_n[1])

    # At XLA's defaults, as training and the benchmarks compile the step: the
    # suite's faster level-1 backend contracts products into FMAs where the
    # surrounding program allows, so two programs holding the same filter
    # code may round it differently there (a few ulps in the filter's state).
    key = jax.random.PRNGKey(seed)
    return jax.jit(run).lower(key, params).compile(XLA_DEFAULTS)(key, params)


def _dot_size(state, params) -> jax.Array:
    """Largest sum of |terms| (m) of the dot products a predicted centre may be
    read from (any row of the path), or 0 where the mode has no filter path."""
    if params.obs_mode not in ("imm", "cv") or params.horizon_mode != "intercept":
        return jnp.zeros(())
    table = imm.prediction_table(crossing.filter_config(params), crossing.HORIZON_GRID)
    return jnp.max(jnp.abs(table) @ jnp.abs(imm.weighted_means(state.filt)))


PRED_SLOTS = np.zeros(OBS_SIZE, bool)
PRED_SLOTS[PREDICTED_GATE] = PRED_SLOTS[CROSSING_OFFSET.start + 1:CROSSING_OFFSET.stop] = True
PRED_SLOTS[LATERAL_SHORTFALL] = True


def _same_obs(a, b, size, params, what):
    """Observations: bitwise but for the slots carrying the predicted centre,
    those within 1e-6 x ``size`` m (the dot product's terms), in the slots' units
    (2 m / box; the shortfall is 1-Lipschitz in the centre, / box y)."""
    a, b = np.asarray(a), np.asarray(b)
    _same(a[..., ~PRED_SLOTS], b[..., ~PRED_SLOTS], what)
    scale = 2.0 / float(np.min(np.asarray(params.box_size)[1:])) * 1.5  # the shortfall's norm mixes y and z
    tol = 1e-6 * np.asarray(size)[..., None] * scale + 1e-7
    err = np.abs(a[..., PRED_SLOTS] - b[..., PRED_SLOTS])
    assert (err <= tol).all(), f"{what}: predicted-centre slots off by up to {err.max():.3g} (bound {tol.max():.3g})"


def _same(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, what
    bad = ~((a == b) | (np.isnan(a) & np.isnan(b))) if a.dtype.kind == "f" else a != b
    assert not bad.any(), f"{what}: {bad.sum()} of {bad.size} differ, e.g. {a[bad][:3]} vs {b[bad][:3]}"


_SLOW = pytest.mark.slow  # the default suite keeps one case per filter mode and the wide window
CASES = [  # (scenario, obs mode, gate speed multiplier, extra changes)
    ("paper", "imm", 1.0, {}),
    pytest.param("paper", "cv", 3.0, {"meas_dropout": 0.3}, marks=_SLOW),
    ("paper", "none", 10.0, {"meas_noise_std": 0.05}),
    pytest.param("paper", "oracle", 5.0, {}, marks=_SLOW),
    pytest.param("intercept", "imm", 2.0, {}, marks=_SLOW),
    ("intercept", "cv", 1.0, {}),
    pytest.param("intercept", "none", 1.0, {"drone_speed_mult": 0.5}, marks=_SLOW),
    ("intercept", "imm", 10.0, {"drone_speed_mult": 0.4, "meas_dropout": 0.8}),
]


@pytest.mark.parametrize("scenario,mode,gate_mult,changes", CASES)
def test_the_step_equals_the_reference(scenario, mode, gate_mult, changes):
    params = dg.SCENARIOS[scenario].replace(obs_mode=mode, gate_speed_mult=gate_mult, **changes)
    first, (obs_r, s_r, r_r, d_r, i_r), (obs_n, s_n, r_n, d_n, i_n), size = _rollouts(params)
    _same_obs(first[0], first[1], first[4], params, "reset obs")
    for a, b in zip(first[2], first[3]):
        _same(a, b, "reset state")
    _same_obs(obs_r, obs_n, size, params, "obs")
    _same(r_r, r_n, "reward")
    _same(d_r, d_n, "done")
    for name in i_r:
        if name in ("pred_error", "pred_error_rel"):
            drift = float(crossing.HORIZON_GRID * np.spacing(np.max(np.asarray(params.box_size, np.float32))))
            np.testing.assert_allclose(np.asarray(i_n[name]), np.asarray(i_r[name]), rtol=0, atol=drift, err_msg=name)
        else:
            _same(i_r[name], i_n[name], f"info[{name}]")
    for a, b in zip(jax.tree.leaves(s_r), jax.tree.leaves(s_n)):
        _same(a, b, "state")
    # the cases reach what they are meant to: episodes end every way, crossing times vary
    outcomes = set(np.asarray(i_r["outcome"]).ravel().tolist())
    assert len(outcomes) >= 3, outcomes
    assert len(np.unique(np.asarray(i_r["horizon"]))) > 10


def test_remainder_is_jnp_mod_bitwise():
    """gates.remainder against jnp.mod on spans that are and are not powers of
    two, x over +-1000 spans, near multiples of the span and tiny negatives."""
    from dronegates_jax.env import gates

    rng = np.random.default_rng(0)
    f = jax.jit(lambda x, y: (gates.remainder(x, y), jnp.mod(x, y)))
    for y in [8.0, 4.0, 2 * (5.0 - 2 * 0.37), 2 * (3.0 - 2 * 0.55), 0.3, 13.7, 1.0 / 3.0]:
        y = np.float32(y)
        m = rng.integers(-60, 60, 20000).astype(np.float32) * y
        near = m + rng.normal(0, 1, m.size).astype(np.float32) * np.spacing(np.abs(m) + y) * rng.integers(0, 4, m.size)
        x = np.concatenate([(rng.uniform(-1, 1, 20000) * rng.choice([1, 3, 30, 1000], 20000) * y),
                            near, y * np.float32([-1, -0.5, 0, 1, 2, -2]), -np.logspace(-30, 0, 200)]).astype(np.float32)
        a, b = (np.asarray(v) for v in f(jnp.asarray(x), jnp.asarray(y)))
        _same(a, b, f"remainder, span {y}")


@pytest.mark.parametrize("mult,interval", [(1.0, (4.0, 15.0)), (10.0, (1.0, 2.0))])
def test_rollout_position_is_step_one_k_times(mult, interval):
    """The rollout against step_one iterated k times (lax.scan), k = 0..100:
    bitwise for the static, bounce and sinusoid patterns; the circle and the
    manoeuvre within 1e-5 m (float32 round-off: the two compiled programs
    round a circle's final sin / cos and a manoeuvre's switch differently,
    see the module's docstring)."""
    from dronegates_jax.env import core as env_lib
    from dronegates_jax.env import gates

    p = env_lib._as_jax(dg.EnvParams(gate_speed_mult=mult, manoeuvre_interval=np.float32(interval)))
    g = jax.vmap(gates.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(int(mult)), 512), p)
    g = jax.tree.map(lambda a: a[:, 0], g)
    K = 101

    def truth(g):
        return jax.lax.scan(lambda g, _: (gates.step_one(g, p), g.pos), g, None, K)[1]  # (K, 2): k = 0..K-1

    def fast(g):
        return jax.vmap(lambda k: gates.rollout_position(g, k, p))(jnp.arange(K, dtype=jnp.float32))

    # at XLA's defaults, as the step is compiled for training (see _rollouts)
    want, got = (np.asarray(jax.jit(jax.vmap(f)).lower(g).compile(XLA_DEFAULTS)(g)) for f in (truth, fast))
    loose = np.isin(np.asarray(g.pattern), [gates.CIRCLE, gates.MANOEUVRE])
    _same(got[~loose], want[~loose], "rollout, static / bounce / sinusoid")
    np.testing.assert_allclose(got[loose], want[loose], rtol=0, atol=1e-5)
