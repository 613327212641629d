"""Train a PPO policy on the moving-gate course with Brax.

    python train.py --num-envs 1024            # 800k steps, IMM observation, preset fast
    python train.py --preset paper --obs-mode none --out runs/paper-none
    python train.py --scenario intercept --set meas_dropout=0.5 --set learning_rate=6e-4

Writes runs/<name>/ (config.json, policy.msgpack, snapshots/, metrics.csv,
summary.json, training_curve.png) and prints progress and a summary.
Ctrl-C stops cleanly; the last epoch's checkpoint stays loadable.

Several processes (JAX's distributed runtime; one terminal, host or task each):
    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0
    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1
split the envs over every process's devices; process 0 writes the run folder.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dronegates_jax.runtime import distributed
from dronegates_jax.cli.common import (add_course_flags, fail, prepare_jax_env, progress_printer, skip_final_collection,
                                unwritable)
from dronegates_jax.config.presets import DEFAULT_TIMESTEPS, PRESETS
from dronegates_jax.constants import OBS_MODES


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 add_help=False)
    ap.add_argument("--num-envs", type=int, default=1024, help="parallel environments (default 1024)")
    ap.add_argument("--timesteps", type=int, default=None, help=f"environment steps (default {DEFAULT_TIMESTEPS})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obs-mode", default="imm", help="imm (default), cv, none or oracle")
    ap.add_argument("--preset", default="fast",
                    help="fast (default: the network alone), residual (the network around hand-written steering "
                         "at the prediction: opt-in) or paper (Table 2 mapped onto Brax)")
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
    distributed.add_flags(ap)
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
    launch = distributed.check_flags(args)
    if args.resume:
        if args.out and Path(args.out) != Path(args.resume):
            fail("--resume continues the run in its own folder; drop --out")
        given = [flag for flag, value in (("--set", args.set), ("--scenario", args.scenario),
                                          *((f"--{n.replace('_', '-')}", getattr(args, n)) for n in SPEED_FLAGS))
                 if value]
        if given:
            fail(f"--resume keeps the run's own course and settings; drop {', '.join(given)}")
    if launch is None:  # one process: the folder is checked before JAX starts
        out = run_folder(args)
    devices = args.devices
    if args.resume and (Path(args.resume) / "config.json").is_file():
        # the run's own device count (a resume keeps every setting of the run)
        from dronegates_jax.runtime.files import read_json

        try:
            devices = int(read_json(Path(args.resume) / "config.json")["train"]["devices"])
        except (ValueError, KeyError, TypeError):
            pass  # resume_point reports an unusable config below
    prepare_jax_env(devices=devices)
    changes = None if args.resume else overrides(args)  # before the trainer's imports: a bad --set fails fast
    procs = distributed.start(launch)
    if procs.several:
        distributed.agree_on_settings({k: v for k, v in vars(args).items() if k not in LOCAL_FLAGS})

        def writers_folder():  # process 0 alone writes the run folder
            out, problem = run_folder(args, check=False)
            return str(out), problem

        out = Path(distributed.decided(writers_folder))

    import dataclasses

    from dronegates_jax.training.run import ConfigError, RunError, TrainConfig
    from dronegates_jax.training.resume import shared_resume_point

    resume = None
    if args.resume:
        config, resume = shared_resume_point(out)
        if config.processes != procs.count:
            distributed.agree(f"--resume {out}: the run trained as {config.processes} process(es) and resumes only "
                              f"as {config.processes} (--num-processes {config.processes}), not {procs.count}")
        remaining = max(int(resume.config.get("planned_env_steps", 0)) - resume.env_steps, 0)
        more = args.timesteps or remaining
        if more < 1:
            distributed.agree(f"--resume {out}: the run already finished its {resume.env_steps:,} steps; "
                              "pass --timesteps N to train N more")
        # the seed stays: the trainer state carries the key the run would have used next
        config = dataclasses.replace(config, timesteps=more, tensorboard=args.tensorboard or config.tensorboard)
        if procs.writer:
            print(f"resuming {out} at {resume.env_steps:,} steps for {more:,} more", flush=True)
    else:
        config = TrainConfig(num_envs=args.num_envs, timesteps=args.timesteps or DEFAULT_TIMESTEPS, seed=args.seed,
                             obs_mode=args.obs_mode, preset=args.preset, devices=args.devices,
                             num_epochs=args.epochs, eval_episodes=args.episodes, tensorboard=args.tensorboard,
                             scenario=args.scenario or "paper", overrides=changes, processes=procs.count)
    try:
        config.resolved()
    except ConfigError as err:
        distributed.agree(str(err))
    from dronegates_jax.config.overrides import format_setting

    from dronegates_jax.training.run import train

    changed = {**config.overrides.get("env", {}), **{k: v for k, v in config.overrides.items() if k != "env"}}
    if procs.writer:
        print(f"training {config.timesteps:,} steps, {config.num_envs} envs, preset {config.preset}, "
              f"scenario {config.scenario}, obs {config.obs_mode}, seed {config.seed}"
              + "".join(f", {k}={format_setting(v)}" for k, v in changed.items())
              + (f", {procs.count} processes" if procs.several else "") + f" -> {out}", flush=True)
    else:
        print(f"process {procs.index} of {procs.count}: stepping {config.num_envs // procs.count} of the "
              f"{config.num_envs} envs; process 0 writes {out}", flush=True)
    bar = progress_printer("train") if procs.writer else None
    try:
        summary = train(config, out, progress=bar, compile_cache=args.cache, resume=resume).summary
    except (ConfigError, RunError) as err:
        distributed.fail_alone(str(err))
    except KeyboardInterrupt:
        if not procs.writer:
            print(f"\ninterrupted: process {procs.index} stopped; process 0 keeps the last checkpoint in {out}",
                  file=sys.stderr)
            return 130
        bar.close()
        if (Path(out) / "policy.msgpack").exists():
            print(f"\ninterrupted: the last checkpoint in {out} is loadable (python eval.py --run {out})",
                  file=sys.stderr)
        else:
            print(f"\ninterrupted before the first checkpoint: {out} holds no policy yet", file=sys.stderr)
        return 130
    if not procs.writer:
        print(f"process {procs.index} of {procs.count}: done, {summary['env_steps']:,} steps in "
              f"{summary['train_seconds']:.1f} s; process 0 evaluates and writes {out}/")
        return 0
    bar.close()
    print(f"success {100 * summary['success_rate']:.1f} % over {summary['episodes']} fresh episodes, "
          f"reward/action {summary['reward_per_action']:.2f}, mean length {summary['mean_episode_length']:.1f} "
          f"steps | {summary['env_steps']:,} steps in {summary['train_seconds']:.1f} s "
          f"(compile {summary['compile_seconds']:.1f} s), total {summary['wall_seconds']:.1f} s")
    print(f"wrote {out}/")
    return 0


SPEED_FLAGS = ("drone_speed_mult", "gate_speed_mult")  # shorthand for --set of the same name
LOCAL_FLAGS = ("process_id", "connect_timeout", "cache", "out")  # may differ between processes


def run_folder(args, check: bool = True):
    """The run folder (--resume's, --out or runs/<timestamp>); with ``check``
    it fails (one line) when it cannot be used, else returns (folder, what is
    wrong with it or None)."""
    if args.resume:
        out = Path(args.resume)
        problem = None if (out / "config.json").is_file() else f"--resume {out}: not a run folder (no config.json)"
    else:
        out = Path(args.out) if args.out else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
        problem = (f"--out {out} already holds files; choose a new folder, or --resume it"
                   if out.exists() and any(out.iterdir()) else None)
    problem = problem or unwritable(out)
    if not check:
        return out, problem
    if problem:
        fail(problem)
    return out


def course_help() -> str:
    from dronegates_jax.config.overrides import help_text  # only for --help: it imports JAX

    return help_text(trains=True)


def overrides(args) -> dict:
    """TrainConfig.overrides from --set and the speed flags (fails with one line on a bad --set)."""
    from dronegates_jax.config.overrides import SettingError, parse_sets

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


def run() -> int:
    """The ``train.py`` / ``dronegates-train`` command: ``main`` under the
    multi-process exit handling; returns the exit status."""
    code = distributed.run_main(main)
    skip_final_collection()
    return code


if __name__ == "__main__":
    sys.exit(run())
