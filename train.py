#!/usr/bin/env python
"""Train a PPO policy on the moving-gate course with Brax.

    python train.py --num-envs 1024            # 300k steps, IMM observation, preset fast
    python train.py --preset paper --obs-mode none --out runs/paper-none
    python train.py --scenario intercept --set meas_dropout=0.5 --set learning_rate=6e-4

Writes runs/<name>/ (config.json, policy.msgpack, snapshots/, metrics.csv,
summary.json, training_curve.png) and prints progress and a summary.
Ctrl-C stops cleanly; the last epoch's checkpoint stays loadable.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dronegates_jax.cli import (add_course_flags, fail, prepare_jax_env, progress_printer, skip_final_collection,
                                writable_dir)
from dronegates_jax.presets import PRESETS

OBS_MODES = ("imm", "cv", "none", "oracle")


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 add_help=False)
    ap.add_argument("--num-envs", type=int, default=1024, help="parallel environments (default 1024)")
    ap.add_argument("--timesteps", type=int, default=None, help="environment steps (default 300000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obs-mode", default="imm", help="imm (default), cv, none or oracle")
    ap.add_argument("--preset", default="fast", help="fast (default) or paper (Table 2 mapped onto Brax)")
    ap.add_argument("--out", default=None, help="run folder (default runs/<timestamp>)")
    ap.add_argument("--devices", type=int, default=1, help="local devices to train on (default 1)")
    ap.add_argument("--drone-speed-mult", type=float, default=None,
                    help="train at this drone speed (x v_max); short for --set drone_speed_mult=X")
    ap.add_argument("--gate-speed-mult", type=float, default=None,
                    help="train at this gate speed (x 0.03 m/s); short for --set gate_speed_mult=X")
    add_course_flags(ap, trains=True, help_text=course_help)
    ap.add_argument("--episodes", type=int, default=1024, help="fresh episodes for the final evaluation")
    ap.add_argument("--epochs", type=int, default=10, help="checkpoints / progress updates (default 10)")
    ap.add_argument("--resume", default=None, metavar="DIR",
                    help="continue the run in DIR (its own settings) for --timesteps more steps, "
                         "or the rest of its plan if --timesteps is not given")
    ap.add_argument("--tensorboard", action="store_true", help="also write TensorBoard scalars to <run>/tensorboard/")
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
        value = getattr(args, name)
        if value is not None and value < 1:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {value}")
    for name in SPEED_FLAGS:
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.resume:
        out = Path(args.resume)
        if args.out and Path(args.out) != out:
            fail("--resume continues the run in its own folder; drop --out")
        given = [flag for flag, value in (("--set", args.set), ("--scenario", args.scenario),
                                          *((f"--{n.replace('_', '-')}", getattr(args, n)) for n in SPEED_FLAGS))
                 if value]
        if given:
            fail(f"--resume keeps the run's own course and settings; drop {', '.join(given)}")
        if not (out / "config.json").is_file():
            fail(f"--resume {out}: not a run folder (no config.json)")
    else:
        out = Path(args.out) if args.out else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
        if out.exists() and any(out.iterdir()):
            fail(f"--out {out} already holds files; choose a new folder, or --resume it")
    writable_dir(out)
    devices = args.devices
    if args.resume:  # the run's own device count (a resume keeps every setting of the run)
        from dronegates_jax.io import read_json

        try:
            devices = int(read_json(out / "config.json")["train"]["devices"])
        except (ValueError, KeyError, TypeError):
            pass  # resume_point reports an unusable config below
    prepare_jax_env(devices=devices)
    changes = None if args.resume else overrides(args)  # before the trainer's imports: a bad --set fails fast

    import dataclasses

    from dronegates_jax.training import ConfigError, RunError, TrainConfig, resume_point, train

    resume = None
    if args.resume:
        try:
            config, resume = resume_point(out)
        except RunError as err:
            fail(str(err))
        remaining = max(int(resume.config.get("planned_env_steps", 0)) - resume.env_steps, 0)
        more = args.timesteps or remaining
        if more < 1:
            fail(f"--resume {out}: the run already finished its {resume.env_steps:,} steps; "
                 "pass --timesteps N to train N more")
        # the seed stays: the trainer state carries the key the run would have used next
        config = dataclasses.replace(config, timesteps=more, tensorboard=args.tensorboard or config.tensorboard)
        print(f"resuming {out} at {resume.env_steps:,} steps for {more:,} more", flush=True)
    else:
        config = TrainConfig(num_envs=args.num_envs, timesteps=args.timesteps or 300_000, seed=args.seed,
                             obs_mode=args.obs_mode, preset=args.preset, devices=args.devices,
                             num_epochs=args.epochs, eval_episodes=args.episodes, tensorboard=args.tensorboard,
                             scenario=args.scenario or "paper", overrides=changes)
    try:
        config.resolved()
    except ConfigError as err:
        fail(str(err))
    from dronegates_jax.overrides import format_setting

    changed = {**config.overrides.get("env", {}), **{k: v for k, v in config.overrides.items() if k != "env"}}
    print(f"training {config.timesteps:,} steps, {config.num_envs} envs, preset {config.preset}, "
          f"scenario {config.scenario}, obs {config.obs_mode}, seed {config.seed}"
          + "".join(f", {k}={format_setting(v)}" for k, v in changed.items()) + f" -> {out}", flush=True)
    bar = progress_printer("train")
    try:
        summary = train(config, out, progress=bar, compile_cache=args.cache, resume=resume).summary
    except (ConfigError, RunError) as err:
        fail(str(err))
    except KeyboardInterrupt:
        bar.close()
        if (Path(out) / "policy.msgpack").exists():
            print(f"\ninterrupted: the last checkpoint in {out} is loadable (python eval.py --run {out})",
                  file=sys.stderr)
        else:
            print(f"\ninterrupted before the first checkpoint: {out} holds no policy yet", file=sys.stderr)
        return 130
    bar.close()
    print(f"success {100 * summary['success_rate']:.1f} % over {summary['episodes']} fresh episodes, "
          f"reward/action {summary['reward_per_action']:.2f}, mean length {summary['mean_episode_length']:.1f} "
          f"steps | {summary['env_steps']:,} steps in {summary['train_seconds']:.1f} s "
          f"(compile {summary['compile_seconds']:.1f} s), total {summary['wall_seconds']:.1f} s")
    print(f"wrote {out}/")
    return 0


SPEED_FLAGS = ("drone_speed_mult", "gate_speed_mult")  # shorthand for --set of the same name


def course_help() -> str:
    from dronegates_jax.overrides import help_text  # only for --help: it imports JAX

    return help_text(trains=True)


def overrides(args) -> dict:
    """TrainConfig.overrides from --set and the speed flags (fails with one line on a bad --set)."""
    from dronegates_jax.overrides import SettingError, parse_sets

    try:
        sets = parse_sets(args.set, preset=args.preset)
    except SettingError as err:
        fail(str(err))
    env = dict(sets.env)
    for name in SPEED_FLAGS:
        if getattr(args, name) is not None:
            if name in env:
                fail(f"--{name.replace('_', '-')} and --set {name} both set {name}; give it once")
            env[name] = getattr(args, name)
    return {**sets.preset, **({"env": env} if env else {})}


if __name__ == "__main__":
    code = main()
    skip_final_collection()
    sys.exit(code)
