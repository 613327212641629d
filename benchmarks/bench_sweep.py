"""The speed sweep's goals, as ratios to a reference run beside it: the
default grid (6 x 6 cells x 1,024 episodes) as a whole eval.py process,
cold <= 0.8 x and warm <= 0.4 x a Brax PPO point-mass run of 300k steps
(1,024 envs, whole process, ``benchmarks/point_mass_ppo.py``); evaluation throughput.

    python -m benchmarks.bench_sweep [--run runs/NAME]

Without --run it trains one (`train.py --num-envs 1024`) in a temporary
folder. Then:
- the point-mass reference as a whole process (its own empty compilation
  cache), before and after the sweeps (the figure is their mean);
- `python eval.py --run R --sweep speed` as a whole process, with an empty
  compilation cache (cold) and again with the one it filled (warm); the
  sweep's own time (printed by eval.py) is recorded too;
- in-process, after compiling: episodes/s of one cell (--episodes, 1,024 by
  default) and of the whole grid at once.
Saves benchmarks/results/bench_sweep.json.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import machine, point_mass_process, save_json
from dronegates_jax.cli.common import prepare_jax_env  # JAX-free: JAX starts in in_process

ROOT = Path(__file__).resolve().parents[1]
MULTS = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]


def sweep_process(run: Path, cache: str, out: Path) -> dict:
    cmd = [sys.executable, str(ROOT / "eval.py"), "--run", str(run), "--sweep", "speed", "--out", str(out),
           "--cache", cache]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-2000:])
    inner = float(re.search(r"run\(s\) in ([0-9.]+) s", res.stdout).group(1))
    return {"process_wall_s": round(wall, 2), "sweep_s": inner}


def in_process(run: Path, episodes: int) -> dict:
    """Episodes/s in this process, after compiling: one cell of ``episodes`` at
    the nominal speeds, and the whole grid at once."""
    prepare_jax_env()
    # JAX only after prepare_jax_env (the rollout and the run folder import it)
    import jax

    from dronegates_jax.evaluation import rollout as evaluation
    from dronegates_jax.storage.run_folder import load_run

    r = load_run(run)
    params = r.env_params.replace(drone_speed_mult=1.0, gate_speed_mult=1.0)
    horizon = int(params.max_steps)
    one = jax.jit(lambda k: evaluation.rollout(r.policy, params, k, episodes, horizon, pred_error=False))
    jax.block_until_ready(one(jax.random.PRNGKey(0)))
    t0 = time.perf_counter()
    res = jax.block_until_ready(one(jax.random.PRNGKey(1)))
    t_one = time.perf_counter() - t0
    grid = evaluation.speed_grid(params, MULTS, MULTS)
    fn = evaluation.make_sweep_fn(r.policy, episodes, horizon)
    keys = jax.random.split(jax.random.PRNGKey(2), len(MULTS) ** 2)
    jax.block_until_ready(fn(grid, keys))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(grid, keys))
    t_all = time.perf_counter() - t0
    cells = len(MULTS) ** 2
    out = {"one_cell_episodes_per_s": round(episodes / t_one),
           "one_cell_mean_length": float(np.asarray(res["length"]).mean()),
           "all_cells_at_once_episodes_per_s": round(cells * episodes / t_all),
           "all_cells_at_once_s": round(t_all, 2)}
    print(f"throughput: one cell {out['one_cell_episodes_per_s']:,} episodes/s; all {cells} cells at once "
          f"{out['all_cells_at_once_episodes_per_s']:,} episodes/s ({t_all:.1f} s)")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None)
    ap.add_argument("--episodes", type=int, default=1024)
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_sweep-"))
    run = Path(args.run) if args.run else work / "run"
    if not args.run:
        subprocess.run([sys.executable, str(ROOT / "train.py"), "--out", str(run)], check=True, capture_output=True,
                       cwd=ROOT)
    cache = str(work / "cache")
    ref_before = point_mass_process()
    cold = sweep_process(run, cache, work / "cold")
    warm = sweep_process(run, cache, work / "warm")
    ref_after = point_mass_process()
    ref = round((ref_before + ref_after) / 2, 2)
    for r in (cold, warm):
        r["ratio_to_point_mass_ppo"] = round(r["process_wall_s"] / ref, 3)
    print(f"point-mass Brax PPO, 300k steps, whole process: {ref_before:.1f} s before, {ref_after:.1f} s after",
          flush=True)
    print(f"eval.py --sweep speed: cold {cold['process_wall_s']:.1f} s ({cold['ratio_to_point_mass_ppo']:.2f} x; "
          f"sweep {cold['sweep_s']:.1f} s), warm {warm['process_wall_s']:.1f} s "
          f"({warm['ratio_to_point_mass_ppo']:.2f} x; sweep {warm['sweep_s']:.1f} s)", flush=True)
    rates = in_process(run, args.episodes)
    out = {"benchmark": "bench_sweep", "command": "python -m benchmarks.bench_sweep " + " ".join(argv or sys.argv[1:]),
           "machine": machine(), "grid": f"{len(MULTS)} x {len(MULTS)}", "episodes_per_cell": args.episodes,
           "eval_py_cold": cold, "eval_py_warm": warm,
           "point_mass_ppo_process_s": {"before": ref_before, "after": ref_after, "mean": ref},
           "goal": "eval.py --sweep speed whole process: cold <= 0.8 x, warm <= 0.4 x the point-mass PPO run",
           **rates}
    path = save_json("bench_sweep", out)
    print(f"saved {path}")


if __name__ == "__main__":
    main()
