"""Training goals, measured: success over seeds, whole-process wall time cold
and warm, and throughput / memory against the number of envs.

    python -m benchmarks.bench_train                 # all three parts
    python -m benchmarks.bench_train --parts seeds   # or: timing, scaling

Every run is `python train.py ...` in a subprocess (so wall time is the whole
process, and peak memory is that process's), with its summary.json read back.
- seeds: `train.py --num-envs 1024 --seed S` for S in --seeds; success_rate on
  1,024 fresh episodes; mean and std over seeds; each run's preset settings
  that steer by hand (aim_gain, forward_bias: 0 by default) recorded beside it.
- timing: the same command with an empty compilation cache (cold, --cold-runs
  times, each its own empty cache), then again on the cache the first filled
  (warm, --warm-runs times): medians, min and max, and whether every run wrote
  the same policy bytes; beside them, before and after, the reference Brax PPO
  point-mass run (benchmarks/point_mass_ppo.py, whole process) and each
  median's ratio to it.
- scaling: --num-envs 256, 1024, 4096, each run twice on one cache (the
  second measured, with its programs loaded): steady training steps/s (env
  steps between the first and last epoch-end over the wall time between
  them) and the process's peak resident memory.
Prints (and records as "trained_on" and "machine") the backend and device
train.py ran on, so that a GPU figure is labelled as one.
Saves benchmarks/results/bench_train.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from benchmarks._common import RESULTS, describe, machine, point_mass_process, save_json, steady_sps, train_process
from dronegates_jax.runtime.files import read_json  # JAX-free: this process starts no JAX until the end


def hand_steering(run: Path) -> dict:
    """What of a run's policy is not the network's (config.json's spec): all 0 for the default."""
    spec = read_json(run / "config.json")["spec"]
    return {k: spec.get(k, 0.0) for k in ("aim_gain", "forward_bias")}


def _stats(runs: list[dict], key: str) -> dict:
    """The runs' values of ``key`` (a summary.json key, or "process": the whole-process wall time) and their spread."""
    values = [r["process_wall_s"] if key == "process" else r["summary"][key] for r in runs]
    return {"runs": values, "median": statistics.median(values), "min": min(values), "max": max(values)}


def timing(args, work: Path, label) -> dict:
    """The timing part: cold and warm train.py processes between two point-mass reference runs."""
    # Repeated: on a shared machine one process's wall time varies by ~15 %
    # from run to run; the goal is read on the medians. The reference beside
    # them (a shared machine's speed drifts): Brax PPO on a point mass, 300k
    # steps, whole process, before and after.
    ref_before = point_mass_process()
    colds = [label(train_process(["--num-envs", "1024"], work / f"cold{i}", str(work / f"cold-cache{i}")))
             for i in range(args.cold_runs)]
    warms = [train_process(["--num-envs", "1024"], work / f"warm{i}", str(work / "cold-cache0"))
             for i in range(args.warm_runs)]
    ref_after = point_mass_process()
    ref = (ref_before + ref_after) / 2
    t = {
        "cold_process_s": _stats(colds, "process"), "warm_process_s": _stats(warms, "process"),
        "cold_compile_s": _stats(colds, "compile_seconds"), "warm_compile_s": _stats(warms, "compile_seconds"),
        "cold_train_s": _stats(colds, "train_seconds"), "warm_train_s": _stats(warms, "train_seconds"),
        "warm_programs": warms[-1]["summary"]["programs"], "env_steps": warms[0]["summary"]["env_steps"],
        "same_policy": len({(work / f"{n}/policy.msgpack").read_bytes()
                            for n in [f"cold{i}" for i in range(len(colds))] +
                            [f"warm{i}" for i in range(len(warms))]}) == 1,
        "point_mass_ppo_process_s": {"before": ref_before, "after": ref_after, "mean": ref},
        "success_rate": statistics.median(r["summary"]["success_rate"] for r in colds + warms),
        "ratio_goal": "cold <= 1.0 x, warm <= 0.5 x the point-mass PPO run (medians)"}
    t["cold_ratio_to_point_mass_ppo"] = round(t["cold_process_s"]["median"] / ref, 3)
    t["warm_ratio_to_point_mass_ppo"] = round(t["warm_process_s"]["median"] / ref, 3)
    print(f"point-mass Brax PPO, 300k steps, whole process: {ref_before:.1f} s before, {ref_after:.1f} s after; "
          f"train.py cold {t['cold_ratio_to_point_mass_ppo']:.2f} x, warm {t['warm_ratio_to_point_mass_ppo']:.2f} x, "
          f"success {100 * t['success_rate']:.1f} %", flush=True)
    print(f"timing: cold median {t['cold_process_s']['median']:.1f} s {t['cold_process_s']['runs']} "
          f"(compile {t['cold_compile_s']['median']:.1f} s), warm median {t['warm_process_s']['median']:.1f} s "
          f"{t['warm_process_s']['runs']} (compile {t['warm_compile_s']['median']:.1f} s, programs "
          f"{t['warm_programs']}), every run the same policy: {t['same_policy']}", flush=True)
    return t


def seeds(args, work: Path, cache: str, label) -> dict:
    """The seeds part: one train.py run per seed, its success and how its episodes ended."""
    runs = []
    for seed in args.seeds:
        r = label(train_process(["--num-envs", "1024", "--seed", str(seed)], work / f"seed{seed}", cache))
        s = r["summary"]
        runs.append({"seed": seed, "success_rate": s["success_rate"], "reward_per_action": s["reward_per_action"],
                     "mean_episode_length": s["mean_episode_length"], "episodes": s["episodes"],
                     "ended_missed_gate": s["ended_missed_gate"], "ended_boundary": s["ended_boundary"],
                     "ended_timeout": s["ended_timeout"], "env_steps": s["env_steps"],
                     "process_wall_s": r["process_wall_s"], "hand_steering": hand_steering(work / f"seed{seed}")})
        print(f"seed {seed}: success {100 * s['success_rate']:.1f} % ({s['episodes']} episodes), "
              f"{r['process_wall_s']:.1f} s", flush=True)
    rates = [r["success_rate"] for r in runs]
    print(f"success over {len(rates)} seeds: {100 * statistics.mean(rates):.1f} +- "
          f"{100 * statistics.pstdev(rates):.1f} %", flush=True)
    return {"runs": runs, "success_mean": statistics.mean(rates), "success_std": statistics.pstdev(rates),
            "goal": "mean >= 0.97, std <= 0.02, the policy the network alone (paper: 0.87 +- 0.031)"}


def scaling(args, work: Path, cache: str, label) -> list[dict]:
    """The scaling part: steady steps/s and peak memory at each --envs, on a cache filled by a first run."""
    rows = []
    for n in args.envs:
        # a first run fills the caches: the measured one's epochs do not
        # share the CPU with the evaluator's compile (train() overlaps them)
        train_process(["--num-envs", str(n)], work / f"envs{n}-first", cache)
        r = label(train_process(["--num-envs", str(n)], work / f"envs{n}", cache))
        s = r["summary"]
        rows.append({"num_envs": n, "steady_steps_per_s": round(steady_sps(r["metrics"])),
                     "peak_rss_mb": s.get("peak_rss_mb"), "success_rate": s["success_rate"],
                     "env_steps": s["env_steps"], "process_wall_s": r["process_wall_s"]})
        print(f"{n:5d} envs: {rows[-1]['steady_steps_per_s']:,} steps/s, peak {s.get('peak_rss_mb')} MB, "
              f"success {100 * s['success_rate']:.1f} %", flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", default=["seeds", "timing", "scaling"],
                    choices=["seeds", "timing", "scaling"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--envs", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--cold-runs", type=int, default=3, help="timing: processes with an empty cache each")
    ap.add_argument("--warm-runs", type=int, default=5, help="timing: processes on the first cold run's cache")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_train-"))
    cache = str(work / "cache")
    out: dict = {"benchmark": "bench_train", "command": "python -m benchmarks.bench_train " + " ".join(argv or sys.argv[1:]),
                 "machine": None}  # at the end: JAX here would take a GPU's memory from train.py's processes

    def label(run: dict) -> dict:
        """Prints once what train.py ran on (its summary.json's backend and device)."""
        if "trained_on" not in out:
            s = run["summary"]
            out["trained_on"] = {"backend": s.get("backend"), "device": s.get("device")}
            print(f"train.py runs on backend {s.get('backend')}, device {s.get('device')}", flush=True)
        return run

    if "timing" in args.parts:
        out["timing"] = timing(args, work, label)
    if "seeds" in args.parts:
        out["seeds"] = seeds(args, work, cache, label)
    if "scaling" in args.parts:
        out["scaling"] = scaling(args, work, cache, label)
    out["machine"] = machine()
    print(describe(out["machine"]), flush=True)
    previous = RESULTS / "bench_train.json"
    if previous.exists():  # the parts not run this time keep their last results
        kept = {k: v for k, v in read_json(previous).items() if k in ("seeds", "timing", "scaling") and k not in out}
        out = {**kept, **out, "parts_from_an_earlier_command": sorted(kept)}
    path = save_json("bench_train", out)
    print(f"saved {path}")


if __name__ == "__main__":
    main()
