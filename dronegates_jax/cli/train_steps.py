"""train.py's work once its processes are joined and JAX may load: the
``TrainConfig`` built from the flags (or the resumed run's own, for --resume),
the training run, and the lines that announce and report it.

``train_run(args, procs, out, changes)`` returns the exit status: 0 when the
run finished, 130 on a Ctrl-C (process 0 keeps its last checkpoint). A setting
every process meets alike fails with one line and exit 2 on every process
(``distributed.agree``); a run that fails on one process alone fails there
(``distributed.fail_alone``). This module imports JAX and the trainer:
train.py imports it only after ``prepare_jax_env`` has set XLA_FLAGS.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from dronegates_jax.cli.common import progress_printer
from dronegates_jax.config.overrides import format_setting
from dronegates_jax.runtime import distributed
from dronegates_jax.training.resume import shared_resume_point
from dronegates_jax.training.run import ConfigError, RunError, TrainConfig, train


def train_run(args, procs: distributed.Processes, out: Path, changes: dict | None) -> int:
    """train.py after its flags are checked and its processes joined;
    ``changes``: TrainConfig.overrides (None with --resume). Returns the exit status."""
    config, resume = build_config(args, procs, out, changes)
    try:
        config.resolved()
    except ConfigError as err:
        distributed.agree(str(err))
    announce(config, procs, out)
    return train_and_report(args, config, procs, out, resume)


def build_config(args, procs: distributed.Processes, out: Path, changes: dict | None):
    """(the run's TrainConfig, the resume point or None): from the flags, or
    for --resume the run's own settings for --timesteps more steps (the rest
    of its plan by default); fails on every process (one line) when the run
    cannot resume as asked."""
    if not args.resume:
        config = TrainConfig(num_envs=args.num_envs, timesteps=args.timesteps, seed=args.seed,
                             obs_mode=args.obs_mode, preset=args.preset, devices=args.devices,
                             num_epochs=args.epochs, eval_episodes=args.episodes, tensorboard=args.tensorboard,
                             scenario=args.scenario or "paper", overrides=changes, processes=procs.count)
        return config, None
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
    return config, resume


def announce(config: TrainConfig, procs: distributed.Processes, out: Path) -> None:
    """The line that says what this process trains, and where the run folder is."""
    changed = {**config.overrides.get("env", {}), **{k: v for k, v in config.overrides.items() if k != "env"}}
    if procs.writer:
        print(f"training {config.timesteps:,} steps, {config.num_envs} envs, preset {config.preset}, "
              f"scenario {config.scenario}, obs {config.obs_mode}, seed {config.seed}"
              + "".join(f", {k}={format_setting(v)}" for k, v in changed.items())
              + (f", {procs.count} processes" if procs.several else "") + f" -> {out}", flush=True)
    else:
        print(f"process {procs.index} of {procs.count}: stepping {config.num_envs // procs.count} of the "
              f"{config.num_envs} envs; process 0 writes {out}", flush=True)


def train_and_report(args, config: TrainConfig, procs: distributed.Processes, out: Path, resume) -> int:
    """Trains (a progress bar on process 0) and prints the summary; a Ctrl-C
    says what the run folder holds and returns 130."""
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
