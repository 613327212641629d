"""Tune the gate filters' noises, rates and transition matrix by gradient descent.

    python -m studies.tune_imm.run [--scenario paper] [--gate-mults 1 3] [--models cv ca harmonic] [--steps 300]

The filter is a differentiable JAX function, so its parameters are fitted
(optax Adam on log-parameters and transition-matrix logits) to minimise the
error of its prediction at the crossing time over the env's own gate motion:
gate tracks drawn by ``gates.sample``/``gates.step`` for the scenario's
pattern mix at each gate speed, measured as the env measures them (noise,
dropout), the filter started from one measurement at a random point of the
track (a gate change), and at every step of a window of L steps (L drawn in
[10, 30], the approach to a gate) the prediction L - j steps ahead compared
with the true centre at the window's end, folded into the gate bounds as the
env folds it. The ``cv`` mode's single filter is fitted the same way, so
the comparison is always against the best-tuned CV filter.

Two further terms make a fit answer for the mode probabilities and a pattern's
ratio: ``--target manoeuvre=0.85`` holds that pattern's imm / cv error ratio to
0.85 instead of 1 (under the same hinge), ``--separation W`` adds W x the
shortfall of the CA mode's mean probability on manoeuvre above bounce from
``--sep-target`` at each gate speed. ``--patterns manoeuvre --models ca`` fits
one model on one pattern alone: what the model can do when the pattern is
known (a ceiling for the IMM on it). ``--out NAME`` names the results file.

Prints the fitted values (as EnvParams fields) and the error per pattern before
and after, beside no prediction; saves studies/tune_imm/results/tune_imm_<scenario>.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


import jax
import jax.numpy as jnp
import numpy as np
import optax

import dronegates_jax as dg
from benchmarks._common import machine, results_writer
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.filters import imm
from dronegates_jax.env.core import filter_config

save_results = results_writer(__file__)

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


# --- parameters <-> EnvParams -------------------------------------------------------


def to_theta(params: dg.EnvParams, mode: str) -> dict:
    if mode == "cv":
        return {"log_q": jnp.log(jnp.reshape(params.cv_q, (1,)))}
    T = jnp.asarray(params.imm_transition)
    rates = jnp.asarray(params.imm_rates)
    return {"log_q": jnp.log(jnp.asarray(params.imm_q)), "logits": jnp.log(T),
            "log_rates": jnp.log(jnp.where(rates > 0, rates, 1.0))}


def from_theta(params: dg.EnvParams, mode: str, theta: dict) -> dg.EnvParams:
    if mode == "cv":
        return params.replace(cv_q=jnp.exp(theta["log_q"][0]))
    rated = jnp.asarray([m != "cv" for m in params.imm_models])
    return params.replace(imm_q=jnp.exp(theta["log_q"]), imm_transition=jax.nn.softmax(theta["logits"], axis=1),
                          imm_rates=jnp.where(rated, jnp.exp(theta["log_rates"]), 0.0))


def dataset(params: dg.EnvParams, key, n: int, gate_mults, patterns) -> list[tuple]:
    out = []
    for g in gate_mults:
        for pat in patterns:
            p = params.replace(gate_speed_mult=g)
            out.append(((g, pat), tracks(p, jax.random.fold_in(key, 100 * pat + int(10 * g)), n, pat)))
    return out


def evaluate(params: dg.EnvParams, mode: str, data) -> dict:
    """Mean error and mode probabilities per (gate mult, pattern)."""
    res = {}
    for (g, pat), d in data:
        p = params.replace(gate_speed_mult=g, obs_mode=mode)
        cfg = filter_config(p) if mode in ("imm", "cv") else None
        err, probs = jax.jit(window_errors, static_argnums=())(cfg, p, *d) if cfg is not None else \
            window_errors(None, p, *d)
        res[(g, pat)] = (float(jnp.mean(err)), np.asarray(jnp.mean(probs, 0)).round(3).tolist())
    return res


def fit(params: dg.EnvParams, mode: str, data, baseline, steps: int, lr: float,
        hinge: float = 0.0, targets: dict | None = None, separation: float = 0.0,
        sep_target: float = 0.0) -> tuple[dg.EnvParams, list]:
    """Fits ``mode``'s filter: minimises the mean over cells (gate speed x
    pattern) of its error relative to ``baseline`` (that cell's error of
    another predictor), plus ``hinge`` x the mean excess of that ratio over its
    target (``targets[pattern]``, else 1: a cell where the fit would miss it
    costs more), plus ``separation`` x the shortfall of the CA mode's mean
    probability on the manoeuvre pattern above the bounce pattern's from
    ``sep_target``, at each gate speed (the IMM's modes must tell the two apart)."""
    theta = to_theta(params, mode)
    targets = targets or {}
    ca = params.imm_models.index("ca") if "ca" in params.imm_models else None
    man, bounce = dg.PATTERNS.index("manoeuvre"), dg.PATTERNS.index("bounce")

    def loss(theta):
        p0 = from_theta(params, mode, theta).replace(obs_mode=mode)
        total, ca_prob = 0.0, {}
        for ((g, pat), d), b in zip(data, baseline):
            p = p0.replace(gate_speed_mult=g)
            err, probs = window_errors(filter_config(p), p, *d)
            ratio = jnp.mean(err) / b
            target = targets.get(dg.PATTERNS[pat], 1.0)
            total = total + (ratio + hinge * jax.nn.relu(ratio - target)) / len(data)
            if mode == "imm" and ca is not None and separation > 0:
                ca_prob[(g, pat)] = jnp.mean(probs[:, ca])
        for g in sorted({g for (g, _) in ca_prob if (g, man) in ca_prob and (g, bounce) in ca_prob}):
            total = total + separation * jax.nn.relu(sep_target - ca_prob[(g, man)] + ca_prob[(g, bounce)])
        return total

    opt = optax.adam(optax.exponential_decay(lr, steps, 0.1))  # lr -> lr / 10 over the fit
    opt_state = opt.init(theta)

    @jax.jit
    def update(theta, opt_state):
        value, grad = jax.value_and_grad(loss)(theta)
        upd, opt_state = opt.update(grad, opt_state)
        return optax.apply_updates(theta, upd), opt_state, value

    history = []
    for i in range(steps):
        theta, opt_state, value = update(theta, opt_state)
        history.append(float(value))
        if i % 25 == 0 or i == steps - 1:
            print(f"  {mode} step {i:4d} loss {float(value):.4f}", flush=True)
    return from_theta(params, mode, theta), history


def fields(params: dg.EnvParams) -> dict:
    """The filter fields of ``params`` as JSON (what to put in EnvParams / SCENARIOS)."""
    return {"imm_models": list(params.imm_models), "imm_q": np.asarray(params.imm_q).tolist(),
            "imm_rates": np.asarray(params.imm_rates).tolist(),
            "imm_transition": np.asarray(params.imm_transition).round(6).tolist(), "cv_q": float(params.cv_q)}


def table(params: dg.EnvParams, fitted: dg.EnvParams, test) -> tuple[str, list]:
    rows, lines = [], ["| gates | pattern | none | cv | imm | imm / cv | imm mode probabilities |", "|---|---|---|---|---|---|---|"]
    rn, rc, ri = (evaluate(fitted, m, test) for m in ("none", "cv", "imm"))
    for g, pat in rn:
        k = (g, pat)
        probs = ", ".join(f"{m} {p:.2f}" for m, p in zip(fitted.imm_models, ri[k][1]))
        rows.append({"gate_speed_mult": g, "pattern": dg.PATTERNS[pat], "none": rn[k][0], "cv": rc[k][0],
                     "imm": ri[k][0], "imm_mode_probs": ri[k][1]})
        lines.append(f"| x{g:g} | {dg.PATTERNS[pat]} | {rn[k][0]:.3f} | {rc[k][0]:.3f} | {ri[k][0]:.3f} | "
                     f"{ri[k][0] / rc[k][0]:.2f} | {probs} |")
    return "\n".join(lines), rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--gate-mults", type=float, nargs="+", default=None,
                    help="multiples of the scenario's gate speed to fit over (default: paper 1 3, others 1)")
    ap.add_argument("--models", nargs="+", default=None, help="the IMM's models (default: the scenario's)")
    ap.add_argument("--tracks", type=int, default=256, help="windows per (gate speed, pattern) to fit on")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--hinge", type=float, default=4.0, help="extra cost of a cell where imm is worse than cv")
    ap.add_argument("--target", action="append", default=[], metavar="PATTERN=RATIO",
                    help="the imm / cv error ratio the hinge holds a pattern to (default 1), e.g. manoeuvre=0.85")
    ap.add_argument("--separation", type=float, default=0.0,
                    help="weight of the CA mode's probability on manoeuvre above bounce falling short of --sep-target")
    ap.add_argument("--sep-target", type=float, default=0.35)
    ap.add_argument("--patterns", nargs="+", default=None, choices=[p for p in dg.PATTERNS if p != "static"],
                    help="fit and test on these patterns only (default: the scenario's moving ones)")
    ap.add_argument("--out", default=None, help="results file name (default tune_imm_<scenario>)")
    args = ap.parse_args(argv)
    try:
        targets = {k: float(v) for k, v in (t.split("=", 1) for t in args.target)}
    except ValueError:
        ap.error("--target takes PATTERN=RATIO, e.g. manoeuvre=0.85")
    if unknown := set(targets) - set(dg.PATTERNS):
        ap.error(f"--target: unknown pattern {sorted(unknown)[0]!r}; use one of {dg.PATTERNS}")
    t0 = time.perf_counter()
    params = dg.SCENARIOS[args.scenario]
    if args.models:
        M = len(args.models)
        T = np.full((M, M), 0.05 / max(M - 1, 1), np.float32)
        np.fill_diagonal(T, 0.95 if M > 1 else 1.0)
        start = {"cv": (1e-8, 0.0), "ca": (1e-5, 0.2), "harmonic": (3e-6, 0.3)}
        params = params.replace(imm_models=tuple(args.models), imm_transition=T,
                                imm_q=np.asarray([start[m][0] for m in args.models], np.float32),
                                imm_rates=np.asarray([start[m][1] for m in args.models], np.float32))
    mults = args.gate_mults or ([1.0, 3.0] if args.scenario == "paper" else [1.0])
    mults = [m * float(params.gate_speed_mult) for m in mults]
    patterns = [i for i, name in enumerate(dg.PATTERNS) if name != "static" and float(params.pattern_probs[i]) > 0
                and (args.patterns is None or name in args.patterns)]
    data = dataset(params, jax.random.PRNGKey(0), args.tracks, mults, patterns)
    test = dataset(params, jax.random.PRNGKey(1), 2 * args.tracks, mults, patterns)
    before, _ = table(params, params, test)
    print("before:\n" + before, flush=True)
    # the cv mode's filter first, against no prediction; then the IMM against that tuned cv
    none = evaluate(params, "none", data)
    params, cv_loss = fit(params, "cv", data, [none[k][0] for k, _ in data], args.steps, args.lr)
    cv = evaluate(params, "cv", data)
    fitted, imm_loss = fit(params, "imm", data, [cv[k][0] for k, _ in data], args.steps, args.lr, args.hinge,
                          targets, args.separation, args.sep_target)
    after, rows = table(params, fitted, test)
    print("after (held-out windows):\n" + after)
    print("fitted:", fields(fitted))
    path = save_results(args.out or f"tune_imm_{args.scenario}", {
        "benchmark": "tune_imm", "command": "python -m studies.tune_imm.run " + " ".join(argv or sys.argv[1:]),
        "machine": machine(), "scenario": args.scenario, "gate_speed_mults": mults, "steps": args.steps,
        "hinge": args.hinge, "targets": targets, "separation": args.separation,
        "sep_target": args.sep_target, "fitted": fields(fitted), "loss_cv": [cv_loss[0], cv_loss[-1]],
        "loss_imm": [imm_loss[0], imm_loss[-1]], "table_before": before, "table_after": after, "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1)})
    print(f"saved {path} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
