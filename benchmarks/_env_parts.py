"""bench_env's figures for the parts of one env step, beside the whole step's
throughput: the breakdown per part (gate motion, IMM filter, the rest), XLA's
flops per env step, the crossing prediction alone, and the library calls in
the compiled step's object code.

Each function takes ``internals``, the env's internal functions as
``bench_env.env_internals()`` finds them in the package on sys.path (the
working tree's, or the older commit's of a --baseline worker), so that this
module names no module path of the package.
"""

from __future__ import annotations

import statistics
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import dronegates_jax as dg

LIBCALLS = ("fmodf", "sinf", "cosf", "sincosf")


def _median_ms(fn, *args, repeats: int) -> float:
    """Median wall milliseconds of ``repeats`` calls of ``fn(*args)`` after a warm-up (compile) call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def breakdown(internals, n: int, steps: int, repeats: int, whole: dict, reference: dict) -> dict:
    """Where the time of one imm step goes: the same scan over gate motion alone
    (3 gates per env) and over the IMM filter alone (one step per env), in ms
    per step of n envs, beside the whole env step (``whole``: bench_env's
    imm row at n) and the point mass's (``reference``: its row at n)."""
    params = dg.EnvParams()
    cfg = internals.filter_config(params)
    g0 = jax.vmap(internals.gate_sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)
    f0 = jax.vmap(internals.imm_init, in_axes=(0, None))(jnp.tile(jnp.array([2.5, 1.5]), (n, 1)), cfg)

    @jax.jit
    def gate_run(g, params):
        step = jax.vmap(internals.gate_step, in_axes=(0, None))
        return jax.lax.scan(lambda g, _: (step(g, params), None), g, None, steps)[0]

    @jax.jit
    def imm_run(f, key):
        z = 0.01 * jax.random.normal(key, (steps, n, 2)) + jnp.array([2.5, 1.5])
        step = jax.vmap(internals.imm_step, in_axes=(0, 0, None))
        return jax.lax.scan(lambda f, zt: (step(f, zt, cfg), None), f, z)[0]

    def ms_per_step(fn, *args):
        return round(_median_ms(fn, *args, repeats=repeats) / steps, 4)

    out = {"num_envs": n, "env_step_ms": round(1e3 * whole["median_s"] / steps, 4),
           "gate_motion_ms": ms_per_step(gate_run, g0, params), "imm_step_ms": ms_per_step(imm_run, f0, jax.random.PRNGKey(1))}
    out["rest_ms"] = round(out["env_step_ms"] - out["gate_motion_ms"] - out["imm_step_ms"], 4)
    out["point_mass_step_ms"] = round(1e3 * reference["median_s"] / steps, 4)
    return out


def _states_at_reset(n: int, params):
    """(keys, states) of n envs at reset, the keys split from PRNGKey(0)."""
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, state = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(keys, params)
    return keys, state


def flops(internals, n: int) -> dict:
    """XLA's cost analysis of one step of n envs (flops and bytes its ops touch,
    per env step): the whole env step (imm observation), the IMM filter's step
    alone, and the point mass's update. With the measured times it gives the
    arithmetic rate each runs at, and what a ratio to the point mass asks for."""
    params = dg.EnvParams()
    cfg = internals.filter_config(params)
    keys, state = _states_at_reset(n, params)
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
        "imm_step": cost(lambda f, z: jax.vmap(internals.imm_step, in_axes=(0, 0, None))(f, z, cfg), filt, z),
        "point_mass_step": cost(lambda x, a: jnp.clip(x + params.dt * vmax * jnp.clip(a, -1.0, 1.0), 0.0,
                                                      params.box_size), state.pos, action),
    }


def crossing_ms(internals, n: int, repeats: int) -> float:
    """ms of the crossing prediction (the predicted centre and k, imm) alone,
    for n envs at reset."""
    params = dg.EnvParams()
    _, s = _states_at_reset(n, params)
    fn = jax.jit(lambda s, p: [x for i, x in enumerate(jax.vmap(internals.crossing_prediction, in_axes=(0, None))(
        s, internals.as_jax(p))) if i != 1])  # the true centre (info only) left out, as the timed step drops it
    return round(_median_ms(fn, s, params, repeats=repeats), 4)


def compile_step_probe(n: int) -> None:
    """Compiles the env step of n envs under the name env_step_probe, the name
    the --baseline worker's XLA_FLAGS dump (``--xla_dump_hlo_module_re``) selects."""
    params = dg.EnvParams()
    keys, state = _states_at_reset(n, params)

    def env_step_probe(k, s, a, p):
        return jax.vmap(dg.step, in_axes=(0, 0, 0, None))(k, s, a, p)[:4]

    jax.jit(env_step_probe).lower(keys, state, jnp.zeros((n, 3)), params).compile()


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
