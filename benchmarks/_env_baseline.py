"""bench_env --baseline, the parent's side: the step of commit REF against the
working tree's, each timed by bench_env's worker (``--worker``) in its own
process, alternated A/B/A/B; the ratios of the medians over processes, and
the first pair's breakdown, flops and library calls side by side. Saves
benchmarks/results/bench_env_baseline.json (bench_env's docstring has the whole method).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks._common import save_json

ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, check=True).stdout.strip()


def _alternate(args, ref: str) -> dict[str, list[dict]]:
    """Runs the workers A/B/A/B, ``args.pairs`` pairs, REF's package (extracted
    into a temporary folder) against the working tree's; the first pair with
    --parts. Returns each side's worker outputs in order."""
    with tempfile.TemporaryDirectory(prefix="bench_env_baseline_") as tmp:
        tmp = Path(tmp)
        src_ref = tmp / "ref"
        src_ref.mkdir()
        archive = subprocess.run(["git", "archive", ref, "dronegates_jax"], capture_output=True, cwd=ROOT, check=True)
        subprocess.run(["tar", "-x", "-C", str(src_ref)], input=archive.stdout, check=True)
        sides = {"baseline": str(src_ref), "work": str(ROOT)}
        runs = {name: [] for name in sides}
        for pair in range(args.pairs):
            for name, src_dir in sides.items():
                out = tmp / f"{name}_{pair}.json"
                cmd = [sys.executable, "-m", "benchmarks.bench_env", "--worker", "--json", str(out),
                       "--envs", *map(str, args.envs), "--modes", *args.modes, "--steps", str(args.steps),
                       "--repeats", str(args.repeats)]
                # the worker runs in src_dir, whose dronegates_jax comes first on sys.path
                # (python -m puts the working folder there); benchmarks/ from this checkout
                env = {**os.environ, "PYTHONPATH": str(ROOT)}
                if pair == 0:
                    dump = tmp / f"dump_{name}"
                    cmd += ["--parts", "--dump", str(dump)]
                    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_dump_to={dump}"
                                        " --xla_dump_hlo_module_re=.*env_step_probe.*").strip()
                subprocess.run(cmd, check=True, cwd=src_dir, env=env)
                runs[name].append(json.loads(out.read_text()))
                r = runs[name][-1]["rows"]
                print(f"pair {pair + 1}/{args.pairs} {name:8s}: " + ", ".join(
                    f"{x['obs_mode']} {x['num_envs']}: {x['steps_per_s'] / 1e6:.3f} M/s" for x in r), flush=True)
    return runs


def _ratios(runs: dict[str, list[dict]], ref: str) -> list[dict]:
    """One row per (envs, mode): each side's median over its processes and their ratio, printed."""
    rows = []
    for i, row in enumerate(runs["work"][0]["rows"]):
        med = {name: statistics.median(run["rows"][i]["median_s"] for run in runs[name]) for name in runs}
        cpu = {name: statistics.median(run["rows"][i]["cpu_median_s"] for run in runs[name]) for name in runs}
        n, steps = row["num_envs"], row["steps"]
        rows.append({"num_envs": n, "obs_mode": row["obs_mode"], "steps": steps, "repeats": row["repeats"],
                     "baseline_steps_per_s": round(n * steps / med["baseline"]),
                     "work_steps_per_s": round(n * steps / med["work"]),
                     "ratio": round(med["baseline"] / med["work"], 3),
                     "cpu_ratio": round(cpu["baseline"] / cpu["work"], 3),
                     "baseline_median_s_per_process": [run["rows"][i]["median_s"] for run in runs["baseline"]],
                     "work_median_s_per_process": [run["rows"][i]["median_s"] for run in runs["work"]]})
        print(f"{row['obs_mode']:6s} {n:6d} envs: {ref} {rows[-1]['baseline_steps_per_s'] / 1e6:.3f} M steps/s, "
              f"working tree {rows[-1]['work_steps_per_s'] / 1e6:.3f} M: {rows[-1]['ratio']:.2f} x "
              f"(CPU time {rows[-1]['cpu_ratio']:.2f} x)", flush=True)
    return rows


def baseline(args, facts: dict) -> None:
    """A/B/A/B: REF's step and the working tree's, each in its own process."""
    ref, head = _git("rev-parse", "--short", args.baseline), _git("rev-parse", "--short", "HEAD")
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                text=True, cwd=ROOT).stdout.strip())
    runs = _alternate(args, ref)
    rows = _ratios(runs, ref)
    first = {name: runs[name][0] for name in runs}
    for name in runs:
        c = first[name]["cost_analysis"]
        print(f"{name}: breakdown {first[name]['breakdown']}; flops per env step {c['env_step']['flops_per_env_step']:.0f}"
              f" (IMM {c['imm_step']['flops_per_env_step']:.0f}); library calls {first[name]['libcalls']}", flush=True)
    path = save_json("bench_env_baseline", {
        "benchmark": "bench_env --baseline", "command": "python -m benchmarks.bench_env " + " ".join(sys.argv[1:]),
        "machine": facts, "baseline": ref, "work": head + ("+uncommitted" if dirty else ""), "pairs": args.pairs,
        "results": rows, "breakdown": {name: first[name]["breakdown"] for name in runs},
        "cost_analysis": {name: first[name]["cost_analysis"] for name in runs},
        "libcalls": {name: first[name]["libcalls"] for name in runs}})
    print(f"saved {path}")
