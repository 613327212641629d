"""The prediction claim checked from outside the trainer and the benchmarks:
fresh episodes flown through the public dg.reset / dg.step in a plain Python
loop over steps (not evaluation.py), by the scripted flyer and by trained
policies loaded with dg.load_run.

    python -m studies.fly_outside.run [--runs runs/check-none runs/check-cv ...] [--episodes 1024]

- scripted: ``scripted.steer_to_prediction`` in every observation mode, on the
  "intercept" scenario and on the default course at gate speed x6;
- runs: each folder's policy on its own course (e.g. the folders of
  ``python train.py --scenario intercept --obs-mode M --seed 2 --out runs/check-M``).
Saves studies/fly_outside/results/fly_outside.json.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

import dronegates_jax as dg
from benchmarks._common import machine, results_writer
from dronegates_jax.evaluation import scripted

save_results = results_writer(__file__)


def fly(act, params: dg.EnvParams, n: int, seed: int) -> float:
    """Success rate of ``act(obs)`` over n fresh episodes, dg.reset / dg.step in a loop."""
    vreset = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))
    vstep = jax.jit(jax.vmap(dg.step, in_axes=(0, 0, 0, None)))
    key = jax.random.PRNGKey(seed)
    obs, state = vreset(jax.random.split(key, n), params)
    done, success = np.zeros(n, bool), np.zeros(n, bool)
    for _ in range(int(params.max_steps)):
        key, k = jax.random.split(key)
        obs, state, _, d, info = vstep(jax.random.split(k, n), state, act(obs), params)
        success |= ~done & np.asarray(info["success"], bool)
        done |= np.asarray(d, bool)
    return float(success.mean())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="*", default=[])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=777)
    args = ap.parse_args(argv)
    out = {"benchmark": "fly_outside", "command": "python -m studies.fly_outside.run " + " ".join(sys.argv[1:]),
           "episodes": args.episodes, "seed": args.seed, "scripted": {}, "runs": {}}
    courses = {"intercept": dg.SCENARIOS["intercept"], "paper gate x6": dg.EnvParams(gate_speed_mult=6.0)}
    for name, course in courses.items():
        row = {}
        for mode in dg.OBS_MODES:
            p = course.replace(obs_mode=mode)
            act = jax.jit(jax.vmap(lambda o, p=p: scripted.steer_to_prediction(o, p)))
            row[mode] = round(100 * fly(act, p, args.episodes, args.seed), 1)
        out["scripted"][name] = row
        print(f"scripted, {name}: " + ", ".join(f"{m} {v} %" for m, v in row.items()), flush=True)
    for folder in args.runs:
        run = dg.load_run(folder)
        rate = round(100 * fly(jax.jit(run.policy), run.env_params, args.episodes, args.seed), 1)
        out["runs"][folder] = {"obs_mode": run.env_params.obs_mode, "success_pct": rate,
                               "summary_pct": round(100 * run.summary["success_rate"], 1)}
        print(f"{folder} ({run.env_params.obs_mode}): {rate} % (its summary: "
              f"{100 * run.summary['success_rate']:.1f} %)", flush=True)
    out["machine"] = machine()
    print(f"saved {save_results('fly_outside', out)}")


if __name__ == "__main__":
    main()
