"""How well could any predictor do on the manoeuvre pattern? Reference errors
beside the filters, on tune_imm's windows (studies/tune_imm/windows.py).

    python -m studies.manoeuvre_bound.run [--scenario paper] [--gate-mults 1 3] [--windows 512] [--draws 64]
                                         [--particles 4096] [--jitter 0.06 0.006] [--seed 11] [--out NAME]

The windows are tune_imm's (``windows.track_states``: a track of the manoeuvre pattern, the filter
started from one measurement at a random point of it, and at every step j of
an approach of L in [10, 30] steps the prediction L - j steps ahead compared
with the true centre at step L). Beside no prediction, the scenario's cv
filter and its IMM, two predictors that are handed what no filter has:

- ``state``: the gate's whole state at step j (position, velocity,
  acceleration and the steps left in its current segment), its future
  segments drawn afresh ``--draws`` times with other seeds (the hash that
  picks them is the one thing it does not know), the mean of those futures'
  centres at step L: the conditional mean given the state, which no
  predictor from measurements beats in mean squared error. The score here is
  the mean distance, whose best is the conditional (geometric) median, and
  the mean of 64 draws has its own error: a reference, close to a floor,
  not a proven one.
- ``state_no_timer``: the same with the steps left in the current segment
  drawn too (from its stationary law, P(R = r) proportional to P(N >= r)
  for segment lengths N uniform in ``manoeuvre_interval``), independently
  of the velocity and acceleration (the segment's target, velocity +
  acceleration x the steps left, must lie in the unit disc, which this
  ignores): a predictor that knows the position, velocity and acceleration
  exactly and uses them less well than it could, so a conservative figure
  for what knowing them is worth.

And one that has only the measurements, as the filters do, but knows the
pattern and its exact law:

- ``particle``: a bootstrap particle filter with the pattern's own dynamics
  (``gates.step_one``) and prior (the state at a random step of a track of
  that pattern, as the windows are drawn, its position replaced by a draw
  around the first measurement, which is therefore not weighed again),
  ``--particles`` of them, resampled
  (systematically) when the effective sample size falls under half. Between
  switches the motion is deterministic, so copies of a particle would stay
  copies: each copy gets a fresh seed for its future switches (exact: they
  are independent of the past given the state) and its velocity and
  acceleration are roughened (``--jitter``, in units of the gate speed; a
  regularised particle filter, an approximation). The prediction is the
  weighted mean of the particles rolled on to step L. Not a filter the env
  could run (thousands of gate rollouts per step and gate), and not a floor
  either (it is approximate and its roughening was chosen by trying): a
  figure that a filter knowing the pattern reaches from the measurements.

The gap between the filters and these is what the filters cannot see from
1 cm measurements of a motion whose acceleration changes every 4-15 steps.
Saves studies/manoeuvre_bound/results/manoeuvre_bound.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import dronegates_jax as dg
from benchmarks._common import machine, results_writer
from studies.tune_imm import windows
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env.core import filter_config

save_results = results_writer(__file__)

MANOEUVRE = dg.PATTERNS.index("manoeuvre")


def remaining_law(params: dg.EnvParams) -> np.ndarray:
    """P(R = r), r = 1..n_hi: steps left in a segment seen at a random time."""
    lo, hi = (int(v) for v in np.asarray(params.manoeuvre_interval))
    r = np.arange(1, hi + 1)
    at_least = np.clip((hi - r + 1) / (hi - lo + 1), 0.0, 1.0)  # P(N >= r), N uniform in lo..hi
    at_least[r <= lo] = 1.0
    return at_least / at_least.sum()


def conditional_mean_errors(p: dg.EnvParams, states, L, key, draws: int, timer_known: bool):
    """Mean distance (n,) between the mean of ``draws`` futures from each
    step's state and the true centre at step L."""
    law = jnp.asarray(remaining_law(p))
    W = windows.WINDOW

    def future(g, h, k):
        k_seed, k_timer = jax.random.split(k)
        g = g.replace(seed=jax.random.bits(k_seed, (), jnp.uint32))
        if not timer_known:
            g = g.replace(timer=(1 + jax.random.categorical(k_timer, jnp.log(law))).astype(jnp.int32))
        return jax.lax.fori_loop(0, h, lambda _, x: gates_lib.step_one(x, p), g).pos

    def one_window(w, Lw, k):
        h = jnp.maximum(Lw - jnp.arange(W), 0)
        keys = jax.random.split(k, (W, draws))
        return jax.vmap(lambda g, hj, kj: jnp.mean(jax.vmap(lambda kk: future(g, hj, kk))(kj), 0))(w, h, keys)

    pred = jax.jit(jax.vmap(one_window))(states, L, jax.random.split(key, L.shape[0]))
    return windows.crossing_errors(pred, states.pos, L)


def particle_errors(p: dg.EnvParams, z, valid, truth, L, key, particles: int, jitter: tuple[float, float]):
    """Mean distance (n,) between the particle filter's prediction at each step
    j < L of a window and the true centre at step L (module docstring)."""
    N, W = particles, windows.WINDOW
    probs = np.zeros(len(dg.PATTERNS), np.float32)
    probs[MANOEUVRE] = 1.0
    pp = p.replace(pattern_probs=probs)
    lo, hi = gates_lib.bounds(p)
    sigma = jnp.maximum(p.meas_noise_std, 1e-3)
    step = jax.vmap(lambda g: gates_lib.step_one(g, pp))

    def prior_one(k):  # the state after 1..PRE+1 steps of a fresh track, where track_states starts its windows
        k_course, k_start, k_seed = jax.random.split(k, 3)
        g = jax.tree.map(lambda a: a[0], gates_lib.sample(k_course, pp))
        g = jax.lax.fori_loop(0, jax.random.randint(k_start, (), 1, windows.PRE + 2),
                              lambda _, x: gates_lib.step_one(x, pp), g)
        return g.replace(seed=jax.random.bits(k_seed, (), jnp.uint32))

    def window(k, zs, vs, Lw):
        k_prior, k_pos, k_steps = jax.random.split(k, 3)
        parts = jax.vmap(prior_one)(jax.random.split(k_prior, N))
        parts = parts.replace(pos=jnp.clip(zs[0] + sigma * jax.random.normal(k_pos, (N, 2)), lo, hi))

        def body(carry, x):
            parts, logw = carry
            zj, vj, j, kj = x
            k_u, k_seed, k_unit, k_acc = jax.random.split(kj, 4)
            parts = jax.lax.cond(j == 0, lambda: parts, lambda: step(parts))
            # the first measurement is in the prior already (the positions drawn around it)
            logw = jnp.where(vj & (j > 0), logw - 0.5 * jnp.sum((parts.pos - zj) ** 2, -1) / sigma**2, logw)
            logw = logw - jax.nn.logsumexp(logw)
            w = jnp.exp(logw)

            def resample():
                idx = jnp.searchsorted(jnp.cumsum(w), (jax.random.uniform(k_u) + jnp.arange(N)) / N)
                new = jax.tree.map(lambda a: a[jnp.clip(idx, 0, N - 1)], parts)
                new = new.replace(seed=jax.random.bits(k_seed, (N,), jnp.uint32),
                                  unit=new.unit + jitter[0] * jax.random.normal(k_unit, (N, 2)),
                                  accel=new.accel + jitter[1] * jax.random.normal(k_acc, (N, 2)))
                return new, jnp.full(N, -jnp.log(N))

            parts, logw = jax.lax.cond(1.0 / jnp.sum(w * w) < N / 2, resample, lambda: (parts, logw))
            ahead = jax.lax.fori_loop(0, jnp.maximum(Lw - j, 0), lambda _, x: step(x), parts)
            return (parts, logw), jnp.sum(jnp.exp(logw)[:, None] * ahead.pos, 0)

        xs = (zs, vs, jnp.arange(W), jax.random.split(k_steps, W))
        return jax.lax.scan(body, (parts, jnp.full(N, -jnp.log(N))), xs)[1]

    pred = jax.jit(jax.vmap(window))(jax.random.split(key, L.shape[0]), z, valid, L)
    return windows.crossing_errors(pred, truth, L)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper", choices=sorted(dg.SCENARIOS))
    ap.add_argument("--gate-mults", type=float, nargs="+", default=[1.0, 3.0])
    ap.add_argument("--windows", type=int, default=512)
    ap.add_argument("--draws", type=int, default=64, help="futures drawn per step for the conditional mean")
    ap.add_argument("--particles", type=int, default=4096, help="the particle filter's particles (0: leave it out)")
    ap.add_argument("--jitter", type=float, nargs=2, default=[0.06, 0.006], metavar=("VEL", "ACC"),
                    help="std of the roughening of a resampled particle's velocity and acceleration (units of "
                         "the gate speed s, and of s per second)")
    ap.add_argument("--seed", type=int, default=11, help="the windows' key (another seed: held-out windows)")
    ap.add_argument("--out", default="manoeuvre_bound", help="results file name")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    base = dg.SCENARIOS[args.scenario]
    rows, lines = [], ["| gates | none | cv | imm | particle | state (no timer) | state | imm / cv | particle / cv | "
                       "state (no timer) / cv | state / cv |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in args.gate_mults:
        params = base.replace(gate_speed_mult=g * float(base.gate_speed_mult))
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), int(10 * g))
        states, z, valid, L = windows.track_states(params, key, args.windows, MANOEUVRE)
        truth = states.pos
        err = {"none": windows.window_errors(None, params, z, valid, truth, L)[0]}
        for mode in ("cv", "imm"):
            pm = params.replace(obs_mode=mode)
            err[mode] = jax.jit(windows.window_errors)(filter_config(pm), pm, z, valid, truth, L)[0]
        k_bound = jax.random.fold_in(key, 1)
        err["state_no_timer"] = conditional_mean_errors(params, states, L, k_bound, args.draws, timer_known=False)
        err["state"] = conditional_mean_errors(params, states, L, k_bound, args.draws, timer_known=True)
        if args.particles:
            err["particle"] = particle_errors(params, z, valid, truth, L, jax.random.fold_in(key, 2), args.particles,
                                              tuple(args.jitter))
        m = {k: float(jnp.mean(v)) for k, v in err.items()}
        row = {"gate_speed_mult": g, **{f"{k}_m": round(v, 4) for k, v in m.items()},
               **{f"{k}_over_cv": round(v / m["cv"], 3) for k, v in m.items() if k != "cv"}}
        rows.append(row)
        pf = m.get("particle", float("nan"))
        lines.append(f"| x{g:g} | {m['none']:.3f} | {m['cv']:.3f} | {m['imm']:.3f} | {pf:.3f} | "
                     f"{m['state_no_timer']:.3f} | {m['state']:.3f} | {m['imm'] / m['cv']:.2f} | {pf / m['cv']:.2f} | "
                     f"{m['state_no_timer'] / m['cv']:.2f} | {m['state'] / m['cv']:.2f} |")
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    print("manoeuvre pattern, mean error at the crossing over the approach (m):\n" + table)
    path = save_results(args.out, {
        "benchmark": "manoeuvre_bound", "command": "python -m studies.manoeuvre_bound.run " + " ".join(argv or sys.argv[1:]),
        "machine": machine(), "scenario": args.scenario, "windows": args.windows, "draws": args.draws, "seed": args.seed,
        "particles": args.particles, "jitter": args.jitter,
        "rows": rows, "table": table, "seconds": round(time.perf_counter() - t0, 1)})
    print(f"saved {path} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
