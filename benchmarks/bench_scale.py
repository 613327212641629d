"""One process against several on JAX's distributed runtime, on this machine.

    python -m benchmarks.bench_scale [--num-envs 1024] [--timesteps 300000] [--processes 2]

- training: `train.py --num-envs N --timesteps T` as one process, then as
  --processes processes x 1 device (a free local port, gloo collectives), the
  same total envs and steps; each after a one-step warm-up run that fills
  JAX's compilation cache with the programs of that shape (all but learn,
  whose learning-rate schedule spans the run's length: it compiles in the
  measured run's first epoch, before the steady rate is measured). Per run:
  steady env steps/s (between the first and last epoch-end), the whole
  processes' wall time, the compile seconds and the success on train.py's
  fresh held-out episodes at the trained (nominal) speeds (summary.json).
  The machine's load average is recorded before and after: other work on
  the same cores slows both, and the processes' all-reduces wait on it.
- gradient sync: the cost of averaging the run's gradients across the
  processes, measured inside a run of that many processes: a pmap over a
  lax.scan of K pmeans of a gradient-sized vector (what PPOLoop does once a
  minibatch), per pmean and per training step (PPO's minibatch updates per
  training step), and, for comparison, of the same gradients as Brax's
  pytree (one all-reduce per parameter array) and of the normaliser's psum;
  then a training step's learn program (collect's data, timed alone) as
  PPOLoop builds it, with Brax's pytree pmean instead, and as one process.
No speed-up is expected from several processes sharing a few CPU cores: the
point is a correct, measured path. Saves benchmarks/results/bench_scale.json.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import describe, machine, save_json, steady_sps
from dronegates_jax.cli.common import prepare_jax_env
from dronegates_jax.runtime import distributed
from dronegates_jax.runtime.files import read_float_csv, read_json

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_processes(cmd: list[str], n: int, logs: Path, name: str, cache: str) -> float:
    """``cmd`` as ``n`` processes (one plainly when n is 1); their wall time. Fails on a non-zero exit."""
    env = {**os.environ, "DRONEGATES_JAX_CACHE": cache}
    port, procs = free_port(), []
    t0 = time.perf_counter()
    for i in range(n):
        flags = [] if n == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                                   "--process-id", str(i)]
        with open(logs / f"{name}{i}.out", "w") as out, open(logs / f"{name}{i}.err", "w") as err:
            procs.append(subprocess.Popen([sys.executable, *cmd, *flags], stdout=out, stderr=err, cwd=ROOT,
                                          env=env))
    codes = [p.wait() for p in procs]
    wall = time.perf_counter() - t0
    if any(codes):
        raise RuntimeError(f"{' '.join(cmd)} x {n} failed ({codes}):\n"
                           + (logs / f"{name}0.err").read_text()[-2000:])
    return wall


def train(n: int, args, work: Path, cache: str) -> dict:
    """train.py as ``n`` processes after a warm-up run of the same shape: its row of figures, printed."""
    # the same programs (their shapes do not depend on the length of a run): fills JAX's cache
    run_processes([str(ROOT / "train.py"), "--num-envs", str(args.num_envs), "--timesteps", "1", "--epochs", "1",
                   "--episodes", "128", "--out", str(work / f"warm{n}")], n, work, f"warm{n}-", cache)
    out = work / f"run{n}"
    flags = ["--num-envs", str(args.num_envs), "--timesteps", str(args.timesteps), "--seed", str(args.seed),
             "--episodes", str(args.episodes)]
    wall = run_processes([str(ROOT / "train.py"), *flags, "--out", str(out)], n, work, f"run{n}-", cache)
    s, rows = read_json(out / "summary.json"), read_float_csv(out / "metrics.csv")
    row = {"processes": n, "devices_per_process": 1,
           "command": "python train.py " + " ".join(flags) + ("" if n == 1 else
                      f" --coordinator 127.0.0.1:PORT --num-processes {n} --process-id I  (I = 0..{n - 1})"),
           "steady_steps_per_s": round(steady_sps(rows)), "process_wall_s": round(wall, 2),
           "train_seconds": s["train_seconds"], "compile_seconds": s["compile_seconds"],
           "env_steps": s["env_steps"], "success_rate": s["success_rate"], "episodes": s["episodes"],
           "reward_per_action": s["reward_per_action"], "backend": s.get("backend"), "device": s.get("device")}
    print(f"{n} process(es): {row['steady_steps_per_s']:,} steps/s steady, {wall:.1f} s whole, success "
          f"{100 * s['success_rate']:.1f} % on {s['episodes']} held-out episodes", flush=True)
    return row


def sync_worker(argv) -> None:
    """One process of the gradient-sync measurement (started by ``sync``)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--num-envs", type=int)
    ap.add_argument("--pmeans", type=int)
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--out")
    distributed.add_flags(ap)
    args = ap.parse_args(argv)
    prepare_jax_env()
    procs = distributed.start(distributed.check_flags(args))

    # JAX only after prepare_jax_env and distributed.start
    import jax
    from jax.flatten_util import ravel_pytree

    from dronegates_jax.training.ppo_loop import AXIS, PPOSettings
    from dronegates_jax.storage.run_folder import params_template
    from dronegates_jax.training.train_config import TrainConfig

    spec = TrainConfig(num_envs=args.num_envs, processes=procs.count).resolved()
    norm, policy, value = params_template(spec)
    grads = {"policy": policy, "value": value}
    flat, _ = ravel_pytree(grads)
    k = args.pmeans

    def scanned(step):
        return jax.pmap(lambda x: jax.lax.scan(lambda c, _: (step(c), None), x, None, length=k)[0], axis_name=AXIS)

    def tree_pmean(tree):
        return jax.tree.map(lambda a: a + 1e-7, jax.lax.pmean(tree, AXIS))

    stats = {"count": norm.count, "mean": norm.mean, "summed_variance": norm.summed_variance}
    cases = {"flat_gradients": (scanned(tree_pmean), flat),
             "pytree_gradients": (scanned(tree_pmean), grads),
             "normaliser_psum": (scanned(lambda t: jax.tree.map(lambda a: a * 0.5, jax.lax.psum(t, AXIS))), stats)}
    result = {"gradient_floats": int(flat.size), "gradient_arrays": len(jax.tree.leaves(grads)),
              "pmeans_per_call": k}
    for name, (fn, tree) in cases.items():
        x = jax.tree.map(lambda a: np.asarray(a)[None], tree)  # one local device
        jax.block_until_ready(fn(x))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            times.append(time.perf_counter() - t0)
        result[f"{name}_ms"] = round(1e3 * float(np.median(times)) / k, 4)
    settings = PPOSettings.from_spec(spec)
    result["gradient_steps_per_training_step"] = settings.gradient_steps_per_training_step
    result["env_steps_per_training_step"] = settings.env_steps_per_training_step
    result.update(learn_step_ms(spec, args.num_envs, args.repeats))
    if procs.writer:
        Path(args.out).write_text(json.dumps(result))


def learn_step_ms(spec: dict, num_envs: int, repeats: int) -> dict:
    """A training step's learn program (PPO's minibatch updates, the gradients
    averaged across every process) timed in this run of processes, as PPOLoop
    builds it and, with several processes, with Brax's pytree pmean instead."""
    # JAX: called in a sync worker, after distributed.start
    import jax

    from dronegates_jax._brax import gradients
    from dronegates_jax.wrappers.brax_env import DroneGatesEnv
    from dronegates_jax.training.ppo_loop import AXIS
    from dronegates_jax.training.train_config import TrainConfig
    from dronegates_jax.training.run import make_loop

    config = TrainConfig(num_envs=num_envs, processes=jax.process_count())
    loop = make_loop(spec, DroneGatesEnv(config.env_params(spec)), num_envs, 1, 1, anneal_env_steps=300_000)
    def brax_learn():  # Brax's loss_and_pgrad: one all-reduce per parameter array
        loop._loss_and_grad = gradients.loss_and_pgrad(loop._loss_fn, pmap_axis_name=AXIS, has_aux=True)
        return jax.pmap(loop._learn_step, axis_name=AXIS, donate_argnums=(0,))

    variants = {"learn_ms": lambda: loop._learn}
    if jax.process_count() > 1:
        variants["learn_pytree_pmean_ms"] = brax_learn
    state = loop.init(0)
    keys, _ = loop._epoch_keys(state)
    training, env_state = state.training, state.env_state
    out = {}
    for name, make in variants.items():
        learn = make()
        times = []
        for i in range(repeats + 1):
            env_state, data, normalizer, key_sgd, keys = loop._collect(training, env_state, keys)
            jax.block_until_ready(data)
            t0 = time.perf_counter()
            training, _ = learn(training, data, normalizer, key_sgd)
            jax.block_until_ready(training)
            if i:  # the first call compiles
                times.append(time.perf_counter() - t0)
        out[name] = round(1e3 * float(np.median(times)), 1)
    return out


def sync(args, work: Path, cache: str) -> dict:
    """The gradient-sync figures: sync workers as --processes processes, then as one (its learn step), printed."""
    def worker(n: int) -> dict:
        out = work / f"sync{n}.json"
        # as a module from the repository root (run_processes' cwd), so that benchmarks/ imports
        cmd = ["-m", "benchmarks.bench_scale", "--sync-worker", "--num-envs", str(args.num_envs), "--pmeans",
               str(args.pmeans), "--repeats", "5", "--out", str(out)]
        run_processes(cmd, n, work, f"sync{n}-", cache)
        return json.loads(out.read_text())

    r = worker(args.processes)
    r["one_process_learn_ms"] = worker(1)["learn_ms"]
    per_step = r["gradient_steps_per_training_step"]
    r["flat_gradients_ms_per_training_step"] = round(r["flat_gradients_ms"] * per_step + r["normaliser_psum_ms"], 2)
    r["pytree_gradients_ms_per_training_step"] = round(r["pytree_gradients_ms"] * per_step
                                                       + r["normaliser_psum_ms"], 2)
    print(f"gradient sync across {args.processes} processes: {r['flat_gradients_ms']:.3f} ms a pmean of "
          f"{r['gradient_floats']:,} floats as one vector (PPOLoop), {r['pytree_gradients_ms']:.3f} ms as Brax's "
          f"{r['gradient_arrays']} arrays; per training step ({per_step} minibatch updates and the normaliser's "
          f"psum): {r['flat_gradients_ms_per_training_step']:.1f} ms (pytree: "
          f"{r['pytree_gradients_ms_per_training_step']:.1f} ms); the learn step {r['learn_ms']:.0f} ms "
          f"({r['learn_pytree_pmean_ms']:.0f} ms with Brax's pytree pmean), one process "
          f"{r['one_process_learn_ms']:.0f} ms", flush=True)
    return r


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--pmeans", type=int, default=200, help="gradient sync: pmeans per timed call")
    ap.add_argument("--cache", default=None, help="compilation cache (default: a fresh one)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_scale-"))
    cache = args.cache or str(work / "cache")
    load_before = os.getloadavg()
    one, several = train(1, args, work, cache), train(args.processes, args, work, cache)
    sync_cost = sync(args, work, cache)
    step_ms = 1e3 * sync_cost["env_steps_per_training_step"] / several["steady_steps_per_s"]
    facts = machine()
    print(describe(facts), flush=True)
    payload = {
        "benchmark": "bench_scale", "command": "python -m benchmarks.bench_scale " + " ".join(argv or sys.argv[1:]),
        "machine": facts, "load_average_1_5_15_min": {"before": [round(x, 2) for x in load_before],
                                                       "after": [round(x, 2) for x in os.getloadavg()]},
        "runs": [one, several],
        "steps_per_s_ratio": round(several["steady_steps_per_s"] / one["steady_steps_per_s"], 3),
        "gradient_sync": {**sync_cost, "training_step_ms": round(step_ms, 1),
                          "share_of_training_step": round(sync_cost["flat_gradients_ms_per_training_step"] / step_ms,
                                                          3)},
        "goal": f"{args.processes} processes reach the same success band as one (>= 0.90 held-out at nominal "
                "speeds); no speed-up expected on 2 cores",
    }
    print(f"{args.processes} processes / 1: {payload['steps_per_s_ratio']:.2f}x the steady steps/s; the gradient "
          f"sync is {100 * payload['gradient_sync']['share_of_training_step']:.0f} % of a training step "
          f"({step_ms:.0f} ms)", flush=True)
    print(f"saved {save_json('bench_scale', payload)}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--sync-worker"]:
        sync_worker(sys.argv[2:])
    else:
        main()
