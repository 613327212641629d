"""Compile cost of train()'s five programs under XLA's defaults and under
``training.CPU_COMPILER_OPTIONS``, side by side in one process.

    python -m benchmarks.bench_compile [--repeats 5]

For the default run (`train.py`: 1,024 envs, preset fast, IMM observation)
each program (init, reset, PPO's collect and learn steps, evaluator) is traced
and lowered once, then
compiled by XLA with each option set (JAX's persistent cache off; wall and
process CPU seconds of the compile alone), and run ``repeats`` times per
option set, alternating, so the machine's drift hits both alike: the median
run time, and whether the two compiled programs give bit-identical outputs
on the same inputs. train() uses the options for the programs that step
the envs (all but learn, whose SGD passes are most of a run's time). Saves
benchmarks/results/bench_compile.json.
"""

from __future__ import annotations

import argparse
import hashlib
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import machine, save_json
from dronegates_jax.training import run as T
from dronegates_jax.wrappers.brax_env import DroneGatesEnv
from dronegates_jax.training.ppo_loop import AXIS

VARIANTS = {"xla_defaults": None, "cpu_compiler_options": T.CPU_COMPILER_OPTIONS}


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _digest(tree) -> str:
    return hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(tree))).hexdigest()[:16]


def programs(config: T.TrainConfig):
    """name -> (jitted or pmapped function, its arguments), as train() builds them."""
    spec = config.resolved()
    env_params = config.env_params(spec)
    env = DroneGatesEnv(env_params)
    plan = T.plan_run(config, spec)
    per_epoch, anneal = plan.steps_per_epoch, plan.anneal
    # one loop makes the inputs, the other the programs measured: JAX would
    # otherwise hand back what the first compiled
    inputs, loop = (T.make_loop(spec, env, config.num_envs, config.devices, per_epoch, anneal) for _ in range(2))
    key = jax.random.PRNGKey(config.seed)
    first = inputs._first(key)
    state = inputs.init(config.seed)
    evaluator = T.make_evaluator(spec, T.PROBE_EPISODES, int(env_params.max_steps))
    step_keys = jax.random.split(key, config.devices)
    # PPO's two steps without donation, so the same inputs can be run again
    collect = jax.pmap(loop._collect_step, axis_name=AXIS)
    # (collect donates the env states: it is given a copy)
    _, data, normalizer, key_sgd, _ = inputs._collect(state.training, jax.tree.map(jnp.copy, state.env_state),
                                                      step_keys)
    return {
        "init": (loop._first, (key,)),
        "reset": (loop._reset, (first[0],)),
        "collect": (collect, (state.training, state.env_state, step_keys)),
        "learn": (jax.pmap(loop._learn_step, axis_name=AXIS), (state.training, data, normalizer, key_sgd)),
        "evaluator": (evaluator.fn, (loop.params(state), env_params, jax.random.PRNGKey(1))),
    }


def measure(name: str, fn, args: tuple, repeats: int) -> dict:
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    row = {"program": name, "trace_and_lower_s": round(time.perf_counter() - t0, 3)}
    compiled = {}
    for variant, options in VARIANTS.items():
        t0, c0 = time.perf_counter(), _cpu()
        compiled[variant] = lowered.compile(options)
        row[f"{variant}_compile_s"] = round(time.perf_counter() - t0, 3)
        row[f"{variant}_compile_cpu_s"] = round(_cpu() - c0, 3)
    outputs, times = {}, {v: [] for v in VARIANTS}
    for i in range(repeats + 1):  # the first round warms up
        for variant, program in compiled.items():
            t0 = time.perf_counter()
            out = jax.block_until_ready(program(*args))
            if i:
                times[variant].append(time.perf_counter() - t0)
            outputs[variant] = _digest(out)
    for variant in VARIANTS:
        row[f"{variant}_run_median_s"] = round(statistics.median(times[variant]), 4)
    row["compile_cpu_ratio"] = round(row["cpu_compiler_options_compile_cpu_s"] / row["xla_defaults_compile_cpu_s"], 3)
    row["run_time_ratio"] = round(row["cpu_compiler_options_run_median_s"] / row["xla_defaults_run_median_s"], 3)
    row["bit_identical"] = len(set(outputs.values())) == 1
    row["used_by_train"] = name != "learn"
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each compiled program per option set")
    args = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    rows = []
    for name, (fn, fn_args) in programs(T.TrainConfig()).items():
        rows.append(measure(name, fn, fn_args, args.repeats))
        r = rows[-1]
        print(f"{name:9s} compile {r['xla_defaults_compile_s']:5.2f} s -> {r['cpu_compiler_options_compile_s']:5.2f} s "
              f"(CPU x{r['compile_cpu_ratio']:.2f}), run {r['xla_defaults_run_median_s']:.4f} s -> "
              f"{r['cpu_compiler_options_run_median_s']:.4f} s (x{r['run_time_ratio']:.2f}), "
              f"bit-identical {r['bit_identical']}", flush=True)
    path = save_json("bench_compile", {
        "command": "python -m benchmarks.bench_compile " + " ".join(sys.argv[1:]),
        "compiler_options": T.CPU_COMPILER_OPTIONS, "repeats": args.repeats, "machine": machine(), "programs": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
