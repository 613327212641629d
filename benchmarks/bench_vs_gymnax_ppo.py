"""Side by side on one machine and one course: this project's `train.py` and
rejax's PPO (a gymnax-interface trainer from the registry) through the gymnax
wrapper (`dg.make_gymnax`), each for the same number of env steps.

    pip install -e ".[gymnax]"      # gymnax 0.0.9 + rejax 0.1.3
    python -m benchmarks.bench_vs_gymnax_ppo

The course: whatever `python train.py` trains on by default, read back from
its run folder (config.json's env parameters); the rejax side gets the same
course through `dg.make_gymnax("paper", **fields that differ from the paper
scenario)`, checked equal leaf by leaf before anything is compared.

The budget: train.py's default `--timesteps` rounds up to whole training
steps; rejax gets `total_timesteps` = the env steps train.py actually took
(307,200 at train.py's defaults: 75 of rejax's 4,096-step evaluation
periods, so both learn from the same number of transitions; rejax rounds
other budgets up to whole periods, and the JSON records both counts).

The recipes, each as documented: `python train.py` with its defaults, and
`rejax.PPO.create(env=env, env_params=params, total_timesteps=N)` with every
other setting at rejax 0.1.3's defaults (64 envs x 64 steps, 16 minibatches,
8 epochs, lr 3e-4, entropy 0.01, Gaussian 64x64 swish networks, no
normalisation, its 128-episode evaluation every 4,096 steps), then
`jax.jit(algo.train)(key)`; the episode length is the env's own
(`env_params.max_steps_in_episode`, which rejax reads).

Wall time: the whole process for both (start, imports, compiles, training,
each one's own evaluations, writing its result): train.py cold (an empty
compilation cache) and warm (its default persistent cache filled by the cold
run; the median of --warm-runs); rejax once, as it runs by default (no
persistent cache). Reported as ratios, rejax / train.py.
Success: both policies' deterministic actions (rejax: its Gaussian's mean,
clipped to the action box as rejax clips its samples) on the same 1,024
fresh episodes through the core env (`dg.evaluate`).
Saves benchmarks/results/bench_vs_gymnax_ppo.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np

import dronegates_jax as dg
from benchmarks._common import describe, machine, save_json, train_process
from dronegates_jax.cli.common import prepare_jax_env

ROOT = Path(__file__).resolve().parents[1]
KEEP = ("success_rate", "success_rate_std", "reward_per_action", "mean_return", "mean_return_trained",
        "mean_episode_length", "mean_gates_passed", "ended_success", "ended_boundary", "ended_missed_gate",
        "ended_timeout", "ended_infeasible")  # the evaluation's figures recorded for each side


def course_changes(course) -> dict:
    """The fields of ``course`` (an EnvParams) that differ from the paper
    scenario's, as JSON values: what ``make_gymnax("paper", ...)`` needs."""
    # JAX: these import it, and this runs after prepare_jax_env
    from dronegates_jax.storage.run_folder import env_params_to_json
    from dronegates_jax.env.scenarios import SCENARIOS

    paper, ours = env_params_to_json(SCENARIOS["paper"]), env_params_to_json(course)
    return {k: v for k, v in ours.items() if v != paper[k]}


def gymnax_course(changes: dict):
    """(env, env_params): the paper scenario with ``changes`` (JSON values) applied."""
    from dronegates_jax.params import is_static  # JAX: params imports it (after prepare_jax_env or in the child)

    kw = {k: (tuple(v) if isinstance(v, list) else v) if is_static(k) else np.asarray(v, np.float32)
          for k, v in changes.items()}
    return dg.make_gymnax("paper", **kw)


def rejax_child(out: Path, changes: dict, timesteps: int, seed: int) -> None:
    """The rejax process (timed whole by the parent): rejax's documented use,
    PPO.create(...) then jax.jit(algo.train)(key); writes the actor's
    parameters and rejax's own evaluations."""
    # optional dependency (the gymnax extra), and JAX: only in this child process
    import flax.serialization
    import jax
    from rejax import PPO

    env, env_params = gymnax_course(changes)
    algo = PPO.create(env=env, env_params=env_params, total_timesteps=timesteps)
    ts, (lengths, returns) = jax.jit(algo.train)(jax.random.PRNGKey(seed))
    returns.block_until_ready()
    out.mkdir(parents=True, exist_ok=True)
    (out / "actor.msgpack").write_bytes(flax.serialization.to_bytes(ts.actor_ts.params))
    (out / "rejax.json").write_text(json.dumps({
        "env_steps": int(ts.global_step), "num_envs": algo.num_envs, "num_steps": algo.num_steps,
        "eval_freq": algo.eval_freq, "eval_mean_return": [float(r) for r in returns.mean(axis=1)],
        "eval_mean_length": [float(n) for n in lengths.mean(axis=1)]}))


def rejax_policy(changes: dict, actor_bytes: bytes):
    """The trained actor's deterministic action: its Gaussian's mean
    (rejax's GaussianPolicy._action_dist; rejax's own act() samples), clipped
    to the action box. obs (..., 20) -> (..., 3)."""
    # optional dependency (the gymnax extra), and JAX (called after prepare_jax_env)
    import flax.serialization
    import jax
    import jax.numpy as jnp
    from rejax import PPO

    env, env_params = gymnax_course(changes)
    actor = PPO.create(env=env, env_params=env_params).actor  # the network rejax trained
    template = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, dg.OBS_SIZE)), jax.random.PRNGKey(0))
    params = flax.serialization.from_bytes(template, actor_bytes)

    def policy(obs):
        mean = actor.apply(params, obs, method=lambda module, o: module._action_dist(o).loc)
        return jnp.clip(mean, -1.0, 1.0)

    return policy


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=None, help="passed to train.py (default: train.py's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1024, help="fresh evaluation episodes for each policy")
    ap.add_argument("--warm-runs", type=int, default=2, help="warm train.py processes, the median reported")
    ap.add_argument("--rejax-child", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--changes", type=str, default="{}", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def ours_processes(args, work: Path, base: list[str]) -> tuple[dict, list[float]]:
    """train.py's defaults, the whole process, cold (empty cache) then --warm-runs times warm:
    the cold run and the warm runs' wall seconds."""
    cold = train_process(base, work / "ours-cold", str(work / "cache"))
    print(f"train.py (cold): {cold['process_wall_s']:.1f} s", flush=True)
    warm_runs = []
    for i in range(args.warm_runs):
        r = train_process(base, work / f"ours-warm{i}", str(work / "cache"))
        warm_runs.append(r["process_wall_s"])
        print(f"train.py (warm): {r['process_wall_s']:.1f} s", flush=True)
    return cold, warm_runs


def check_same_course(course, changes: dict) -> None:
    """Raises unless the rejax side's course (``gymnax_course(changes)``) is ``course`` leaf by leaf."""
    import jax  # JAX: called after prepare_jax_env

    _, rejax_params = gymnax_course(changes)
    same = jax.tree.leaves(jax.tree.map(lambda a, b: bool((a == b).all()), rejax_params.course, course))
    statics = [f for f in ("obs_mode", "horizon_mode", "imm_models", "imm_prediction")
               if getattr(rejax_params.course, f) != getattr(course, f)]
    if not all(same) or statics or int(rejax_params.max_steps_in_episode) != int(course.max_steps):
        raise RuntimeError(f"train.py's course and the rejax course differ ({statics})")


def rejax_process(work: Path, changes: dict, budget: int, seed: int) -> tuple[float, dict]:
    """rejax in its own process, timed whole, for ``budget`` env steps: its wall seconds and rejax.json."""
    child = [sys.executable, "-m", "benchmarks.bench_vs_gymnax_ppo", "--rejax-child", str(work / "rejax"),
             "--changes", json.dumps(changes), "--timesteps", str(budget), "--seed", str(seed)]
    t0 = time.perf_counter()
    res = subprocess.run(child, capture_output=True, text=True, cwd=ROOT)
    rejax_wall = round(time.perf_counter() - t0, 2)
    if res.returncode != 0:
        raise RuntimeError(f"the rejax process failed:\n{res.stderr[-3000:]}")
    rejax_info = json.loads((work / "rejax" / "rejax.json").read_text())
    print(f"rejax PPO: {rejax_wall:.1f} s for {rejax_info['env_steps']:,} steps", flush=True)
    if rejax_info["env_steps"] != budget:  # rejax trains in whole evaluation periods (eval_freq env steps)
        print(f"note: rejax rounded {budget:,} up to {rejax_info['env_steps']:,} env steps", flush=True)
    return rejax_wall, rejax_info


def ours_entry(base: list[str], ours_run, cold: dict, warm_runs: list[float], budget: int, ours_eval: dict) -> dict:
    return {"settings": "python train.py " + " ".join(base) + " (every other flag at its default: preset "
                        f"{ours_run.config['train']['preset']}, {ours_run.config['train']['num_envs']} envs)",
            "warm_process_s": statistics.median(warm_runs), "warm_process_runs_s": warm_runs,
            "cold_process_s": cold["process_wall_s"], "env_steps": budget,
            **{k: ours_eval[k] for k in KEEP if k in ours_eval}}


def rejax_entry(budget: int, rejax_wall: float, rejax_info: dict, rejax_eval: dict) -> dict:
    return {"settings": f"rejax {metadata.version('rejax')} PPO.create(env=env, env_params=env_params, "
                        f"total_timesteps={budget}) at its defaults ({rejax_info['num_envs']} envs x "
                        f"{rejax_info['num_steps']} steps, its evaluation every {rejax_info['eval_freq']} "
                        f"steps), gymnax {metadata.version('gymnax')}",
            "process_s": rejax_wall, "env_steps": rejax_info["env_steps"],
            "own_eval_first_last_mean_return": [rejax_info["eval_mean_return"][0],
                                                rejax_info["eval_mean_return"][-1]],
            "own_eval_last_mean_length": rejax_info["eval_mean_length"][-1],
            **{k: rejax_eval[k] for k in KEEP if k in rejax_eval}}


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.rejax_child is not None:
        rejax_child(args.rejax_child, json.loads(args.changes), args.timesteps, args.seed)
        return

    t_start = time.perf_counter()
    prepare_jax_env()
    # JAX only after prepare_jax_env
    import jax

    from dronegates_jax.evaluation import rollout as evaluation
    from dronegates_jax.storage.run_folder import load_run

    print(describe(machine()), flush=True)
    work = Path(tempfile.mkdtemp(prefix="vs_gymnax_ppo-"))
    base = ["--seed", str(args.seed)] + ([] if args.timesteps is None else ["--timesteps", str(args.timesteps)])
    cold, warm_runs = ours_processes(args, work, base)
    ours_run = load_run(work / "ours-cold")
    budget = int(cold["summary"]["env_steps"])
    course = ours_run.env_params
    changes = course_changes(course)
    check_same_course(course, changes)  # the same course on both sides, before either side is compared
    rejax_wall, rejax_info = rejax_process(work, changes, budget, args.seed)

    # the same fresh episodes for both policies
    key = jax.random.PRNGKey(10_000 + args.seed)
    ours_eval = evaluation.evaluate(ours_run.policy, course, key, args.episodes)
    rejax_eval = evaluation.evaluate(rejax_policy(changes, (work / "rejax" / "actor.msgpack").read_bytes()), course,
                                     key, args.episodes)
    warm = statistics.median(warm_runs)
    cmd = "python -m benchmarks.bench_vs_gymnax_ppo"
    result = {
        "benchmark": "bench_vs_gymnax_ppo",
        "command": " ".join([cmd, *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine(),
        "versions": {p: metadata.version(p) for p in ("gymnax", "rejax", "jax", "brax")},
        "course": "train.py's default course (its run folder's env parameters); the paper scenario with env_changes",
        "env_changes": changes,
        "episodes": args.episodes, "seed": args.seed, "env_steps": budget,
        "ours": ours_entry(base, ours_run, cold, warm_runs, budget, ours_eval),
        "rejax": rejax_entry(budget, rejax_wall, rejax_info, rejax_eval),
        "time_ratio_rejax_over_ours_warm": round(rejax_wall / warm, 2),
        "time_ratio_rejax_over_ours_cold": round(rejax_wall / cold["process_wall_s"], 2),
    }
    result["benchmark_wall_s"] = round(time.perf_counter() - t_start, 1)
    path = save_json("bench_vs_gymnax_ppo", result)
    print(f"{budget:,} env steps each: success {100 * ours_eval['success_rate']:.1f} % (train.py) vs "
          f"{100 * rejax_eval['success_rate']:.1f} % (rejax); rejax's whole process takes "
          f"{result['time_ratio_rejax_over_ours_warm']}x train.py's warm, "
          f"{result['time_ratio_rejax_over_ours_cold']}x its cold")
    print(f"saved {path} ({result['benchmark_wall_s']:.0f} s in all)")


if __name__ == "__main__":
    main()
