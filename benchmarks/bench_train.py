"""Training goals, measured: success over seeds, whole-process wall time cold
and warm, and throughput / memory against the number of envs.

    python benchmarks/bench_train.py                 # all three parts
    python benchmarks/bench_train.py --parts seeds   # or: timing, scaling

Every run is `python train.py ...` in a subprocess (so wall time is the whole
process, and peak memory is that process's), with its summary.json read back.
- seeds: `train.py --num-envs 1024 --seed S` for S in --seeds; success_rate on
  1,024 fresh episodes; mean and std over seeds.
- timing: the same command with an empty compilation cache (cold), then again
  with the cache it filled (warm).
- scaling: --num-envs 256, 1024, 4096: steady training steps/s (env steps
  between the first and last epoch-end over the wall time between them) and
  the process's peak resident memory.
Saves benchmarks/results/bench_train.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import machine, save_json, train_process  # noqa: E402


def steady_sps(rows: list[dict]) -> float:
    a, b = rows[0], rows[-1]
    return (float(b["env_steps"]) - float(a["env_steps"])) / (float(b["wall_seconds"]) - float(a["wall_seconds"]))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", default=["seeds", "timing", "scaling"],
                    choices=["seeds", "timing", "scaling"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--envs", type=int, nargs="+", default=[256, 1024, 4096])
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_train-"))
    cache = str(work / "cache")
    out: dict = {"benchmark": "bench_train", "command": "python benchmarks/bench_train.py " + " ".join(argv or sys.argv[1:]),
                 "machine": machine()}
    if "timing" in args.parts:
        cold_cache = str(work / "cold-cache")
        cold = train_process(["--num-envs", "1024"], work / "cold", cold_cache)
        warm = train_process(["--num-envs", "1024"], work / "warm", cold_cache)
        out["timing"] = {
            "cold_process_s": cold["process_wall_s"], "warm_process_s": warm["process_wall_s"],
            "cold_compile_s": cold["summary"]["compile_seconds"], "warm_compile_s": warm["summary"]["compile_seconds"],
            "cold_train_s": cold["summary"]["train_seconds"], "warm_train_s": warm["summary"]["train_seconds"],
            "env_steps": warm["summary"]["env_steps"], "goal": "warm <= 10 s, cold <= 20 s"}
        print(f"timing: cold {cold['process_wall_s']:.1f} s (compile {cold['summary']['compile_seconds']:.1f} s), "
              f"warm {warm['process_wall_s']:.1f} s (compile {warm['summary']['compile_seconds']:.1f} s)", flush=True)
    if "seeds" in args.parts:
        runs = []
        for seed in args.seeds:
            r = train_process(["--num-envs", "1024", "--seed", str(seed)], work / f"seed{seed}", cache)
            s = r["summary"]
            runs.append({"seed": seed, "success_rate": s["success_rate"], "reward_per_action": s["reward_per_action"],
                         "mean_episode_length": s["mean_episode_length"], "episodes": s["episodes"],
                         "ended_missed_gate": s["ended_missed_gate"], "ended_boundary": s["ended_boundary"],
                         "ended_timeout": s["ended_timeout"], "env_steps": s["env_steps"],
                         "process_wall_s": r["process_wall_s"]})
            print(f"seed {seed}: success {100 * s['success_rate']:.1f} % ({s['episodes']} episodes), "
                  f"{r['process_wall_s']:.1f} s", flush=True)
        rates = [r["success_rate"] for r in runs]
        out["seeds"] = {"runs": runs, "success_mean": statistics.mean(rates),
                        "success_std": statistics.pstdev(rates), "goal": "mean >= 0.95 (paper: 0.87 +- 0.031)"}
        print(f"success over {len(rates)} seeds: {100 * statistics.mean(rates):.1f} +- "
              f"{100 * statistics.pstdev(rates):.1f} %", flush=True)
    if "scaling" in args.parts:
        rows = []
        for n in args.envs:
            r = train_process(["--num-envs", str(n)], work / f"envs{n}", cache)
            s = r["summary"]
            rows.append({"num_envs": n, "steady_steps_per_s": round(steady_sps(r["metrics"])),
                         "peak_rss_mb": s.get("peak_rss_mb"), "success_rate": s["success_rate"],
                         "env_steps": s["env_steps"], "process_wall_s": r["process_wall_s"]})
            print(f"{n:5d} envs: {rows[-1]['steady_steps_per_s']:,} steps/s, peak {s.get('peak_rss_mb')} MB, "
                  f"success {100 * s['success_rate']:.1f} %", flush=True)
        out["scaling"] = rows
    path = save_json("bench_train", out)
    print(f"saved {path}")


if __name__ == "__main__":
    main()
