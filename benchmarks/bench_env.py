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
batch: the figure that survives a shared machine's drift in speed. The
breakdown at the largest batch splits an imm step into gate motion, the IMM
filter and the rest (observation, prediction search, reward, termination),
and XLA's cost analysis counts the flops of one env step, of the IMM's and of
the point mass's, per env step (those per-part figures: benchmarks/_env_parts.py).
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
code XLA emits, from ``--xla_dump_to``). The parent's side is
benchmarks/_env_baseline.py. Saves benchmarks/results/bench_env_baseline.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp

import dronegates_jax as dg
from benchmarks import _env_parts
from benchmarks._common import describe, machine, save_json
from benchmarks._env_baseline import baseline

ROOT = Path(__file__).resolve().parents[1]


def env_internals() -> SimpleNamespace:
    """The env's internal functions that the per-part figures time, from the
    package on sys.path: the subpackage layout (``dronegates_jax.env.core``,
    ``.env.gates``, ``.filters.imm``) or the flat one of older commits, which
    a --baseline worker may time (``dronegates_jax.env`` the core module,
    ``dronegates_jax.gates``, ``dronegates_jax.imm``)."""
    try:  # imported here, not at the top: a --baseline commit of the flat layout has no such modules
        from dronegates_jax.env import core, gates
        from dronegates_jax.env.crossing import crossing_prediction
        from dronegates_jax.filters import imm
    except ImportError:  # the flat layout
        core, gates, imm = dg.env, dg.gates, dg.imm
        crossing_prediction = core._crossing_prediction
    return SimpleNamespace(filter_config=core.filter_config, crossing_prediction=crossing_prediction,
                           as_jax=core._as_jax, gate_sample=gates.sample, gate_step=gates.step,
                           imm_init=imm.init, imm_step=imm.step)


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


def imm_row(rows: list[dict], n: int, steps: int, repeats: int) -> dict:
    """The imm row at n envs among ``rows`` (measured already), else measured now."""
    return next((r for r in rows if r["num_envs"] == n and r["obs_mode"] == "imm"), None) or \
        measure(n, "imm", steps, repeats)


def worker(args) -> None:
    """One side of --baseline: the rows (and with --parts the breakdown, the
    flops and the library calls) of the package on sys.path, as JSON to --json."""
    rows = [measure(n, mode, args.steps, args.repeats) for n in args.envs for mode in args.modes]
    out = {"src": str(Path(dg.__file__).resolve().parents[1]), "rows": rows}
    if args.parts:
        internals, n = env_internals(), max(args.envs)
        parts = _env_parts.breakdown(internals, n, args.steps, args.repeats, imm_row(rows, n, args.steps, args.repeats),
                                     {"median_s": 0.0})
        parts.pop("point_mass_step_ms")
        # one call on states at reset, outside a scan (so not a part of env_step_ms's sum)
        parts["crossing_standalone_ms"] = _env_parts.crossing_ms(internals, n, args.repeats)
        out["breakdown"] = parts
        out["cost_analysis"] = _env_parts.flops(internals, n)
        _env_parts.compile_step_probe(n)
        out["libcalls"] = _env_parts.libcalls(Path(args.dump))
    Path(args.json).write_text(json.dumps(out))


def throughput(args) -> tuple[list[dict], dict[int, dict]]:
    """The rows at every env count and mode, each beside the point mass measured just before it."""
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
    return rows, reference


def parts_at(n: int, args, rows: list[dict], reference: dict) -> tuple[dict, dict]:
    """The breakdown and XLA's cost analysis at n envs (the largest batch), printed."""
    internals = env_internals()
    parts = _env_parts.breakdown(internals, n, args.steps, args.repeats, imm_row(rows, n, args.steps, args.repeats),
                                 reference)
    print(f"breakdown at {parts['num_envs']} envs, ms per step: whole env step {parts['env_step_ms']}, "
          f"gate motion {parts['gate_motion_ms']}, IMM {parts['imm_step_ms']}, rest {parts['rest_ms']}; "
          f"point mass {parts['point_mass_step_ms']}", flush=True)
    cost = _env_parts.flops(internals, n)
    env_rate = cost["env_step"]["flops_per_env_step"] * n / (parts["env_step_ms"] * 1e-3)
    cost["env_step_gflops_per_s"] = round(env_rate / 1e9, 2)
    print(f"XLA's cost analysis at {n} envs, per env step: env {cost['env_step']['flops_per_env_step']:.0f} flops "
          f"(IMM {cost['imm_step']['flops_per_env_step']:.0f}), point mass "
          f"{cost['point_mass_step']['flops_per_env_step']:.0f}; the env step runs at {env_rate / 1e9:.1f} GFLOP/s",
          flush=True)
    return parts, cost


def parse_args(argv=None):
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
    if args.baseline and argv is None:  # --baseline's own defaults for the flags not given
        if "--envs" not in sys.argv:
            args.envs = [1024, 8192]
        if "--steps" not in sys.argv:
            args.steps = 50
        if "--repeats" not in sys.argv:
            args.repeats = 3
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.worker:
        return worker(args)
    facts = machine()
    print(describe(facts), flush=True)
    if args.baseline:
        return baseline(args, facts)
    rows, reference = throughput(args)
    n_max = max(args.envs)
    parts, cost = parts_at(n_max, args, rows, reference[n_max])
    path = save_json("bench_env", {"benchmark": "bench_env", "command": "python -m benchmarks.bench_env " + " ".join(argv or sys.argv[1:]),
                                   "machine": facts, "results": rows, "reference": list(reference.values()),
                                   "breakdown": parts, "cost_analysis": cost})
    print(f"saved {path}")


if __name__ == "__main__":
    main()
