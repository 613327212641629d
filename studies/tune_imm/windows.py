"""The windows that studies/tune_imm fits the gate filters on (and that
studies/manoeuvre_bound scores its reference predictors on), and the error
of a filter's prediction over them.

A window: a gate track drawn by ``gates.sample``/``gates.step_one`` for one
pattern, measured as the env measures it (noise, dropout), the filter started
from one measurement at a random point of the track (a gate change), and at
every step j of an approach of L steps (L drawn in ``L_RANGE``) the prediction
L - j steps ahead compared with the true centre at step L, folded into the
gate bounds as the env folds it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import dronegates_jax as dg
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.filters import imm

PRE, WINDOW, L_RANGE = 40, 31, (10, 30)


def tracks(params: dg.EnvParams, key: jax.Array, n: int, pattern: int):
    """n windows of one pattern: measurements z (n, W, 2), their validity
    (n, W), the true centres (n, W, 2) and the crossing step L (n,)."""
    states, z, valid, L = track_states(params, key, n, pattern)
    return z, valid, states.pos, L


def track_states(params: dg.EnvParams, key: jax.Array, n: int, pattern: int):
    """``tracks`` with the gate's whole state at every step of each window
    (GateState, leaves (n, W, ...)) in place of its centre."""
    probs = np.zeros(len(dg.PATTERNS), np.float32)
    probs[pattern] = 1.0
    p = params.replace(pattern_probs=probs)
    k_course, k_start, k_len, k_noise = jax.random.split(key, 4)

    def one(k):
        g = jax.tree.map(lambda a: a[0], gates_lib.sample(k, p))

        def body(g, _):
            g = gates_lib.step_one(g, p)
            return g, g

        return jax.lax.scan(body, g, None, PRE + WINDOW)[1]

    every = jax.vmap(one)(jax.random.split(k_course, n))  # leaves (n, PRE + W, ...)
    t0 = jax.random.randint(k_start, (n,), 0, PRE + 1)
    idx = t0[:, None] + jnp.arange(WINDOW)[None]
    states = jax.tree.map(lambda a: jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1),
                          every)  # leaves (n, W, ...)
    truth = states.pos
    u = jax.random.uniform(k_noise, (n, WINDOW, 3), minval=jnp.finfo(jnp.float32).tiny)
    noise = jnp.sqrt(-2.0 * jnp.log(u[..., :1])) * jnp.concatenate(
        [jnp.cos(2 * jnp.pi * u[..., 1:2]), jnp.sin(2 * jnp.pi * u[..., 1:2])], -1)
    z = truth + params.meas_noise_std * noise
    valid = (u[..., 2] >= params.meas_dropout).at[:, 0].set(True)   # a new gate is always seen
    L = jax.random.randint(k_len, (n,), L_RANGE[0], L_RANGE[1] + 1)
    return states, z, valid, L


def approach_weights(L: jax.Array) -> jax.Array:
    """(n, W): 1 / L on the steps j < L of each window's approach, 0 after (a mean over the approach)."""
    mask = jnp.arange(WINDOW)[None] < L[:, None]
    return mask / jnp.sum(mask, axis=1, keepdims=True)


def crossing_errors(pred: jax.Array, truth: jax.Array, L: jax.Array) -> jax.Array:
    """Mean distance (n,) between the predictions (n, W, 2) at the steps j < L
    of each window and its true centre at step L (truth (n, W, 2))."""
    target = jnp.take_along_axis(truth, L[:, None, None], axis=1)[:, 0]   # (n, 2)
    err = jnp.linalg.norm(pred - target[:, None], axis=-1)
    return jnp.sum(err * approach_weights(L), axis=1)


def window_errors(cfg: imm.IMMConfig | None, params: dg.EnvParams, z, valid, truth, L):
    """Mean distance (n,) between the prediction at each step j < L and the
    true centre at step L (``crossing_errors``), and the mean mode probabilities
    (n, M) over those steps."""
    lo, hi = gates_lib.bounds(params)
    steps = jnp.arange(WINDOW)

    if cfg is None:  # no prediction: the last valid measurement
        def hold(last, zv):
            zj, vj = zv
            last = jnp.where(vj[:, None], zj, last)
            return last, last
        _, pred = jax.lax.scan(hold, z[:, 0], (jnp.swapaxes(z, 0, 1), jnp.swapaxes(valid, 0, 1)))
        pred = jnp.swapaxes(pred, 0, 1)
        probs = jnp.zeros(z.shape[:2] + (0,))
    else:
        table = imm.prediction_table(cfg, WINDOW, z.dtype)  # (W, 3M), shared by every window

        def run(zs, vs, Lw):
            s0 = imm.init(zs[0], cfg)

            def body(s, x):
                zj, vj, j = x
                s = jax.lax.cond(j == 0, lambda: s, lambda: imm.step(s, zj, cfg, vj))
                horizon = jnp.maximum(Lw - j, 0)
                pred = table[horizon] @ imm.weighted_means(s)
                return s, (gates_lib.fold(pred, lo, hi), s.mode_probs)

            return jax.lax.scan(body, s0, (zs, vs, steps))[1]

        pred, probs = jax.vmap(run)(z, valid, L)
    return crossing_errors(pred, truth, L), jnp.einsum("nw,nwm->nm", approach_weights(L), probs)


def dataset(params: dg.EnvParams, key, n: int, gate_mults, patterns) -> list[tuple]:
    """[((gate speed, pattern), tracks(...))] for every gate speed and pattern: n windows each."""
    out = []
    for g in gate_mults:
        for pat in patterns:
            p = params.replace(gate_speed_mult=g)
            out.append(((g, pat), tracks(p, jax.random.fold_in(key, 100 * pat + int(10 * g)), n, pat)))
    return out
