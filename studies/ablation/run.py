"""The observation ablation the paper implies: obs modes none / cv / imm /
oracle, several seeds each, on each scenario, with the default preset (the
policy is the network alone) and, on request, the residual preset (the
network around hand-written steering at the prediction, which could make a
prediction look useful by itself).

    python -m studies.ablation.run [--scenarios paper intercept] [--variants default residual]
                                  [--modes none cv imm oracle] [--seeds 0 1 2 3 4] [--gate-mults 1]

Each cell trains `train.py --num-envs 1024 --scenario S` (the default steps
and preset) with that observation mode, trained and evaluated at that
multiple of the scenario's gate speed, and reports the success rate on 1,024
fresh episodes (mean +- std over seeds) and steps-to-90 %: the env steps at
the first epoch-end whose 128-episode evaluation reached 90 % success (None
if it never did). The arms of one table differ only in the observation mode.
Beside them, the scripted flyer (scripted.steer_to_prediction: it steers at
the observation's prediction) on the same course, 1,024 fresh episodes per
mode that has a prediction. Saves studies/ablation/results/ablation.json and
prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import dronegates_jax as dg
from benchmarks._common import machine, results_writer, train_process

save_results = results_writer(__file__)

VARIANTS = {"default": [], "residual": ["--preset", "residual"]}
SCRIPTED_EPISODES = 1024


def scripted_cell(scenario: str, mode: str, gate_mult: float) -> dict:
    """The scripted flyer on the course a default run of that cell trains on."""
    # JAX only here, once the training processes are done (main runs this after them)
    import jax

    from dronegates_jax.evaluation.scripted import steer_to_prediction
    from dronegates_jax.training.run import TrainConfig

    config = TrainConfig(scenario=scenario, obs_mode=mode)
    params = config.env_params(config.resolved())
    if gate_mult != 1.0:
        params = params.replace(gate_speed_mult=params.gate_speed_mult * gate_mult)
    s = dg.evaluate(jax.tree_util.Partial(steer_to_prediction, params=params), params, jax.random.PRNGKey(10_000),
                    SCRIPTED_EPISODES)
    return {"scenario": scenario, "obs_mode": mode, "gate_speed_mult": gate_mult, "episodes": SCRIPTED_EPISODES,
            "success_rate": s["success_rate"], "reward_per_action": s["reward_per_action"],
            "mean_episode_length": s["mean_episode_length"]}


def run_cell(scenario: str, variant: str, mode: str, seed: int, gate_mult: float, work: Path,
             cache: str | None) -> dict:
    args = ["--scenario", scenario, "--obs-mode", mode, "--seed", str(seed), *VARIANTS[variant]]
    if gate_mult != 1.0:
        base = float(dg.SCENARIOS[scenario].gate_speed_mult)
        args += ["--gate-speed-mult", str(gate_mult * base)]
    r = train_process(args, work / f"{scenario}-{variant}-{mode}-g{gate_mult}-s{seed}", cache)
    s, rows = r["summary"], r["metrics"]
    reach = [int(r["env_steps"]) for r in rows if float(r["success_rate"]) >= 0.9]
    return {"scenario": scenario, "variant": variant, "obs_mode": mode, "seed": seed, "gate_speed_mult": gate_mult,
            "success_rate": s["success_rate"], "steps_to_90": reach[0] if reach else None,
            "reward_per_action": s["reward_per_action"], "mean_episode_length": s["mean_episode_length"],
            "env_steps": s["env_steps"], "process_wall_s": r["process_wall_s"]}


def table(cells: list[dict], modes, mults) -> str:
    lines = ["| obs mode | " + " | ".join(f"success, gates x{m:g}" for m in mults) + " | "
             + " | ".join(f"steps to 90 %, x{m:g}" for m in mults) + " |",
             "|---|" + "---|" * (2 * len(mults))]
    for mode in modes:
        succ, reach = [], []
        for m in mults:
            rs = [c for c in cells if c["obs_mode"] == mode and c["gate_speed_mult"] == m]
            rates = [100 * c["success_rate"] for c in rs]
            succ.append(f"{statistics.mean(rates):.1f} ± {statistics.pstdev(rates):.1f} %")
            hit = [c["steps_to_90"] for c in rs if c["steps_to_90"] is not None]
            reach.append(f"{statistics.median(hit) / 1e3:.0f}k ({len(hit)}/{len(rs)} seeds)" if hit
                         else f"never (0/{len(rs)})")
        lines.append(f"| {mode} | " + " | ".join(succ) + " | " + " | ".join(reach) + " |")
    return "\n".join(lines)


def tables(cells: list[dict], scripted: list[dict], modes, mults) -> str:
    out = []
    for sc in dict.fromkeys(c["scenario"] for c in cells):
        for var in dict.fromkeys(c["variant"] for c in cells if c["scenario"] == sc):
            sel = [c for c in cells if c["scenario"] == sc and c["variant"] == var]
            out.append(f"\n{sc}, {'preset fast (the network alone)' if var == 'default' else 'preset residual'}:\n")
            out.append(table(sel, [m for m in modes if any(c["obs_mode"] == m for c in sel)], mults))
        for c in (c for c in scripted if c["scenario"] == sc):
            out.append(f"| scripted flyer, obs {c['obs_mode']} (x{c['gate_speed_mult']:g}) | "
                       f"{100 * c['success_rate']:.1f} % | reward per action {c['reward_per_action']:.3f} |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["paper", "intercept"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--modes", nargs="+", default=["none", "cv", "imm", "oracle"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--gate-mults", type=float, nargs="+", default=[1.0],
                    help="multiples of each scenario's own gate speed")
    ap.add_argument("--cache", default=None, help="compilation cache (default: the trainer's)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="ablation-"))
    cells, scripted = [], []
    t0 = time.perf_counter()
    for sc in args.scenarios:
        for var in args.variants:
            for m in args.gate_mults:
                for mode in args.modes:
                    for seed in args.seeds:
                        c = run_cell(sc, var, mode, seed, m, work, args.cache)
                        cells.append(c)
                        print(json.dumps(c), flush=True)
    for sc in args.scenarios:  # in this process, after the training processes: JAX starts here only now
        for m in args.gate_mults:
            for mode in (mode for mode in args.modes if mode != "none"):
                scripted.append(scripted_cell(sc, mode, m))
                print(json.dumps(scripted[-1]), flush=True)
    md = tables(cells, scripted, args.modes, args.gate_mults)
    print(md)
    path = save_results("ablation", {"benchmark": "ablation", "command": "python -m studies.ablation.run "
                                  + " ".join(argv or sys.argv[1:]), "machine": machine(), "cells": cells, "scripted": scripted,
                                  "seconds": round(time.perf_counter() - t0, 1), "table_markdown": md})
    print(f"saved {path}")


if __name__ == "__main__":
    main()
