"""Side by side on one machine and one course: Stable-Baselines3 PPO with
Table 2's settings on DroneGates-v0 (the paper's stack, minus its NumPy
env), and this project's `train.py`, each for 300k steps.

    pip install -e ".[bench]"        # torch 2.13.0 (CPU) + stable-baselines3
    python -m benchmarks.bench_vs_sb3 [--timesteps 300000] [--seed 0]

Both learn the same env (the fast preset's EnvParams: eq. 6 plus the timeout
penalty and lateral shaping, IMM observation). Both are evaluated on the same
1,024 fresh episodes through the core env: SB3's deterministic actor (its
64x64 tanh MLP, the mean action clipped to the box) is copied into a JAX
function for that. Wall time is the whole process for ours (`python
train.py`, warm compilation cache (median of three), and cold), and learn() for SB3 with
torch.set_num_threads(1) (not slower than 2 here). Saves
benchmarks/results/bench_vs_sb3.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import dronegates_jax as dg
from benchmarks._common import machine, save_json, train_process
from dronegates_jax.cli.common import prepare_jax_env


def sb3_run(env_kwargs: dict, timesteps: int, seed: int) -> dict:
    """SB3's PPO with Table 2's settings on DroneGates-v0 for ``timesteps``: learn()'s
    wall seconds, the steps taken and the actor's weights ((W, b) per layer, NumPy)."""
    # optional dependencies (the bench extra): only this command needs them
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    import dronegates_jax.wrappers.gym_env  # noqa: F401

    torch.set_num_threads(1)
    env = gym.make("DroneGates-v0", **env_kwargs)
    model = PPO("MlpPolicy", env, learning_rate=3e-4, n_steps=2048, batch_size=64, n_epochs=10, gamma=0.99,
                gae_lambda=0.95, clip_range=0.2, normalize_advantage=True, ent_coef=0.0, vf_coef=0.5,
                max_grad_norm=0.5, use_sde=False, sde_sample_freq=-1, stats_window_size=100, seed=seed,
                device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    wall = time.perf_counter() - t0
    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    weights = [(l.weight.detach().numpy().T.copy(), l.bias.detach().numpy().copy()) for l in layers]
    head = model.policy.action_net
    weights.append((head.weight.detach().numpy().T.copy(), head.bias.detach().numpy().copy()))
    return {"wall_s": wall, "steps": int(model.num_timesteps), "weights": weights}


def jax_actor(weights):
    """SB3's deterministic actor as a JAX function: the tanh MLP, its mean action clipped to the box."""
    import jax.numpy as jnp  # JAX: called after prepare_jax_env

    ws = [(jnp.asarray(w), jnp.asarray(b)) for w, b in weights]

    def policy(obs):
        h = obs
        for w, b in ws[:-1]:
            h = jnp.tanh(h @ w + b)
        w, b = ws[-1]
        return jnp.clip(h @ w + b, -1.0, 1.0)

    return policy


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1024)
    args = ap.parse_args(argv)
    prepare_jax_env()
    # JAX only after prepare_jax_env (these import it)
    import jax

    from dronegates_jax.evaluation import rollout as evaluation
    from dronegates_jax.storage.run_folder import load_run
    from dronegates_jax.training.run import FAST

    work = Path(tempfile.mkdtemp(prefix="vs_sb3-"))
    env_kwargs = dict(FAST["env"])
    params = dg.EnvParams(**env_kwargs)
    key = jax.random.PRNGKey(10_000 + args.seed)

    # ours: the whole process, cold (empty cache) then warm
    # (warm three times, the median: one process's wall time varies by ~15 % on a shared machine)
    ours, warm_runs = {}, []
    for label in ("cold", "warm", "warm", "warm"):
        r = train_process(["--num-envs", "1024", "--timesteps", str(args.timesteps), "--seed", str(args.seed)],
                          work / f"ours-{label}{len(warm_runs)}", str(work / "cache"))
        ours[label] = {"process_wall_s": r["process_wall_s"], "summary": r["summary"]}
        if label == "warm":
            warm_runs.append(r["process_wall_s"])
        print(f"ours ({label}): {r['process_wall_s']:.1f} s, success {100 * r['summary']['success_rate']:.1f} %",
              flush=True)
    ours_eval = evaluation.evaluate(load_run(work / "ours-warm2").policy, params, key, args.episodes)

    sb3 = sb3_run(env_kwargs, args.timesteps, args.seed)
    sb3_eval = evaluation.evaluate(jax_actor(sb3["weights"]), params, key, args.episodes)
    print(f"sb3: {sb3['wall_s']:.1f} s for {sb3['steps']:,} steps, success {100 * sb3_eval['success_rate']:.1f} %",
          flush=True)

    warm = statistics.median(warm_runs)
    result = {
        "benchmark": "bench_vs_sb3", "command": "python -m benchmarks.bench_vs_sb3 " + " ".join(argv or sys.argv[1:]),
        "machine": machine(), "env_params": env_kwargs, "episodes": args.episodes, "seed": args.seed,
        "sb3": {"wall_s": round(sb3["wall_s"], 1), "env_steps": sb3["steps"],
                "steps_per_s": round(sb3["steps"] / sb3["wall_s"]), "success_rate": sb3_eval["success_rate"],
                "reward_per_action": sb3_eval["reward_per_action"], "settings": "Table 2 (SB3 PPO defaults), 1 env"},
        "ours": {"warm_process_s": warm, "warm_process_runs_s": warm_runs, "cold_process_s": ours["cold"]["process_wall_s"],
                 "env_steps": ours["warm"]["summary"]["env_steps"],
                 "steps_per_s_whole_process": round(ours["warm"]["summary"]["env_steps"] / warm),
                 "success_rate": ours_eval["success_rate"], "reward_per_action": ours_eval["reward_per_action"],
                 "settings": "train.py --num-envs 1024 (preset fast)"},
        "speedup_warm": round(sb3["wall_s"] / warm, 1),
        "speedup_cold": round(sb3["wall_s"] / ours["cold"]["process_wall_s"], 1),
        "goal": "ours >= 40x faster to 300k steps, and ahead on success",
    }
    path = save_json("bench_vs_sb3", result)
    print(f"speed-up {result['speedup_warm']}x warm ({result['speedup_cold']}x cold); success "
          f"{100 * ours_eval['success_rate']:.1f} % (ours) vs {100 * sb3_eval['success_rate']:.1f} % (SB3)")
    print(f"saved {path}")


if __name__ == "__main__":
    main()
