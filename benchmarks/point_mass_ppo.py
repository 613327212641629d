"""The reference the speed goals are ratios to: Brax PPO on a bare point mass.

    python -m benchmarks.point_mass_ppo [--timesteps 300000] [--num-envs 1024]

A 3-D point mass in a 10 x 5 x 3 m box starting near x = 0.5 m, a velocity
action clipped to [-1, 1] x 0.15 m/s a 1 s step, reward = the x progress
(m) - 1 on leaving the box, done on leaving it or past x = 3.5 m (success, the first gate's plane),
100 steps at most (a Brax EpisodeWrapper). Trained with Brax's own
``ppo.train`` (Brax's wrappers, 1,024 envs, the sizes of the notes' timing),
timed as a whole process by the benchmark that runs it: a shared machine's
speed drifts, so a goal is a ratio to this, measured beside it. Prints the
success of the final policy (a reference that learns).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from dronegates_jax._brax import Env, State, quiet_stdout

with quiet_stdout():  # Brax's first import prints to stdout
    from brax.training.agents.ppo import train as ppo

BOX, V_MAX, END_X = jnp.array([10.0, 5.0, 3.0]), jnp.array([0.15, 0.1, 0.1]), 3.5


class PointMass(Env):
    """obs: position mapped to [-1, 1]^3; action: velocity / V_MAX."""

    def reset(self, rng: jax.Array) -> State:
        pos = jnp.array([0.5, 2.5, 1.5]) + jax.random.uniform(rng, (3,), minval=-0.4, maxval=0.4)
        zero = jnp.zeros(())
        return State(pipeline_state=pos, obs=2 * pos / BOX - 1, reward=zero, done=zero,
                     metrics={"success": zero})

    def step(self, state: State, action: jax.Array) -> State:
        pos = state.pipeline_state + jnp.clip(action, -1.0, 1.0) * V_MAX
        out = jnp.any((pos < 0) | (pos > BOX))
        success = (pos[0] >= END_X) & ~out
        reward = pos[0] - state.pipeline_state[0] - out.astype(jnp.float32)
        done = (out | success).astype(jnp.float32)
        metrics = dict(state.metrics, success=success.astype(jnp.float32))  # Brax's wrappers add keys
        return state.replace(pipeline_state=pos, obs=2 * pos / BOX - 1, reward=reward, done=done, metrics=metrics)

    @property
    def observation_size(self) -> int:
        return 3

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "jax"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    _, _, metrics = ppo.train(PointMass(), num_timesteps=args.timesteps, episode_length=100,
                              num_envs=args.num_envs, unroll_length=20, batch_size=256, num_minibatches=8,
                              num_updates_per_batch=4, num_evals=2, seed=args.seed, normalize_observations=True)
    print(f"point mass: {args.timesteps:,} steps in {time.perf_counter() - t0:.1f} s inside ppo.train; "
          f"success {100 * float(metrics['eval/episode_success']):.1f} %", flush=True)


if __name__ == "__main__":
    main()
