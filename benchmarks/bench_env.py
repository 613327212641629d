"""Environment throughput: env steps/s of jit(lax.scan(vmap(step))).

    python -m benchmarks.bench_env [--envs 1 256 1024 8192] [--modes none imm] [--steps 200] [--repeats 5]

Each measurement is one jitted call that resets ``n`` envs and runs ``steps``
vmapped steps under lax.scan with random actions (biased forward); the figure
is the median over ``repeats`` calls after a warm-up (compile) call. There is no
auto-reset: an episode that ends stays frozen but is still computed, as it is
inside a training batch. Prints (and records under "machine") the backend and
device first, so that a GPU figure is labelled as one.

The reference, measured in the same process at every env count: a bare JAX
point mass (3-D position, a velocity action clipped to the drone's speeds, the
box check, the same vmap + lax.scan, random actions drawn the same way). Each
row's ``ratio_to_point_mass`` is its steps/s over the point mass's at that
batch: the figure that survives this machine's hour-to-hour drift. The
breakdown at the largest batch splits an imm step into gate motion, the IMM
filter and the rest (observation, prediction search, reward, termination),
and XLA's cost analysis counts the flops of one env step, of the IMM's and of
the point mass's, per env step.
Saves benchmarks/results/bench_env.json.

    python -m benchmarks.bench_env --baseline REF [--envs 1024 8192] [--modes none imm] [--pairs 5]

The step of commit REF (``git archive`` into a temporary folder) against the
working tree's, each timed in its own process, alternated A/B/A/B (``pairs``
pairs), the same batches, params and scan; each process gives its median
over ``repeats`` calls, the figure is the median over processes and the
ratio of medians (working tree's steps/s / REF's). Process CPU time is
recorded beside wall time (the machine is shared: CPU time is the less
disturbed by other work). The first process of each side also gives the
breakdown per part (gate motion, IMM step, crossing prediction, observation
and reward) at the largest batch, XLA's flops per env step
(``compiled.cost_analysis()``) and the library calls in the compiled step's
object code (call sites of ``fmodf``, ``sinf``, ``cosf``, ``sincosf`` in the
code XLA emits, from ``--xla_dump_to``). Saves
benchmarks/results/bench_env_baseline.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import jax
import jax.numpy as jnp

import dronegates_jax as dg
from benchmarks._common import describe, machine, save_json

LIBCALLS = ("fmodf", "sinf", "cosf", "sincosf")


def make_run(n: int, steps: int, params: dg.EnvParams):
    def run(key, params):
        obs, state = jax.vmap(dg.reset, in_axes=(0, None))(jax.random.split(key, n), params)

        def body(state, k):
            ka, ks = jax.random.split(k)
            action = jax.random.uniform(ka, (n, 3), minval=-1.0, maxval=1.0) + jnp.array([0.5, 0.0, 0.0])
            obs, state, reward, done, info = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n), state, action, params)
            return state, reward.sum() + obs.sum()

        state, out = jax.lax.scan(body, state, jax.random.split(key, steps))
        return out.sum()

    return jax.jit(run)


def make_point_mass_run(n: int, steps: int):
    """The reference: n point masses stepped ``steps`` times, same scan shape."""
    def run(key, params):
        box, vmax = params.box_size, params.v_max * params.drone_speed_mult
        pos = jax.random.uniform(key, (n, 3)) * box

        def body(pos, k):
            ka, _ = jax.random.split(k)
            action = jax.random.uniform(ka, (n, 3), minval=-1.0, maxval=1.0) + jnp.array([0.5, 0.0, 0.0])
            step = jax.vmap(lambda p, a: p + params.dt * vmax * jnp.clip(a, -1.0, 1.0))
            new = step(pos, action)
            inside = jnp.all((new >= 0.0) & (new <= box), axis=-1)
            reward = jnp.where(inside, -jnp.linalg.norm(new - box, axis=-1), -10.0)
            pos = jnp.where(inside[:, None], new, pos)  # an episode that ends stays frozen
            return pos, reward.sum() + pos.sum()

        pos, out = jax.lax.scan(body, pos, jax.random.split(key, steps))
        return out.sum()

    return jax.jit(run)


def _time(run, params, repeats: int, cpu: list | None = None) -> tuple[float, list[float]]:
    """First call's seconds (compile + run) and the wall seconds of ``repeats``
    more; ``cpu`` (a list) receives each one's process CPU seconds."""
    t0 = time.perf_counter()
    run(jax.random.PRNGKey(0), params).block_until_ready()
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run(jax.random.PRNGKey(i + 1), params).block_until_ready()
        times.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return first, times


def point_mass(n: int, steps: int, repeats: int) -> dict:
    _, times = _time(make_point_mass_run(n, steps), dg.EnvParams(), repeats)
    return {"num_envs": n, "median_s": round(statistics.median(times), 5),
            "steps_per_s": round(n * steps / statistics.median(times))}


def measure(n: int, mode: str, steps: int, repeats: int) -> dict:
    params = dg.EnvParams(obs_mode=mode)
    cpu = []
    compile_s, times = _time(make_run(n, steps, params), params, repeats, cpu)
    med = statistics.median(times)
    return {"num_envs": n, "obs_mode": mode, "steps": steps, "repeats": repeats,
            "first_call_s": round(compile_s, 3), "median_s": round(med, 5),
            "steps_per_s": round(n * steps / med), "min_s": round(min(times), 5),
            "best_steps_per_s": round(n * steps / min(times)),
            "cpu_median_s": round(statistics.median(cpu), 5)}


def breakdown(n: int, steps: int, repeats: int, whole: dict | None = None, reference: dict | None = None) -> dict:
    """Where the time of one imm step goes: the same scan over gate motion alone
    (3 gates per env) and over the IMM filter alone (one step per env), in ms
    per step of n envs, beside the whole env step."""
    from dronegates_jax.env import core
    from dronegates_jax.env import gates
    from dronegates_jax.filters import imm

    params = dg.EnvParams()
    cfg = core.filter_config(params)
    g0 = jax.vmap(gates.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)
    f0 = jax.vmap(imm.init, in_axes=(0, None))(jnp.tile(jnp.array([2.5, 1.5]), (n, 1)), cfg)

    @jax.jit
    def gate_run(g, params):
        step = jax.vmap(gates.step, in_axes=(0, None))
        return jax.lax.scan(lambda g, _: (step(g, params), None), g, None, steps)[0]

    @jax.jit
    def imm_run(f, key):
        z = 0.01 * jax.random.normal(key, (steps, n, 2)) + jnp.array([2.5, 1.5])
        step = jax.vmap(imm.step, in_axes=(0, 0, None))
        return jax.lax.scan(lambda f, zt: (step(f, zt, cfg), None), f, z)[0]

    def ms_per_step(fn, *args):
        jax.block_until_ready(fn(*args))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
        return round(1e3 * statistics.median(times) / steps, 4)

    whole = whole or measure(n, "imm", steps, repeats)  # main's own rows at n where it measured them
    reference = reference or point_mass(n, steps, repeats)
    out = {"num_envs": n, "env_step_ms": round(1e3 * whole["median_s"] / steps, 4),
           "gate_motion_ms": ms_per_step(gate_run, g0, params), "imm_step_ms": ms_per_step(imm_run, f0, jax.random.PRNGKey(1))}
    out["rest_ms"] = round(out["env_step_ms"] - out["gate_motion_ms"] - out["imm_step_ms"], 4)
    out["point_mass_step_ms"] = round(1e3 * reference["median_s"] / steps, 4)
    return out


def flops(n: int) -> dict:
    """XLA's cost analysis of one step of n envs (flops and bytes its ops touch,
    per env step): the whole env step (imm observation), the IMM filter's step
    alone, and the point mass's update. With the measured times it gives the
    arithmetic rate each runs at, and what a ratio to the point mass asks for."""
    from dronegates_jax.env import core
    from dronegates_jax.filters import imm

    params = dg.EnvParams()
    cfg = core.filter_config(params)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, state = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(keys, params)
    action = jnp.zeros((n, 3))
    filt = state.filt
    z = state.meas

    def cost(fn, *args):
        c = jax.jit(fn).lower(*args).compile().cost_analysis()
        c = c[0] if isinstance(c, list) else c
        return {"flops_per_env_step": round(c.get("flops", 0.0) / n, 1),
                "bytes_per_env_step": round(c.get("bytes accessed", 0.0) / n, 1)}

    vmax = params.v_max * params.drone_speed_mult
    return {
        "num_envs": n,
        "env_step": cost(lambda k, s, a: jax.vmap(dg.step, in_axes=(0, 0, 0, None))(k, s, a, params)[:3],
                         keys, state, action),
        "imm_step": cost(lambda f, z: jax.vmap(imm.step, in_axes=(0, 0, None))(f, z, cfg), filt, z),
        "point_mass_step": cost(lambda x, a: jnp.clip(x + params.dt * vmax * jnp.clip(a, -1.0, 1.0), 0.0,
                                                      params.box_size), state.pos, action),
    }


def crossing_ms(n: int, repeats: int) -> float:
    """ms of the crossing prediction (the predicted centre and k, imm) alone,
    for n envs at reset."""
    from dronegates_jax.env import core

    params = dg.EnvParams()
    _, s = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), n), params)
    fn = jax.jit(lambda s, p: [x for i, x in enumerate(jax.vmap(core._crossing_prediction, in_axes=(0, None))(
        s, core._as_jax(p))) if i != 1])  # the true centre (info only) left out, as the timed step drops it
    jax.block_until_ready(fn(s, params))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(s, params))
        times.append(time.perf_counter() - t0)
    return round(1e3 * statistics.median(times), 4)


def libcalls(dump: Path) -> dict:
    """Call sites of LIBCALLS in the object code XLA emitted into ``dump``
    (relocations naming them, per compiled module whose name has env_step_probe)."""
    counts = dict.fromkeys(LIBCALLS, 0)
    objs = sorted(dump.glob("*env_step_probe*.o"))
    for obj in objs:
        out = subprocess.run(["objdump", "-r", str(obj)], capture_output=True, text=True).stdout
        for line in out.splitlines():
            parts = line.split()
            if len(parts) >= 3:
                sym = parts[2].split("-")[0].split("+")[0]
                if sym in counts:
                    counts[sym] += 1
    return {"object_files": len(objs), **counts}


def worker(args) -> None:
    """One side of --baseline: the rows (and with --parts the breakdown, the
    flops and the library calls) of the package on sys.path, as JSON to --json."""
    rows = [measure(n, mode, args.steps, args.repeats) for n in args.envs for mode in args.modes]
    out = {"src": str(Path(dg.__file__).resolve().parents[1]), "rows": rows}
    if args.parts:
        n = max(args.envs)
        imm_row = next((r for r in rows if r["num_envs"] == n and r["obs_mode"] == "imm"), None)
        parts = breakdown(n, args.steps, args.repeats, imm_row, {"median_s": 0.0})
        parts.pop("point_mass_step_ms")
        # one call on states at reset, outside a scan (so not a part of env_step_ms's sum)
        parts["crossing_standalone_ms"] = crossing_ms(n, args.repeats)
        out["breakdown"] = parts
        out["cost_analysis"] = flops(n)
        params = dg.EnvParams()
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        _, state = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(keys, params)

        def env_step_probe(k, s, a, p):
            return jax.vmap(dg.step, in_axes=(0, 0, 0, None))(k, s, a, p)[:4]

        jax.jit(env_step_probe).lower(keys, state, jnp.zeros((n, 3)), params).compile()
        out["libcalls"] = libcalls(Path(args.dump))
    Path(args.json).write_text(json.dumps(out))


def baseline(args, facts: dict) -> None:
    """A/B/A/B: REF's step and the working tree's, each in its own process."""
    ref = subprocess.run(["git", "rev-parse", "--short", args.baseline], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.strip()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                          check=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                text=True, cwd=ROOT).stdout.strip())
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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 256, 1024, 8192])
    ap.add_argument("--modes", nargs="+", default=["none", "imm"], choices=dg.OBS_MODES)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", metavar="REF", help="time the step of commit REF against the working tree's")
    ap.add_argument("--pairs", type=int, default=5, help="--baseline: A/B pairs of processes")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", help=argparse.SUPPRESS)
    ap.add_argument("--parts", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dump", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    facts = machine()
    print(describe(facts), flush=True)
    if args.baseline:
        if argv is None and "--envs" not in sys.argv:
            args.envs = [1024, 8192]
        if argv is None and "--steps" not in sys.argv:
            args.steps = 50
        if argv is None and "--repeats" not in sys.argv:
            args.repeats = 3
        return baseline(args, facts)
    rows, reference = [], {}
    for n in args.envs:
        reference[n] = point_mass(n, args.steps, args.repeats)
        print(f"point mass {n:6d} envs: {reference[n]['steps_per_s'] / 1e6:8.3f} M steps/s (median, the reference)",
              flush=True)
        for mode in args.modes:
            row = measure(n, mode, args.steps, args.repeats)
            row["point_mass_steps_per_s"] = reference[n]["steps_per_s"]
            row["ratio_to_point_mass"] = round(row["steps_per_s"] / reference[n]["steps_per_s"], 5)
            rows.append(row)
            print(f"{mode:6s} {n:6d} envs: {row['steps_per_s'] / 1e6:8.3f} M steps/s (median), "
                  f"{row['ratio_to_point_mass']:.4f} x the point mass, "
                  f"best {row['best_steps_per_s'] / 1e6:.3f} M, first call {row['first_call_s']:.1f} s", flush=True)
    n_max = max(args.envs)
    imm_row = next((r for r in rows if r["num_envs"] == n_max and r["obs_mode"] == "imm"), None)
    parts = breakdown(n_max, args.steps, args.repeats, imm_row, reference[n_max])
    print(f"breakdown at {parts['num_envs']} envs, ms per step: whole env step {parts['env_step_ms']}, "
          f"gate motion {parts['gate_motion_ms']}, IMM {parts['imm_step_ms']}, rest {parts['rest_ms']}; "
          f"point mass {parts['point_mass_step_ms']}", flush=True)
    cost = flops(n_max)
    env_rate = cost["env_step"]["flops_per_env_step"] * n_max / (parts["env_step_ms"] * 1e-3)
    cost["env_step_gflops_per_s"] = round(env_rate / 1e9, 2)
    print(f"XLA's cost analysis at {n_max} envs, per env step: env {cost['env_step']['flops_per_env_step']:.0f} flops "
          f"(IMM {cost['imm_step']['flops_per_env_step']:.0f}), point mass "
          f"{cost['point_mass_step']['flops_per_env_step']:.0f}; the env step runs at {env_rate / 1e9:.1f} GFLOP/s",
          flush=True)
    path = save_json("bench_env", {"benchmark": "bench_env", "command": "python -m benchmarks.bench_env " + " ".join(argv or sys.argv[1:]),
                                   "machine": facts, "results": rows, "reference": list(reference.values()),
                                   "breakdown": parts, "cost_analysis": cost})
    print(f"saved {path}")


if __name__ == "__main__":
    main()
