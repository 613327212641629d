"""Soak: >= 1e8 env steps over extreme parameters in float32, counting
non-finite values and broken invariants (goal: 0 of each).

    python -m tools.soak [--steps 100000000] [--envs 8192] [--chunk 250]

Every chunk draws fresh per-env EnvParams (vmapped, one compile) from the
extreme ranges - speed multipliers 0.1-10, measurement noise 0-0.5 m,
dropout 0-0.9 - and runs ``chunk`` steps with random, bang-bang, into-the-wall,
scripted and hugely out-of-range actions (a different mix per env), resetting
each episode the step after it ends. Counted per step and env: non-finite
observations, rewards, IMM means / covariances / mode probabilities;
covariance diagonals < 0; the drone outside the box in a live episode;
success without every gate. Saves tools/results/soak.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

import dronegates_jax as dg
from benchmarks._common import machine, results_writer
from dronegates_jax.env.geometry import is_inside_boundaries
from dronegates_jax.evaluation.scripted import steer_to_prediction

COUNTERS = ("nonfinite_obs", "nonfinite_reward", "nonfinite_filter", "negative_variance",
            "outside_box_live", "success_without_all_gates")


def draw_params(key, n):
    k = jax.random.split(key, 4)
    base = dg.EnvParams()
    u = lambda kk, lo, hi: jax.random.uniform(kk, (n,), minval=lo, maxval=hi)  # noqa: E731
    drone, gate = u(k[0], 0.1, 10.0), u(k[1], 0.1, 10.0)
    noise = jnp.where(jax.random.bernoulli(k[2], 0.2, (n,)), 0.0, u(k[2], 0.0, 0.5))
    drop = u(k[3], 0.0, 0.9)
    return jax.vmap(lambda a, b, c, d: base.replace(drone_speed_mult=a, gate_speed_mult=b, meas_noise_std=c,
                                                    meas_dropout=d))(drone, gate, noise, drop)


def make_chunk(n, steps):
    vreset = jax.vmap(dg.reset)
    vstep = jax.vmap(dg.step)

    def actions(kind, obs, key, t, params):
        rnd = jax.random.uniform(key, (n, 3), minval=-1.0, maxval=1.0)
        flip = jnp.where((t % 2) == 0, 1.0, -1.0) * jnp.ones((n, 3))
        wall = jnp.broadcast_to(jnp.array([0.3, -1.0, 1.0]), (n, 3))
        steer = jax.vmap(steer_to_prediction)(obs, params)
        huge = 1e6 * jax.random.normal(key, (n, 3))
        options = jnp.stack([rnd, flip, wall, steer, huge])  # (5, n, 3)
        return jnp.take_along_axis(options, kind[None, :, None].repeat(3, axis=2), axis=0)[0]

    @jax.jit
    def chunk(key):
        kp, kr, kk, ks = jax.random.split(key, 4)
        params = draw_params(kp, n)
        kind = jax.random.randint(kk, (n,), 0, 5)
        obs, state = vreset(jax.random.split(kr, n), params)

        def body(carry, inp):
            obs, state, counts = carry
            t, k = inp
            ka, kb, kc = jax.random.split(k, 3)
            a = actions(kind, obs, ka, t, params)
            obs2, new, reward, done, info = vstep(jax.random.split(kb, n), state, a, params)
            live = ~state.done
            filt = new.filt
            bad_filter = ~(jnp.all(jnp.isfinite(filt.means), axis=(1, 2)) & jnp.all(jnp.isfinite(filt.covs), axis=(1, 2, 3))
                           & jnp.all(jnp.isfinite(filt.mode_probs), axis=1))
            diag = jnp.diagonal(filt.covs, axis1=-2, axis2=-1)
            inc = {
                "nonfinite_obs": jnp.sum(~jnp.all(jnp.isfinite(obs2), axis=1)),
                "nonfinite_reward": jnp.sum(~jnp.isfinite(reward)),
                "nonfinite_filter": jnp.sum(bad_filter),
                "negative_variance": jnp.sum(jnp.any(diag < 0, axis=(1, 2))),
                "outside_box_live": jnp.sum(live & ~new.done & ~is_inside_boundaries(new.pos, params.box_size)),
                "success_without_all_gates": jnp.sum(info["success"] & (new.gates_passed < params.num_gates)),
            }
            counts = {name: counts[name] + inc[name].astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32)
                      for name in COUNTERS}
            # reset finished episodes (a fresh course), as the training wrapper does
            fo, fs = vreset(jax.random.split(kc, n), params)
            state = jax.tree.map(lambda f, s: jnp.where(jnp.reshape(new.done, (n,) + (1,) * (s.ndim - 1)), f, s),
                                 fs, new)
            obs = jnp.where(new.done[:, None], fo, obs2)
            return (obs, state, counts), jnp.sum(done)

        zero = {name: jnp.zeros((), jnp.int32) for name in COUNTERS}
        (obs, state, counts), ends = jax.lax.scan(body, (obs, state, zero), (jnp.arange(steps), jax.random.split(ks, steps)))
        return counts, jnp.sum(ends)

    return chunk


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=float, default=1e8)
    ap.add_argument("--envs", type=int, default=8192)
    ap.add_argument("--chunk", type=int, default=250)
    args = ap.parse_args(argv)
    chunk = make_chunk(args.envs, args.chunk)
    per_chunk = args.envs * args.chunk
    n_chunks = int(-(-args.steps // per_chunk))
    totals = {name: 0 for name in COUNTERS}
    episodes = 0
    t0 = time.perf_counter()
    for i in range(n_chunks):
        counts, ends = chunk(jax.random.PRNGKey(i))
        for name in COUNTERS:
            totals[name] += int(counts[name])
        episodes += int(ends)
        if i == 0:
            first = time.perf_counter() - t0
        done = (i + 1) * per_chunk
        el = time.perf_counter() - t0
        print(f"\rsoak {done / 1e6:7.1f} M steps, {episodes:,} episodes, bad {sum(totals.values())}, "
              f"{el:6.1f} s, ETA {el / (i + 1) * (n_chunks - i - 1):5.0f} s", end="", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    print(file=sys.stderr)
    steps = n_chunks * per_chunk
    result = {"benchmark": "soak", "command": "python -m tools.soak " + " ".join(argv or sys.argv[1:]),
              "machine": machine(), "env_steps": steps, "episodes_ended": episodes, "envs": args.envs,
              "dtype": "float32", "counts": totals, "nonfinite_total": totals["nonfinite_obs"]
              + totals["nonfinite_reward"] + totals["nonfinite_filter"], "wall_s": round(wall, 1),
              "first_chunk_s_incl_compile": round(first, 1), "steps_per_s": round(steps / wall),
              "ranges": {"drone_speed_mult": [0.1, 10], "gate_speed_mult": [0.1, 10], "meas_noise_std": [0, 0.5],
                         "meas_dropout": [0, 0.9]}}
    path = results_writer(__file__)("soak", result)
    print(f"{steps:,} env steps ({episodes:,} episodes) in {wall:.0f} s: {totals}")
    print(f"saved {path}")


if __name__ == "__main__":
    main()
