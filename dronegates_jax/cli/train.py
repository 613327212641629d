"""Train a PPO policy on the moving-gate course with Brax.

    python train.py --num-envs 1024            # 800k steps, IMM observation, preset fast
    python train.py --preset paper --obs-mode none --out runs/paper-none
    python train.py --scenario intercept --set meas_dropout=0.5 --set learning_rate=6e-4

Writes runs/<name>/ (config.json, policy.msgpack, trainer_state.msgpack,
snapshots/, metrics.csv, summary.json, training_curve.png) and prints progress and a summary.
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

from dronegates_jax.cli.common import add_course_flags, fail, prepare_jax_env, run_command, unwritable
from dronegates_jax.config.presets import DEFAULT_TIMESTEPS, PRESETS, SCENARIO_TIMESTEPS
from dronegates_jax.constants import OBS_MODES
from dronegates_jax.runtime import distributed
from dronegates_jax.runtime.files import read_json


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 add_help=False)
    ap.add_argument("--num-envs", type=int, default=1024, help="parallel environments (default 1024)")
    ap.add_argument("--timesteps", type=int, default=None, help=f"environment steps (default {DEFAULT_TIMESTEPS:,}; "
                    + ", ".join(f"{n:,} for --scenario {s}" for s, n in SCENARIO_TIMESTEPS.items()) + ")")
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


def check_args(args) -> None:
    """Fails (one line, exit 2) on a flag's value that cannot work (before the
    launch flags are checked). No JAX here: it runs before JAX starts."""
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


def check_resume(args) -> None:
    """Fails (one line, exit 2) on flags --resume cannot take (it keeps the run's own)."""
    if args.resume:
        if args.out and Path(args.out) != Path(args.resume):
            fail("--resume continues the run in its own folder; drop --out")
        given = [flag for flag, value in (("--set", args.set), ("--scenario", args.scenario),
                                          *((f"--{n.replace('_', '-')}", getattr(args, n)) for n in SPEED_FLAGS))
                 if value]
        if given:
            fail(f"--resume keeps the run's own course and settings; drop {', '.join(given)}")


def run_devices(args) -> int:
    """--devices, or with --resume the run's own device count (a resume keeps
    every setting of the run; an unusable config is reported later)."""
    devices = args.devices
    if args.resume and (Path(args.resume) / "config.json").is_file():
        try:
            devices = int(read_json(Path(args.resume) / "config.json")["train"]["devices"])
        except (ValueError, KeyError, TypeError):
            pass  # resume_point reports an unusable config later
    return devices


def join(args, launch: distributed.Launch | None):
    """Sets up JAX's environment, parses --set and joins the processes;
    returns (this process's place, the run folder, TrainConfig.overrides or
    None for --resume): one process checks its folder before JAX starts,
    several take the one process 0 checked."""
    if launch is None:  # one process: the folder is checked before JAX starts
        out = run_folder(args)
    prepare_jax_env(devices=run_devices(args))
    changes = None if args.resume else overrides(args)  # before the trainer's imports: a bad --set fails fast
    procs = distributed.start(launch)
    if procs.several:
        distributed.agree_on_settings({k: v for k, v in vars(args).items() if k not in LOCAL_FLAGS})

        def writers_folder():  # process 0 alone writes the run folder
            out, problem = run_folder(args, check=False)
            return str(out), problem

        out = Path(distributed.decided(writers_folder))
    return procs, out, changes


def main(argv=None) -> int:
    args = parse(argv)
    check_args(args)
    launch = distributed.check_flags(args)
    check_resume(args)
    procs, out, changes = join(args, launch)
    # the trainer (and JAX) load from here on: prepare_jax_env (in join) has set XLA_FLAGS
    from dronegates_jax.cli.train_steps import train_run

    return train_run(args, procs, out, changes)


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
    # here, not at the top: it imports JAX, which must wait for prepare_jax_env's XLA_FLAGS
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
    """The ``train.py`` / ``dronegates-train`` command; returns the exit status."""
    return run_command(main)


if __name__ == "__main__":
    sys.exit(run())
