"""Property-based checks over extreme parameters and adversarial actions:
everything stays finite, filter covariances stay symmetric positive
(semi-)definite, the drone is inside the box unless the episode is over, and
success only ever follows every gate in order."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import dronegates_jax as dg
from dronegates_jax.env.geometry import is_inside_boundaries
from dronegates_jax.evaluation.scripted import steer_to_prediction

N, T = 24, 150
POLICIES = ("random", "bang_bang", "into_wall", "scripted", "hover", "huge")


def _action(kind, obs, key, t, params):
    shape = obs.shape[:-1] + (3,)
    return jax.lax.switch(kind, [
        lambda: jax.random.uniform(key, shape, minval=-1.0, maxval=1.0),
        lambda: jnp.where((t % 2) == 0, 1.0, -1.0) * jnp.ones(shape),  # full reversal every step
        lambda: jnp.broadcast_to(jnp.array([0.3, -1.0, 1.0]), shape),
        lambda: steer_to_prediction(obs, params),
        lambda: jnp.zeros(shape),
        lambda: 1e6 * jax.random.normal(key, shape),  # far outside [-1, 1]: must be clipped
    ])


@functools.partial(jax.jit, static_argnums=(0,))
def run(obs_mode, params, kind, key):  # obs_mode: the static cache key (params carries it too)
    keys = jax.random.split(key, N)
    obs, state = jax.vmap(dg.reset, in_axes=(0, None))(keys, params)

    def body(carry, inp):
        obs, state, ok = carry
        t, k = inp
        ka, ks = jax.random.split(k)
        action = _action(kind, obs, ka, t, params)
        obs, new, reward, done, info = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(
            jax.random.split(ks, N), state, action, params)
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(reward))
        if new.filt is not None:
            finite &= jnp.all(jnp.isfinite(new.filt.means)) & jnp.all(jnp.isfinite(new.filt.covs))
            finite &= jnp.all(jnp.isfinite(new.filt.mode_probs))
        inside = is_inside_boundaries(new.pos, params.box_size) | new.done
        success_ok = ~info["success"] | ((new.gates_passed == params.num_gates) & (new.pos[:, 0] >= params.end_x))
        monotone = (new.gates_passed >= state.gates_passed) & (new.gates_passed <= params.num_gates)
        # a gate is counted only on the step its plane is crossed, in order
        order_ok = ~info["gate_passed"] | (new.gates_passed == state.gates_passed + 1)
        ok = {"finite": ok["finite"] & finite, "inside_or_done": ok["inside_or_done"] & jnp.all(inside),
              "success_after_all_gates": ok["success_after_all_gates"] & jnp.all(success_ok),
              "gates_monotone": ok["gates_monotone"] & jnp.all(monotone & order_ok)}
        return (obs, new, ok), None

    true = jnp.ones((), bool)
    ok0 = {"finite": true, "inside_or_done": true, "success_after_all_gates": true, "gates_monotone": true}
    (obs, state, ok), _ = jax.lax.scan(body, (obs, state, ok0), (jnp.arange(T), jax.random.split(key, T)))
    return ok, state


extreme_params = st.fixed_dictionaries({
    "drone_speed_mult": st.floats(0.1, 10.0),
    "gate_speed_mult": st.floats(0.1, 10.0),
    "meas_noise_std": st.one_of(st.just(0.0), st.floats(0.0, 0.5)),
    "meas_dropout": st.floats(0.0, 0.9),
})


@settings(max_examples=30, deadline=None, derandomize=True)
@given(kw=extreme_params, kind=st.integers(0, len(POLICIES) - 1), seed=st.integers(0, 2**31 - 1),
       mode=st.sampled_from(["imm", "cv"]))
def test_extreme_params_and_actions_keep_every_invariant(kw, kind, seed, mode):
    params = dg.EnvParams(obs_mode=mode, **kw).validate()
    ok, state = run(mode, params, kind, jax.random.PRNGKey(seed))
    failed = [name for name, v in ok.items() if not bool(v)]
    assert not failed, (failed, kw, POLICIES[kind])
    covs = np.asarray(state.filt.covs, np.float64)
    np.testing.assert_array_equal(covs, np.swapaxes(covs, -1, -2))
    eig = np.linalg.eigvalsh(covs)
    # positive semi-definite to float32 precision (CV's acceleration block is exactly zero)
    assert np.all(eig >= -1e-5 * np.maximum(eig.max(axis=-1, keepdims=True), 1e-12)), eig.min()
    probs = np.asarray(state.filt.mode_probs)
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-5)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(kw=extreme_params, kind=st.integers(0, len(POLICIES) - 1), seed=st.integers(0, 2**31 - 1),
       mode=st.sampled_from(["none", "oracle"]))
def test_modes_without_a_filter_keep_every_invariant(kw, kind, seed, mode):
    params = dg.EnvParams(obs_mode=mode, **kw).validate()
    ok, state = run(mode, params, kind, jax.random.PRNGKey(seed))
    assert all(bool(v) for v in ok.values()), ({k: bool(v) for k, v in ok.items()}, kw, POLICIES[kind])
