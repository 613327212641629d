"""eval.py's work once its processes are joined and JAX may load: the runs
loaded, their courses built from --scenario / --set, then the speed sweep
(sweep_speed.csv / .json / .png), the figures (figures/) or the evaluation
(eval.json) written by process 0, and the lines that report them.

``evaluate_runs(args, procs, run_dirs, out, mults)`` returns the exit status
(0); a problem every process meets alike (a run that does not load, a bad
--set, too few devices) fails with one line and exit 2 on every process
(``distributed.agree`` / ``fail``). This module imports JAX: eval.py imports
it only after ``prepare_jax_env`` has set XLA_FLAGS.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

from dronegates_jax.cli.common import fail, progress_printer
from dronegates_jax.config.course import build_course, scenario, with_changes
from dronegates_jax.config.overrides import SettingError, format_setting, parse_sets
from dronegates_jax.config.presets import PRESETS
from dronegates_jax.env.scenarios import SCENARIOS
from dronegates_jax.evaluation import figures
from dronegates_jax.evaluation import rollout as evaluation
from dronegates_jax.evaluation.programs import make_sweep_program
from dronegates_jax.runtime import distributed
from dronegates_jax.runtime.compilation import PROGRAM_DIR, enable_compile_cache, program_cache
from dronegates_jax.runtime.files import atomic_write_text, write_json
from dronegates_jax.storage.run_folder import RunError, load_run
from dronegates_jax.training.checkpoints import Progress
from dronegates_jax.viz import plots


@dataclasses.dataclass(frozen=True)
class Job:
    """What every kind of evaluation works on: the flags, this process's
    place, the loaded runs and the course of each, --set's EnvParams fields,
    the output folder, the evaluation key and the start time (perf_counter s)."""

    args: argparse.Namespace
    procs: distributed.Processes
    runs: list
    courses: list
    change: dict
    out: Path
    key: jax.Array
    t0: float


def evaluate_runs(args, procs: distributed.Processes, run_dirs: list[Path], out: Path, mults) -> int:
    """eval.py after its flags are checked and its processes joined;
    ``mults``: (drone multipliers, gate multipliers). Returns the exit status."""
    # every process joins the check (a collective), whatever its own device count
    distributed.agree(f"--devices {args.devices} asks for more devices than the {jax.local_device_count()} available"
                      if args.devices > jax.local_device_count() else None)
    devices = jax.local_devices()[:args.devices]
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
    job = Job(args, procs, runs, courses, change, out, jax.random.PRNGKey(args.seed), time.perf_counter())
    if args.sweep == "speed":
        return sweep(job, mults, devices, cache)
    if not procs.writer:
        print(f"process {procs.index} of {procs.count}: only a sweep is shared; process 0 evaluates and writes "
              f"{out}/")
    elif args.figures:
        paths = figures.write_all(runs[0], out / "figures", job.key)
        print(f"wrote {len(paths)} figures to {out / 'figures'}/")
    else:
        evaluate(job)
    return 0


def sweep(job: Job, mults, devices, cache: Path | None) -> int:
    """The speed sweep of every run (their cells shared by the processes);
    process 0 writes and reports the rows."""
    args, procs, runs = job.args, job.procs, job.runs
    bar = progress_printer("sweep" if not procs.several else f"sweep (process {procs.index})", unit="cells")
    # a folder of its own: storing a program prunes its folder of other builds'
    # files (another --devices is another XLA_FLAGS), which must not be train()'s
    programs = program_cache(cache, f"{PROGRAM_DIR}/sweep")
    options = evaluation.SweepOptions(num_episodes=args.episodes, devices=devices, across_processes=True)
    per_run = []
    for i, run in enumerate(runs):
        def tick(done, total, success, i=i):
            bar(Progress(i * total + done, len(runs) * total, time.perf_counter() - job.t0, {"success_rate": success}))
        # no directory (cache off, several processes): the policy's own sweep, compiled once for every run
        program = None if programs.directory is None else make_sweep_program(
            run.config["spec"], run.policy, args.episodes, programs, job.courses[i])
        per_run.append(evaluation.sweep_speed(run.policy, job.courses[i], job.key, *mults, options,
                                              progress=tick, program=program))
    bar.close()
    if not procs.writer:
        print(f"process {procs.index} of {procs.count}: computed its share of the {len(per_run[0])} cells "
              f"in {time.perf_counter() - job.t0:.1f} s; process 0 writes {job.out}/sweep_speed.*")
        return 0
    report_sweep(job, combine_sweeps(per_run), mults)
    return 0


def report_sweep(job: Job, rows: list[dict], mults) -> None:
    """Writes the sweep's rows (CSV, JSON, heatmap) and prints what it found."""
    args = job.args
    csv_path, json_path = write_sweep(job.out, rows, job.runs, args, {"scenario": args.scenario, "set": job.change})
    png = plots.sweep_heatmap(rows, *mults, job.out / "sweep_speed.png")
    best = max(rows, key=lambda r: r["success_rate"])
    nominal_row = next((r for r in rows if r["drone_speed_mult"] == 1.0 and r["gate_speed_mult"] == 1.0), None)
    msg = (f"sweep: {len(rows)} cells x {args.episodes} episodes x {len(job.runs)} run(s) in "
           f"{time.perf_counter() - job.t0:.1f} s")
    if nominal_row:
        msg += f"; nominal success {100 * nominal_row['success_rate']:.1f} %"
    print(msg + f"; best {100 * best['success_rate']:.1f} % at drone x{best['drone_speed_mult']:g}, "
          f"gate x{best['gate_speed_mult']:g}")
    print(f"wrote {csv_path}, {json_path}, {png}")


def evaluate(job: Job) -> None:
    """Fresh episodes of every run on its course: eval.json (one run's metrics,
    or the mean and std across runs) and a line of the main ones."""
    args, runs, courses, change = job.args, job.runs, job.courses, job.change
    results = [evaluation.evaluate(run.policy, params, job.key, args.episodes) for run, params in zip(runs, courses)]
    result = results[0] if len(runs) == 1 else evaluation.across_runs(results)
    # the run folders, not across_runs' count of them
    payload = {**result, "runs": [str(r.path) for r in runs], "episodes_per_run": args.episodes,
               "spread": "over 8 episode batches" if len(runs) == 1 else "across runs",
               "course": {"scenario": args.scenario, "set": change},
               "speeds": {k: float(getattr(courses[0], k)) for k in ("drone_speed_mult", "gate_speed_mult")}}
    if len(runs) > 1:
        payload["per_run"] = results
    path = write_json(job.out / "eval.json", payload)
    print(f"success {100 * result['success_rate']:.1f} +- {100 * result['success_rate_std']:.1f} %, "
          f"reward/action {result['reward_per_action']:.2f} +- {result['reward_per_action_std']:.2f}, "
          f"mean length {result['mean_episode_length']:.1f} steps over {result['episodes']} episodes "
          f"on {describe(args.scenario, change)} ({time.perf_counter() - job.t0:.1f} s)")
    print(f"wrote {path}")


def nominal(run):
    """The run's own course at its scenario's speeds (the paper's: 1 and 1), whatever speeds it trained at."""
    base = SCENARIOS.get(run.config.get("train", {}).get("scenario", "paper"), SCENARIOS["paper"])
    return run.env_params.replace(drone_speed_mult=base.drone_speed_mult, gate_speed_mult=base.gate_speed_mult)


def course_change(args) -> dict:
    """--set's EnvParams fields (fails with one line on a bad one, or on one the sweep sets per cell)."""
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
    what = [f"scenario {name}" if name else "the run's own course"]
    return ", ".join(what + [f"{k}={format_setting(v)}" for k, v in change.items()])


def course(run, name: str | None, change: dict):
    """The course to evaluate ``run`` on: without a scenario the run's own at
    its scenario's speeds, else the scenario with the run's preset env fields and obs
    mode; then ``change`` (--set). Fails with one line when it does not validate."""
    try:
        if name is None:
            return with_changes(nominal(run), change).validate()
        preset_env = PRESETS.get(run.config.get("train", {}).get("preset"), {}).get("env", {})
        return build_course(name, preset_env, {"obs_mode": run.env_params.obs_mode}, change)
    except ValueError as err:
        fail(str(err))


def combine_sweeps(per_run):
    """One run's rows as they are; several runs' cells as the mean and std across runs."""
    if len(per_run) == 1:
        return per_run[0]
    rows = []
    for cells in zip(*per_run):
        row = {"drone_speed_mult": cells[0]["drone_speed_mult"], "gate_speed_mult": cells[0]["gate_speed_mult"]}
        row.update(evaluation.across_runs(list(cells)))
        rows.append(row)
    return rows


def write_sweep(out: Path, rows, runs, args, course_record):
    """sweep_speed.csv (a column per metric, success_std beside success_rate) and sweep_speed.json."""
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
