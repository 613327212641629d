"""Evaluate trained runs on fresh episodes; regenerate the speed heatmap and the figures.

    python eval.py                          # newest run under runs/, nominal speeds -> <run>/eval.json
    python eval.py --run runs/a runs/b      # several seeds: mean +- std across runs
    python eval.py --sweep speed            # Figure 9: sweep_speed.csv / .json / .png
    python eval.py --figures                # Figures 4-8 and an animation into <run>/figures/
    python eval.py --set meas_dropout=0.5   # the run's course with half the measurements missing
    python eval.py --scenario intercept     # another named course (with the run's reward fields, obs mode)

Spreads: over 8 equal batches of the episodes for one run, across runs for several.

Several processes (JAX's distributed runtime) share a sweep's cells; process 0 writes the files:
    python eval.py --sweep speed --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0
    python eval.py --sweep speed --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1
Every process reads the run folder(s): give them the same path (a shared or copied folder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dronegates_jax.cli.common import add_course_flags, fail, prepare_jax_env, run_command, unwritable
from dronegates_jax.runtime import distributed

SWEEPS = ("speed",)
DEFAULT_DRONE_MULTS = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
# up to x10: from x6 (0.18 m/s) the gates outrun the drone's lateral 0.10 m/s,
# and only a prediction of where the gate will be gets it through
DEFAULT_GATE_MULTS = [0.5, 1.0, 2.0, 4.0, 6.0, 10.0]


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 add_help=False)
    ap.add_argument("--run", nargs="+", default=None, help="run folder(s) (default: the newest under runs/)")
    ap.add_argument("--runs-dir", default="runs", help="where to look for the newest run (default runs/)")
    ap.add_argument("--out", default=None, help="output folder (default: the (first) run folder)")
    ap.add_argument("--episodes", type=int, default=1024, help="fresh episodes per evaluation / sweep cell")
    ap.add_argument("--sweep", default=None, help="'speed': drone x gate speed multipliers (Figure 9)")
    ap.add_argument("--drone-mults", type=float, nargs="*", default=None, help=f"default {DEFAULT_DRONE_MULTS}")
    ap.add_argument("--gate-mults", type=float, nargs="*", default=None, help=f"default {DEFAULT_GATE_MULTS}")
    ap.add_argument("--figures", action="store_true", help="write Figures 4-8 and an animation")
    ap.add_argument("--seed", type=int, default=0, help="evaluation key")
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder, or 'off' "
                    "(default $DRONEGATES_JAX_CACHE or ~/.cache/dronegates_jax/xla)")
    ap.add_argument("--devices", type=int, default=1,
                    help="local devices to shard the sweep over (CPU: exposes that many host devices)")
    add_course_flags(ap, trains=False, help_text=course_help)
    distributed.add_flags(ap)
    return ap.parse_args(argv)


def course_help() -> str:
    from dronegates_jax.config.overrides import help_text  # only for --help: it imports JAX

    return help_text(trains=False)


def newest_run(runs_dir: Path) -> tuple[Path | None, str | None]:
    """(the newest run under ``runs_dir``, None) or (None, why there is none)."""
    if not runs_dir.is_dir():
        return None, f"no runs yet: {runs_dir}/ does not exist; train one with python train.py, or pass --run DIR"
    runs = [p for p in runs_dir.iterdir() if (p / "config.json").is_file()]
    if not runs:
        return None, f"no runs yet in {runs_dir}/; train one with python train.py, or pass --run DIR"
    return max(runs, key=lambda p: (p / "config.json").stat().st_mtime), None


def folders(args) -> tuple[list[Path], Path | None, str | None]:
    """(the run folders, the output folder, what is wrong: None when both can be used)."""
    if args.run:
        run_dirs = [Path(r) for r in args.run]
    else:
        newest, problem = newest_run(Path(args.runs_dir))
        if problem:
            return [], None, problem
        run_dirs = [newest]
    out = Path(args.out) if args.out else run_dirs[0]
    return run_dirs, out, unwritable(out)


def check_mults(name: str, values, default):
    if values is None:
        return list(default)
    if len(values) == 0:
        fail(f"--{name} needs at least one multiplier")
    bad = [v for v in values if not v > 0]
    if bad:
        fail(f"--{name} multipliers must be > 0, got {bad}")
    return values


def check_args(args) -> tuple[list[float], list[float]]:
    """Fails (one line, exit 2) on flags that cannot work; returns the sweep's
    (drone multipliers, gate multipliers). No JAX here: it runs before JAX starts."""
    if args.sweep is not None and args.sweep not in SWEEPS:
        fail(f"--sweep {args.sweep!r} is unknown; use one of {', '.join(SWEEPS)}")
    if args.episodes < 1:
        fail(f"--episodes must be a positive integer, got {args.episodes}")
    if args.devices < 1:
        fail(f"--devices must be a positive integer, got {args.devices}")
    drone_mults = check_mults("drone-mults", args.drone_mults, DEFAULT_DRONE_MULTS)
    gate_mults = check_mults("gate-mults", args.gate_mults, DEFAULT_GATE_MULTS)
    if args.figures and (args.set or args.scenario):
        fail("--figures draws the run's own course at nominal speeds; drop --set and --scenario")
    return drone_mults, gate_mults


def join(args, launch: distributed.Launch | None):
    """Sets up JAX's environment and joins the processes; returns (this
    process's place, the run folders, the output folder): one process checks
    its folders before JAX starts, several take process 0's."""
    if launch is None:  # one process: the folders are checked before JAX starts
        run_dirs, out, problem = folders(args)
        if problem:
            fail(problem)
    prepare_jax_env(devices=args.devices)
    procs = distributed.start(launch)
    if procs.several:
        distributed.agree_on_settings({k: v for k, v in vars(args).items()
                                       if k not in ("process_id", "connect_timeout", "cache")})

        def writers_folders():  # process 0 picks the newest run and writes the outputs
            run_dirs, out, problem = folders(args)
            return [[str(d) for d in run_dirs], str(out)], problem

        shared = distributed.decided(writers_folders)
        run_dirs, out = [Path(d) for d in shared[0]], Path(shared[1])
    return procs, run_dirs, out


def main(argv=None) -> int:
    args = parse(argv)
    mults = check_args(args)
    launch = distributed.check_flags(args)
    procs, run_dirs, out = join(args, launch)
    # JAX loads from here on: prepare_jax_env (in join) has set XLA_FLAGS
    from dronegates_jax.cli.eval_steps import evaluate_runs

    return evaluate_runs(args, procs, run_dirs, out, mults)


def run() -> int:
    """The ``eval.py`` / ``dronegates-eval`` command; returns the exit status."""
    return run_command(main)


if __name__ == "__main__":
    sys.exit(run())
