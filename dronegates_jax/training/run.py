"""PPO training on the course: ``train(config, out)`` writes a run folder.

The run folder (layout in run_folder.py) gets config.json first, then after
every epoch policy.msgpack, trainer_state.msgpack, a snapshot when one is due
and a metrics.csv row from fresh probe episodes (checkpoints.py), each written
atomically, so an interrupted run is loadable and resumable (resume.py); at
the end summary.json (fresh evaluation episodes) and training_curve.png
(Figure 5's style).

The pieces, one idea a module: config/presets.py (the presets),
train_config.py (TrainConfig, its checks, the course), run_plan.py (epochs and
steps), runtime/compilation.py (XLA options, the caches), ppo_loop.py and
policy/networks.py (Brax's PPO), evaluation/programs.py (the probe and the
final evaluation), epochs.py (the epoch pipeline), checkpoints.py, resume.py.
Their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import resource
import time
from pathlib import Path
from typing import Any, Callable

import jax

from dronegates_jax.config.presets import FAST, PAPER, PRESETS
from dronegates_jax.evaluation.programs import (PROBE_EPISODES, collect_evaluation, dispatch_evaluation,
                                                evaluate_params, make_evaluator)
from dronegates_jax.params import EnvParams
from dronegates_jax.policy.networks import network_factory
from dronegates_jax.runtime.compilation import (CPU_COMPILER_OPTIONS, DEFAULT_CACHE, PROGRAM_DIR, CompileSetup,
                                                CompileTimer, compile_setup, compiler_options, enable_compile_cache)
from dronegates_jax.runtime.files import write_json
from dronegates_jax.storage.run_folder import (CONFIG_FILE, SUMMARY_FILE, TRAINER_FILE, RunError, env_params_to_json,
                                               load_run, spec_to_json)
from dronegates_jax.training.checkpoints import Checkpoints, Progress
from dronegates_jax.training.curriculum import make_curriculum
from dronegates_jax.training.epochs import EpochPipeline
from dronegates_jax.training.ppo_loop import PPOLoop, PPOSettings
from dronegates_jax.training.resume import Resume, resume_point
from dronegates_jax.training.run_plan import RunPlan, plan_epochs, plan_run
from dronegates_jax.training.train_config import ConfigError, TrainConfig
from dronegates_jax.wrappers.brax_env import DroneGatesEnv, wrap_for_training

__all__ = ["CPU_COMPILER_OPTIONS", "DEFAULT_CACHE", "FAST", "PAPER", "PRESETS", "PROBE_EPISODES", "PROGRAM_DIR",
           "CompileTimer", "ConfigError", "Progress", "Resume", "RunError", "RunPlan", "TrainConfig", "TrainResult",
           "collect_evaluation", "compiler_options", "dispatch_evaluation", "enable_compile_cache",
           "evaluate_params", "load_run", "make_evaluator", "make_loop", "plan_epochs", "plan_run", "resume_point",
           "train"]


@dataclasses.dataclass(frozen=True)
class TrainResult:
    summary: dict[str, Any]  # also in summary.json
    params: Any  # (normaliser, policy, value), as in policy.msgpack
    spec: dict[str, Any]  # the resolved preset
    env_params: EnvParams


@dataclasses.dataclass(frozen=True)
class _Run:
    """A run under way, as its end (``_finish``) needs it: the folder it
    writes, what it was asked for, its plan, its compile setup, the course and
    when it began (time.perf_counter())."""

    out: Path
    config: TrainConfig
    plan: RunPlan
    setup: CompileSetup
    env_params: EnvParams
    t_start: float


def make_loop(spec: dict[str, Any], env, num_envs: int, devices: int, training_steps_per_epoch: int,
              anneal_env_steps: int, **kwargs) -> PPOLoop:
    """The PPO loop train() runs for the resolved preset ``spec`` over ``env``
    (a DroneGatesEnv on the course itself; vmapped, auto-reset and given the
    preset's curriculum here, which ends, as a linear learning rate does, at
    ``anneal_env_steps``); ``kwargs`` are PPOLoop's (programs, description,
    compiler_options)."""
    curriculum = make_curriculum(spec, env.params, anneal_env_steps)
    if curriculum is not None:
        env = DroneGatesEnv(env.params, course_start={curriculum.field: curriculum.start})
    return PPOLoop(wrap_for_training(env, episode_length=env.episode_length), PPOSettings.from_spec(spec),
                   network_factory(spec), num_envs, devices, training_steps_per_epoch,
                   anneal_env_steps=anneal_env_steps, course_schedule=curriculum and curriculum.values, **kwargs)


def train(config: TrainConfig, out: str | Path, progress: Callable[[Progress], None] | None = None,
          compile_cache: str | Path | None = None, resume: Resume | None = None) -> TrainResult:
    """Trains a policy with Brax PPO and writes the run folder ``out``.

    With ``resume`` (see ``resume_point``) it continues that run in its own
    folder from its trainer_state.msgpack: optimiser moments, parameters,
    normaliser, env-step count, the envs mid-episode and the key are restored,
    so finishing the rest of the plan gives the run an uninterrupted one would
    have given (a test checks this bit for bit). Metrics are appended and the
    continuation is recorded in config.json and summary.json.

    On KeyboardInterrupt the last epoch's checkpoint stays loadable,
    summary.json records the interruption, and the KeyboardInterrupt is
    re-raised.

    With several processes (jax.distributed, ``config.processes`` of them)
    every process calls it: each steps its share of the envs, the gradients
    are averaged across all, and process 0 alone probes, evaluates and writes
    ``out``; the others return a summary without the evaluation."""
    t_start = time.perf_counter()
    spec = config.resolved()
    _check_devices(config)
    out = Path(out)
    writer = jax.process_index() == 0
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    setup = compile_setup(compile_cache)
    env_params = resume.env_params if resume and resume.env_params is not None else config.env_params(spec)
    plan = plan_run(config, spec, resume)
    loop = make_loop(spec, DroneGatesEnv(env_params), config.num_envs, config.devices, plan.steps_per_epoch,
                     plan.anneal, programs=setup.programs, compiler_options=setup.options,
                     description={"spec": spec_to_json(spec), "env_params": env_params_to_json(env_params)})
    # The loop's first state comes before anything is written, so a trainer
    # state that does not fit leaves the run folder as it was.
    loop_state, continuations = _first_state(loop, config, plan, resume, out)
    checkpoints = probe = None
    if writer:
        _write_config(out, config, spec, env_params, plan, continuations, setup.cache)
        checkpoints = Checkpoints(out, loop, plan.start, plan.total, list(resume.rows) if resume else [],
                                  config.snapshots, config.tensorboard, progress)
        # Progress comes from fresh evaluation episodes at every epoch boundary
        # (not from Brax's per-step training-metrics callback: a host callback
        # makes the training program uncacheable and syncs the host every step).
        probe = make_evaluator(spec, PROBE_EPISODES, int(env_params.max_steps), setup.programs, env_params,
                               setup.options)
    pipeline = EpochPipeline(loop, checkpoints, probe, env_params, jax.random.PRNGKey(20_000 + config.seed), t_start)
    params, interrupted = pipeline.run(loop_state, plan.epochs)
    run = _Run(out=out, config=config, plan=plan, setup=setup, env_params=env_params, t_start=t_start)
    summary = _finish(run, probe, checkpoints, continuations, params, interrupted)
    return TrainResult(summary=summary, params=params, spec=spec, env_params=env_params)


def _check_devices(config: TrainConfig) -> None:
    if config.processes != jax.process_count():
        raise ConfigError(f"the run is set for {config.processes} process(es) but runs as {jax.process_count()}; "
                          f"start {config.processes} (--num-processes {config.processes})")
    if config.devices > jax.local_device_count():
        raise ConfigError(f"--devices {config.devices} asks for more devices than the {jax.local_device_count()} "
                          "available; use at most that many")


def _first_state(loop: PPOLoop, config: TrainConfig, plan: RunPlan, resume: Resume | None, out: Path):
    """(the loop's first LoopState, the run's continuations as config.json lists
    them): a fresh start, the resumed run's trainer state, or its parameters
    alone (a run from before trainer_state.msgpack) with fresh envs and keys."""
    continuations = list(resume.config.get("continuations", [])) if resume else []
    init_seed = config.seed
    if resume and resume.trainer_state:
        try:
            loop_state = loop.from_bytes(resume.trainer_state, loop.init(config.seed))
        except ValueError as err:
            raise RunError(f"{out / TRAINER_FILE}: {err}") from None
    else:
        init_seed = config.seed + 1000 * len(continuations)  # new envs and keys for a continuation
        loop_state = loop.init(init_seed, restore_params=resume.params if resume else None, env_steps=plan.start)
    if resume:
        continuations.append({"from_env_steps": plan.start, "added_env_steps": plan.planned, "seed": init_seed,
                              "optimizer_state": "restored" if resume.trainer_state else
                              f"reinitialised (no {TRAINER_FILE} in the run)"})
    return loop_state, continuations


def _write_config(out: Path, config: TrainConfig, spec: dict[str, Any], env_params: EnvParams, plan: RunPlan,
                  continuations: list, cache: Path | None) -> None:
    write_json(out / CONFIG_FILE, {
        "train": dataclasses.asdict(config), "spec": spec_to_json(spec),
        "env_params": env_params_to_json(env_params), "planned_env_steps": plan.total,
        "training_steps_per_epoch": plan.steps_per_epoch,
        "continuations": continuations, "versions": _versions(),
        "compile_cache": str(cache) if cache else None,
    })


def _finish(run: _Run, probe, checkpoints: Checkpoints | None, continuations: list, params,
            interrupted: bool) -> dict:
    """Writes metrics.csv, the training curve and summary.json (with the final
    evaluation unless ``interrupted``, then re-raises KeyboardInterrupt);
    without ``checkpoints`` (a process but the first) writes nothing."""
    out, config, plan, setup, t_start = run.out, run.config, run.plan, run.setup, run.t_start
    train_seconds = time.perf_counter() - t_start
    if checkpoints is None:  # a process but the first: process 0 evaluates and writes the run folder
        if interrupted:
            raise KeyboardInterrupt
        return {"interrupted": False, "env_steps": plan.total, "planned_env_steps": plan.total,
                "train_seconds": round(train_seconds, 2), "process": jax.process_index(),
                "processes": jax.process_count(), "wall_seconds": round(time.perf_counter() - t_start, 2)}
    checkpoints.close()
    summary: dict[str, Any] = {"interrupted": interrupted, "env_steps": checkpoints.last_step or plan.start,
                               "planned_env_steps": plan.total, "train_seconds": round(train_seconds, 2),
                               "compile_seconds": round(setup.timer.seconds, 2), "continuations": continuations,
                               "processes": jax.process_count()}
    if not interrupted:
        # Fresh episodes through the core env at the trained speeds, never seen
        # in training, in chunks of the probe's shape (one program), queued to
        # run while the training curve is drawn.
        t_eval = time.perf_counter()
        chunks = dispatch_evaluation(probe, params, run.env_params, jax.random.PRNGKey(10_000 + config.seed),
                                     config.eval_episodes)
        eval_seconds = time.perf_counter() - t_eval
    if checkpoints.rows:
        # matplotlib only when a curve is drawn: start-up time (epochs.py imports it beside the first epoch)
        from dronegates_jax.viz import plots

        plots.training_curve(checkpoints.rows, out / "training_curve.png")
    if interrupted:
        summary["wall_seconds"] = round(time.perf_counter() - t_start, 2)
        write_json(out / SUMMARY_FILE, summary)
        raise KeyboardInterrupt
    summary["env_steps"] = plan.total
    t_eval = time.perf_counter()
    summary.update(collect_evaluation(chunks, config.eval_episodes))
    summary["eval_seconds"] = round(eval_seconds + time.perf_counter() - t_eval, 2)  # less the curve drawn between
    summary["steps_per_s"] = round(plan.planned / max(train_seconds, 1e-9))
    summary["compile_seconds"] = round(setup.timer.seconds, 2)
    # the init, reset, collect, learn and evaluator programs: loaded from the program cache or compiled
    summary["programs"] = {"loaded": setup.programs.hits, "compiled": setup.programs.misses}
    summary["peak_rss_mb"] = _peak_rss_mb()
    # what the figures above were measured on (a GPU's are labelled as such)
    summary["backend"], summary["device"] = jax.default_backend(), jax.local_devices()[0].device_kind
    summary["wall_seconds"] = round(time.perf_counter() - t_start, 2)
    write_json(out / SUMMARY_FILE, summary)
    return summary


def _peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)  # KiB on Linux


def _versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in ("jax", "jaxlib", "brax", "flax", "optax")}
