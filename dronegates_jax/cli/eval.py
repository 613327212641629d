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
import time
from pathlib import Path

from dronegates_jax.runtime import distributed
from dronegates_jax.cli.common import (add_course_flags, fail, prepare_jax_env, progress_printer, skip_final_collection,
                                unwritable)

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


def main(argv=None) -> int:
    args = parse(argv)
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
    launch = distributed.check_flags(args)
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

    import jax

    # every process joins the check (a collective), whatever its own device count
    distributed.agree(f"--devices {args.devices} asks for more devices than the {jax.local_device_count()} available"
                      if args.devices > jax.local_device_count() else None)
    devices = jax.local_devices()[:args.devices]

    from dronegates_jax.storage.run_folder import RunError, load_run
    from dronegates_jax.runtime.compilation import PROGRAM_DIR, enable_compile_cache, program_cache

    cache = enable_compile_cache(args.cache)

    runs, problem = [], None
    for d in run_dirs:
        try:
            runs.append(load_run(d))
        except RunError as err:  # every process reads the runs: each says what it found
            problem = problem or str(err)
    distributed.agree(problem)
    change = course_change(args)
    courses = [course(run, args.scenario, change) for run in runs]
    from dronegates_jax.evaluation import rollout as evaluation
    from dronegates_jax.viz import plots
    from dronegates_jax.evaluation.programs import make_sweep_program
    from dronegates_jax.training.checkpoints import Progress
    from dronegates_jax.runtime.files import write_json

    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    if args.sweep == "speed":
        bar = progress_printer("sweep" if not procs.several else f"sweep (process {procs.index})", unit="cells")
        # a folder of its own: storing a program prunes its folder of other builds'
        # files (another --devices is another XLA_FLAGS), which must not be train()'s
        programs = program_cache(cache, f"{PROGRAM_DIR}/sweep")
        per_run = []
        for i, run in enumerate(runs):
            def tick(done, total, success, i=i):
                bar(Progress(i * total + done, len(runs) * total, time.perf_counter() - t0, {"success_rate": success}))
            # no directory (cache off, several processes): the policy's own sweep, compiled once for every run
            program = None if programs.directory is None else make_sweep_program(
                run.config["spec"], run.policy, args.episodes, programs, courses[i])
            per_run.append(evaluation.sweep_speed(run.policy, courses[i], key, drone_mults, gate_mults,
                                                  args.episodes, progress=tick, devices=devices,
                                                  across_processes=True, program=program))
        bar.close()
        if not procs.writer:
            print(f"process {procs.index} of {procs.count}: computed its share of the {len(per_run[0])} cells "
                  f"in {time.perf_counter() - t0:.1f} s; process 0 writes {out}/sweep_speed.*")
            return 0
        rows = combine_sweeps(per_run)
        csv_path, json_path = write_sweep(out, rows, runs, args, {"scenario": args.scenario, "set": change})
        png = plots.sweep_heatmap(rows, drone_mults, gate_mults, out / "sweep_speed.png")
        best = max(rows, key=lambda r: r["success_rate"])
        nominal_row = next((r for r in rows if r["drone_speed_mult"] == 1.0 and r["gate_speed_mult"] == 1.0), None)
        msg = f"sweep: {len(rows)} cells x {args.episodes} episodes x {len(runs)} run(s) in {time.perf_counter() - t0:.1f} s"
        if nominal_row:
            msg += f"; nominal success {100 * nominal_row['success_rate']:.1f} %"
        print(msg + f"; best {100 * best['success_rate']:.1f} % at drone x{best['drone_speed_mult']:g}, "
              f"gate x{best['gate_speed_mult']:g}")
        print(f"wrote {csv_path}, {json_path}, {png}")
    elif not procs.writer:
        print(f"process {procs.index} of {procs.count}: only a sweep is shared; process 0 evaluates and writes "
              f"{out}/")
    elif args.figures:
        from dronegates_jax.evaluation import figures

        paths = figures.write_all(runs[0], out / "figures", key)
        print(f"wrote {len(paths)} figures to {out / 'figures'}/")
    else:
        results = [evaluation.evaluate(run.policy, params, key, args.episodes) for run, params in zip(runs, courses)]
        result = results[0] if len(runs) == 1 else evaluation.across_runs(results)
        # the run folders, not across_runs' count of them
        payload = {**result, "runs": [str(r.path) for r in runs], "episodes_per_run": args.episodes,
                   "spread": "over 8 episode batches" if len(runs) == 1 else "across runs",
                   "course": {"scenario": args.scenario, "set": change},
                   "speeds": {k: float(getattr(courses[0], k)) for k in ("drone_speed_mult", "gate_speed_mult")}}
        if len(runs) > 1:
            payload["per_run"] = results
        path = write_json(out / "eval.json", payload)
        print(f"success {100 * result['success_rate']:.1f} +- {100 * result['success_rate_std']:.1f} %, "
              f"reward/action {result['reward_per_action']:.2f} +- {result['reward_per_action_std']:.2f}, "
              f"mean length {result['mean_episode_length']:.1f} steps over {result['episodes']} episodes "
              f"on {describe(args.scenario, change)} ({time.perf_counter() - t0:.1f} s)")
        print(f"wrote {path}")
    return 0


def nominal(run):
    """The run's own course at its scenario's speeds (the paper's: 1 and 1), whatever speeds it trained at."""
    from dronegates_jax.env.scenarios import SCENARIOS

    base = SCENARIOS.get(run.config.get("train", {}).get("scenario", "paper"), SCENARIOS["paper"])
    return run.env_params.replace(drone_speed_mult=base.drone_speed_mult, gate_speed_mult=base.gate_speed_mult)


def course_change(args) -> dict:
    """--set's EnvParams fields (fails with one line on a bad one, or on one the sweep sets per cell)."""
    from dronegates_jax.config.course import scenario
    from dronegates_jax.config.overrides import SettingError, parse_sets

    try:
        change = parse_sets(args.set).env
        if args.scenario is not None:
            scenario(args.scenario)
    except (SettingError, ValueError) as err:
        fail(str(err))
    swept = [k for k in ("drone_speed_mult", "gate_speed_mult") if k in change]
    if args.sweep == "speed" and swept:
        fail(f"--sweep speed sets {' and '.join(swept)} in every cell; use --drone-mults / --gate-mults instead")
    return change


def describe(name: str | None, change: dict) -> str:
    """The course in words: "scenario intercept, meas_dropout=0.5", "the run's own course"."""
    from dronegates_jax.config.overrides import format_setting

    what = [f"scenario {name}" if name else "the run's own course"]
    return ", ".join(what + [f"{k}={format_setting(v)}" for k, v in change.items()])


def course(run, name: str | None, change: dict):
    """The course to evaluate ``run`` on: without a scenario the run's own at
    its scenario's speeds, else the scenario with the run's preset env fields and obs
    mode; then ``change`` (--set). Fails with one line when it does not validate."""
    from dronegates_jax.config.course import build_course, with_changes
    from dronegates_jax.config.presets import PRESETS

    try:
        if name is None:
            return with_changes(nominal(run), change).validate()
        preset_env = PRESETS.get(run.config.get("train", {}).get("preset"), {}).get("env", {})
        return build_course(name, preset_env, {"obs_mode": run.env_params.obs_mode}, change)
    except ValueError as err:
        fail(str(err))


def combine_sweeps(per_run):
    if len(per_run) == 1:
        return per_run[0]
    from dronegates_jax.evaluation.rollout import across_runs

    rows = []
    for cells in zip(*per_run):
        row = {"drone_speed_mult": cells[0]["drone_speed_mult"], "gate_speed_mult": cells[0]["gate_speed_mult"]}
        row.update(across_runs(list(cells)))
        rows.append(row)
    return rows


def write_sweep(out: Path, rows, runs, args, course_record):
    from dronegates_jax.runtime.files import atomic_write_text, write_json

    for r in rows:
        r["success_std"] = r["success_rate_std"]  # the column name others rely on
    first = ["drone_speed_mult", "gate_speed_mult", "success_rate", "success_std"]
    cols = first + [k for k in rows[0] if k not in first]
    lines = [",".join(cols)] + [",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                                for r in rows]
    csv_path = atomic_write_text(out / "sweep_speed.csv", "\n".join(lines) + "\n")
    json_path = write_json(out / "sweep_speed.json", {
        "runs": [str(r.path) for r in runs], "episodes_per_cell": args.episodes, "course": course_record,
        "spread": "over 8 episode batches" if len(runs) == 1 else "across runs", "cells": rows})
    return csv_path, json_path


def run() -> int:
    """The ``eval.py`` / ``dronegates-eval`` command: ``main`` under the
    multi-process exit handling; returns the exit status."""
    code = distributed.run_main(main)
    skip_final_collection()
    return code


if __name__ == "__main__":
    sys.exit(run())
