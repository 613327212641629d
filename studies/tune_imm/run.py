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
The windows and their errors are studies/tune_imm/windows.py, the fit
studies/tune_imm/fit.py.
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
from dronegates_jax.env.core import filter_config
from studies.tune_imm.fit import FitTerms, fit
from studies.tune_imm.windows import dataset, window_errors

save_results = results_writer(__file__)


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


def parse_args(argv=None):
    """The flags, and --target's ratios as {pattern: ratio}."""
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
    return args, targets


def starting_params(args) -> dg.EnvParams:
    """The scenario's params, with --models' IMM (its starting noises, rates and transition matrix) when given."""
    params = dg.SCENARIOS[args.scenario]
    if args.models:
        M = len(args.models)
        T = np.full((M, M), 0.05 / max(M - 1, 1), np.float32)
        np.fill_diagonal(T, 0.95 if M > 1 else 1.0)
        start = {"cv": (1e-8, 0.0), "ca": (1e-5, 0.2), "harmonic": (3e-6, 0.3)}
        params = params.replace(imm_models=tuple(args.models), imm_transition=T,
                                imm_q=np.asarray([start[m][0] for m in args.models], np.float32),
                                imm_rates=np.asarray([start[m][1] for m in args.models], np.float32))
    return params


def main(argv=None) -> None:
    args, targets = parse_args(argv)
    t0 = time.perf_counter()
    params = starting_params(args)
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
    terms = FitTerms(hinge=args.hinge, targets=targets, separation=args.separation, sep_target=args.sep_target)
    fitted, imm_loss = fit(params, "imm", data, [cv[k][0] for k, _ in data], args.steps, args.lr, terms)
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
