#!/usr/bin/env python
"""Train a PPO policy on the moving-gate course with Brax.

    python train.py --num-envs 1024            # 300k steps, IMM observation, preset fast
    python train.py --preset paper --obs-mode none --out runs/paper-none

Writes runs/<name>/ (config.json, policy.msgpack, snapshots/, metrics.csv,
summary.json, training_curve.png) and prints progress and a summary.
Ctrl-C stops cleanly; the last epoch's checkpoint stays loadable.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from dronegates_jax.cli import fail, prepare_jax_env, progress_printer

PRESETS = ("fast", "paper")
OBS_MODES = ("imm", "cv", "none", "oracle")


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=1024, help="parallel environments (default 1024)")
    ap.add_argument("--timesteps", type=int, default=300_000, help="environment steps (default 300000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obs-mode", default="imm", help="imm (default), cv, none or oracle")
    ap.add_argument("--preset", default="fast", help="fast (default) or paper (Table 2 mapped onto Brax)")
    ap.add_argument("--out", default=None, help="run folder (default runs/<timestamp>)")
    ap.add_argument("--devices", type=int, default=1, help="local devices to train on (default 1)")
    ap.add_argument("--episodes", type=int, default=1024, help="fresh episodes for the final evaluation")
    ap.add_argument("--epochs", type=int, default=10, help="checkpoints / progress updates (default 10)")
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder, or 'off' "
                    "(default $DRONEGATES_JAX_CACHE or ~/.cache/dronegates_jax/xla)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.preset not in PRESETS:
        fail(f"--preset {args.preset!r} is unknown; use one of {', '.join(PRESETS)}")
    if args.obs_mode not in OBS_MODES:
        fail(f"--obs-mode {args.obs_mode!r} is unknown; use one of {', '.join(OBS_MODES)}")
    for name in ("num_envs", "timesteps", "devices", "episodes", "epochs"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    out = Path(args.out) if args.out else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    if out.exists() and any(out.iterdir()):
        fail(f"--out {out} already holds files; choose a new folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        fail(f"--out {out} is not writable ({err.strerror}); choose another folder")
    prepare_jax_env(devices=args.devices)

    from dronegates_jax.training import ConfigError, TrainConfig, train

    config = TrainConfig(num_envs=args.num_envs, timesteps=args.timesteps, seed=args.seed,
                         obs_mode=args.obs_mode, preset=args.preset, devices=args.devices,
                         num_epochs=args.epochs, eval_episodes=args.episodes)
    try:
        config.resolved()
    except ConfigError as err:
        fail(str(err))
    print(f"training {args.timesteps:,} steps, {args.num_envs} envs, preset {args.preset}, "
          f"obs {args.obs_mode}, seed {args.seed} -> {out}", flush=True)
    bar = progress_printer("train")
    try:
        summary = train(config, out, progress=bar, compile_cache=args.cache).summary
    except ConfigError as err:
        fail(str(err))
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: the last checkpoint in {out} is loadable (python eval.py --run {out})",
              file=sys.stderr)
        return 130
    bar.close()
    print(f"success {100 * summary['success_rate']:.1f} % over {summary['episodes']} fresh episodes, "
          f"reward/action {summary['reward_per_action']:.2f}, mean length {summary['mean_episode_length']:.1f} "
          f"steps | {summary['env_steps']:,} steps in {summary['train_seconds']:.1f} s "
          f"(compile {summary['compile_seconds']:.1f} s), total {summary['wall_seconds']:.1f} s")
    print(f"wrote {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
