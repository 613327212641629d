"""Prediction error at the actual crossing, and the scripted flyer's success.

    python -m studies.prediction.run [--episodes 1024] [--gate-mults 1 3 6] [--modes none cv imm oracle]

For every gate pattern (each course made of that pattern only) x gate speed x
observation mode, the scripted controller (``scripted.steer_to_prediction``,
reading only the observation) flies ``--episodes`` fresh episodes through
``dg.reset``/``dg.step``. For each gate the drone reached (passed or hit), the
error is the distance between the predicted centre in each observation of
the approach (the PREDICTED_GATE slots, every step while that gate was active) and the
gate's true centre when the drone actually crossed its plane (interpolated
within the crossing step); the figure is the mean over approach steps and
gates. Also the mean mode probability of each filter model over the same
steps, and the success rate. Saves studies/prediction/results/prediction.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import dronegates_jax as dg
from benchmarks._common import machine
from dronegates_jax.runtime.files import write_json
from dronegates_jax.evaluation.scripted import steer_to_prediction
from dronegates_jax.constants import HORIZON, PREDICTED_GATE

RESULTS = Path(__file__).resolve().parent / "results"


def _fly(params: dg.EnvParams, key: jax.Array, n: int, steps: int):
    k_reset, k_steps = jax.random.split(key)
    obs, state = jax.vmap(dg.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)
    start = (state.pos, state.gates.pos)

    def body(carry, k):
        obs, state = carry
        live = ~state.done
        action = steer_to_prediction(obs, params)
        obs, state, _, _, _ = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(jax.random.split(k, n), state, action, params)
        probs = state.filt.mode_probs if state.filt is not None else jnp.zeros((n, 0))
        return (obs, state), {"pos": state.pos, "gates": state.gates.pos, "pred": obs[:, PREDICTED_GATE],
                              "gates_passed": state.gates_passed, "live": live, "probs": probs,
                              "horizon": obs[:, HORIZON]}

    (_, final), trace = jax.lax.scan(body, (obs, state), jax.random.split(k_steps, steps))
    return trace, start, final.gates.pattern, final


fly = jax.jit(_fly, static_argnums=(2, 3))


def analyse(params: dg.EnvParams, trace, start, patterns, final) -> dict:
    """Per-gate errors at the actual crossing and mode probabilities over the approach."""
    box_yz = np.asarray(params.box_size)[1:]
    t = {k: np.asarray(v) for k, v in trace.items()}
    pos = np.concatenate([np.asarray(start[0])[None], t["pos"]])          # (T+1, N, 3)
    gates = np.concatenate([np.asarray(start[1])[None], t["gates"]])      # (T+1, N, G, 2)
    pred = (t["pred"] + 1.0) / 2.0 * box_yz                                # (T, N, 2)
    gp, live = t["gates_passed"], t["live"]
    gate_x = np.asarray(params.gate_x)
    T, N = gp.shape
    errors, probs, pats, horizons = [], [], [], []
    for i, gx in enumerate(gate_x):
        # crossing step: the step (index s, from pos[s] to pos[s+1]) that crosses the plane while alive
        cross = (pos[:-1, :, 0] < gx) & (pos[1:, :, 0] >= gx) & live
        has = cross.any(axis=0)
        s = np.argmax(cross, axis=0)
        n_idx = np.arange(N)
        x0, x1 = pos[s, n_idx, 0], pos[s + 1, n_idx, 0]
        frac = np.clip((gx - x0) / np.maximum(x1 - x0, 1e-9), 0, 1)[:, None]
        true = gates[s, n_idx, i] + frac * (gates[s + 1, n_idx, i] - gates[s, n_idx, i])  # (N, 2)
        # approach: observations after step u (u < s) while gate i was the active one
        u = np.arange(T)[:, None]
        active = (gp == i) & (u < s[None]) & live
        err = np.linalg.norm(pred - true[None], axis=-1)                   # (T, N)
        cnt = active.sum(axis=0)
        ok = has & (cnt > 0)
        errors.append(np.where(ok, (err * active).sum(0) / np.maximum(cnt, 1), np.nan))
        if t["probs"].shape[-1]:
            probs.append(np.where(ok[:, None], (t["probs"] * active[..., None]).sum(0) / np.maximum(cnt, 1)[:, None],
                                  np.nan))
        pats.append(np.asarray(patterns)[:, i])
    return {"errors": np.stack(errors, 1), "probs": np.stack(probs, 1) if probs else None,
            "patterns": np.stack(pats, 1), "success": np.asarray(final.success)}


def measure(params: dg.EnvParams, key, n: int) -> dict:
    trace, start, patterns, final = fly(params, key, n, int(params.max_steps))
    return analyse(params, trace, start, patterns, final)


def only(pattern: int) -> tuple:
    p = [0.0] * len(dg.PATTERNS)
    p[pattern] = 1.0
    return tuple(p)


def batch_std(success: np.ndarray, batches: int = 8) -> float:
    return float(np.std([b.mean() for b in np.array_split(success, batches)]))


def run(scenario: str, gate_mults, modes, episodes: int, mixed_mults) -> tuple[list, list]:
    """Per-pattern cells (error, success, mode probabilities) and mixed-course successes."""
    base = dg.SCENARIOS[scenario]
    cells, mixed = [], []
    for g in sorted(set(gate_mults) | set(mixed_mults)):
        for mode in modes:
            p = base.replace(gate_speed_mult=g * base.gate_speed_mult, obs_mode=mode)
            if g in mixed_mults:
                ok = measure(p, jax.random.PRNGKey(1), episodes)["success"]
                mixed.append({"scenario": scenario, "gate_speed_mult": g, "obs_mode": mode,
                              "success": float(ok.mean()), "success_std": batch_std(ok)})
            if g not in gate_mults:
                continue
            for pi, name in enumerate(dg.PATTERNS):
                if name == "static":
                    continue
                r = measure(p.replace(pattern_probs=only(pi)), jax.random.PRNGKey(0), episodes)
                probs = (np.nanmean(r["probs"], axis=(0, 1)).round(4).tolist() if r["probs"] is not None else None)
                cells.append({"scenario": scenario, "gate_speed_mult": g, "obs_mode": mode, "pattern": name,
                              "error_m": float(np.nanmean(r["errors"])), "success": float(r["success"].mean()),
                              "mode_probs": probs,
                              "models": list(p.imm_models) if mode == "imm" else ([] if mode != "cv" else ["cv"])})
    return cells, mixed


def tables(cells: list, mixed: list) -> str:
    out = []
    for sc in dict.fromkeys(c["scenario"] for c in cells):
        modes = list(dict.fromkeys(c["obs_mode"] for c in cells if c["scenario"] == sc))
        out.append(f"\n{sc}: error at the actual crossing, m (scripted flyer's success on that pattern)\n")
        out.append("| gates | pattern | " + " | ".join(modes) + " | imm / cv | imm mode probabilities |")
        out.append("|---|---|" + "---|" * (len(modes) + 2))
        keys = dict.fromkeys((c["gate_speed_mult"], c["pattern"]) for c in cells if c["scenario"] == sc)
        for g, pat in keys:
            row = {c["obs_mode"]: c for c in cells if (c["scenario"], c["gate_speed_mult"], c["pattern"]) == (sc, g, pat)}
            ratio = row["imm"]["error_m"] / row["cv"]["error_m"] if "imm" in row and "cv" in row else float("nan")
            probs = ""
            if "imm" in row and row["imm"]["mode_probs"]:
                probs = ", ".join(f"{m} {v:.2f}" for m, v in zip(row["imm"]["models"], row["imm"]["mode_probs"]))
            out.append(f"| x{g:g} | {pat} | " + " | ".join(
                f"{row[m]['error_m']:.3f} ({100 * row[m]['success']:.0f} %)" for m in modes) + f" | {ratio:.2f} | {probs} |")
    for sc in dict.fromkeys(m["scenario"] for m in mixed):
        modes = list(dict.fromkeys(m["obs_mode"] for m in mixed if m["scenario"] == sc))
        out.append(f"\n{sc}: scripted flyer's success on the course's own pattern mix\n")
        out.append("| gates | " + " | ".join(modes) + " |")
        out.append("|---|" + "---|" * len(modes))
        for g in dict.fromkeys(m["gate_speed_mult"] for m in mixed if m["scenario"] == sc):
            row = {m["obs_mode"]: m for m in mixed if (m["scenario"], m["gate_speed_mult"]) == (sc, g)}
            out.append(f"| x{g:g} | " + " | ".join(
                f"{100 * row[m]['success']:.1f} ± {100 * row[m]['success_std']:.1f} %" for m in modes) + " |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--scenarios", nargs="+", default=["paper", "intercept"])
    ap.add_argument("--gate-mults", type=float, nargs="+", default=[1.0, 3.0, 6.0],
                    help="per-pattern cells at these multiples of each scenario's gate speed")
    ap.add_argument("--mixed-mults", type=float, nargs="+", default=[1.0, 3.0, 6.0, 10.0],
                    help="the scripted flyer on the course's pattern mix (paper); intercept: x1 only")
    ap.add_argument("--modes", nargs="+", default=["none", "cv", "imm", "oracle"])
    ap.add_argument("--out", default=str(RESULTS / "prediction.json"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cells, mixed = [], []
    for sc in args.scenarios:
        mults = args.gate_mults if sc == "paper" else [1.0]
        c, m = run(sc, mults, args.modes, args.episodes, args.mixed_mults if sc == "paper" else [1.0])
        cells += c
        mixed += m
        print(tables(c, m), flush=True)
    md = tables(cells, mixed)
    write_json(Path(args.out), {"benchmark": "prediction", "command": "python -m studies.prediction.run "
                                + " ".join(argv or sys.argv[1:]), "machine": machine(),
                                "episodes": args.episodes, "seconds": round(time.perf_counter() - t0, 1),
                                "cells": cells, "mixed": mixed, "table_markdown": md})
    print(f"saved {args.out} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
