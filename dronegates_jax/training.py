"""PPO training on the course: presets, the trainer, resuming a run.

``train`` writes a run folder (layout in run_folder.py): config.json first,
then after every epoch policy.msgpack, trainer_state.msgpack, a snapshot when
one is due and a metrics.csv row from fresh probe episodes, each written
atomically, so an interrupted run is loadable and resumable; at the end
summary.json (fresh evaluation episodes) and training_curve.png (Figure 5's
style). The PPO loop itself is ppo_loop.py (Brax's pieces); the networks are
networks.py. ``load_run`` and the run-folder helpers are re-exported here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
from flax import serialization

from dronegates_jax.io import atomic_write_bytes, read_float_csv, write_json
from dronegates_jax.params import OBS_MODES, EnvParams
from dronegates_jax.networks import make_apply_fn, network_factory
from dronegates_jax.ppo_loop import PPOLoop, PPOSettings
from dronegates_jax.program_cache import LazyProgram, ProgramCache
from dronegates_jax.run_folder import (CONFIG_FILE, METRICS_FILE, POLICY_FILE, SNAPSHOT_DIR, SUMMARY_FILE,
                                       TRAINER_FILE, RunError, env_params_to_json, load_run, params_to_bytes)

PROBE_EPISODES = 128  # fresh evaluation episodes at every epoch boundary (and the final chunk size)

# --- presets -------------------------------------------------------------------

# Table 2 (Stable-Baselines3's PPO defaults) mapped onto Brax. SB3 collects
# n_steps = 2048 transitions per update from its one env and cuts them into
# minibatches of 64: here num_envs * unroll_length = 2048 (unroll 2 at 1024
# envs; 1 beyond 2048 envs) and each minibatch is 64 transitions. SB3's
# MlpPolicy: separate 64x64 tanh networks, orthogonal init (sqrt 2 hidden, 0.01
# policy head), an unsquashed Gaussian with state-independent log std (init
# std 1) whose samples are clipped to the action box, no observation
# normalisation. The environment is the paper's as written: eq. 6 only, the
# time limit a truncation.
PAPER = dict(
    learning_rate=3e-4, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=0.0,
    normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5, num_updates_per_batch=10,
    rollout_transitions=2048, minibatch_transitions=64, reward_scaling=1.0, normalize_observations=False,
    learning_rate_schedule="constant",
    hidden=(64, 64), activation="tanh", distribution="normal", init="sb3", forward_bias=0.0, aim_gain=0.0,
    env={},
)
# The default: what reached the highest success in 300k steps on this
# machine (benchmarks/bench_train.py). Beyond the paper: a timeout is a
# failure (-100, terminal, the elapsed-time fraction is in the observation),
# potential-based lateral shaping (c = 2 per m, policy-invariant), the policy
# starts with a forward-biased mean action (the course lies along +x), Brax's
# running observation normalisation, 8 minibatches of num_envs/8 envs x 5
# steps, 5 passes, the learning rate falling linearly from 1e-3 to 0 over the
# run, and a residual policy around proportional steering at the predicted
# crossing point (aim_gain, networks.py). See README, "Making the course learnable".
FAST = dict(
    learning_rate=1e-3, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=0.0,
    normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5, num_updates_per_batch=5,
    unroll_length=5, num_minibatches=8, reward_scaling=1.0, normalize_observations=True,
    learning_rate_schedule="linear",
    hidden=(64, 64), activation="tanh", distribution="tanh_normal", init="lecun", forward_bias=0.55, aim_gain=20.0,
    env=dict(penalty_timeout=-100.0, shaping_lateral=2.0, shaping_gamma=0.99),
)
PRESETS = {"paper": PAPER, "fast": FAST}


class ConfigError(ValueError):
    """A training setting that cannot work, with a one-line message saying what to change."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_envs: int = 1024
    timesteps: int = 300_000
    seed: int = 0
    obs_mode: str = "imm"
    preset: str = "fast"
    devices: int = 1
    num_epochs: int = 10  # about this many checkpoints / progress updates (see plan_epochs)
    eval_episodes: int = 1024
    snapshots: int = 4
    overrides: dict = dataclasses.field(default_factory=dict)  # preset fields to replace (env: merged)
    tensorboard: bool = False  # also write TensorBoard scalars to <run>/tensorboard/

    def resolved(self) -> dict[str, Any]:
        """The preset's settings with the batch geometry worked out for num_envs,
        checked against what Brax can split."""
        if self.preset not in PRESETS:
            raise ConfigError(f"--preset {self.preset!r} is unknown; use one of {', '.join(PRESETS)}")
        if self.obs_mode not in OBS_MODES:
            raise ConfigError(f"--obs-mode {self.obs_mode!r} is unknown; use one of {', '.join(OBS_MODES)}")
        if self.num_envs < 1:
            raise ConfigError(f"--num-envs must be a positive integer, got {self.num_envs}")
        if self.timesteps < 1:
            raise ConfigError(f"--timesteps must be a positive integer, got {self.timesteps}")
        if self.devices < 1:
            raise ConfigError(f"--devices must be a positive integer, got {self.devices}")
        if self.num_envs % self.devices:
            raise ConfigError(f"--num-envs {self.num_envs} must be a multiple of --devices {self.devices}")
        if self.num_epochs < 1 or self.eval_episodes < 1 or self.snapshots < 0:
            raise ConfigError("num_epochs and eval_episodes must be >= 1 and snapshots >= 0")
        p = {k: v for k, v in PRESETS[self.preset].items()}
        unknown = set(self.overrides) - set(p) - {"unroll_length", "num_minibatches", "batch_size"}
        if unknown:
            raise ConfigError(f"unknown preset settings {sorted(unknown)}; known: {sorted(p)}")
        for k, v in self.overrides.items():
            p[k] = {**p.get("env", {}), **v} if k == "env" else v
        if self.overrides.get("env"):
            try:
                EnvParams(**p["env"]).validate()
            except (TypeError, ValueError) as err:
                raise ConfigError(str(err)) from None
        n = self.num_envs
        if "rollout_transitions" in p:  # paper: n_steps-based geometry
            unroll = max(1, p.pop("rollout_transitions") // n)
            per_mb = p.pop("minibatch_transitions")
            if per_mb % unroll:
                raise ConfigError(f"--num-envs {n} gives {unroll}-step rollouts, which do not divide the paper "
                                  f"preset's {per_mb}-transition minibatches; use a power of two")
            batch = per_mb // unroll
            if n % batch:
                raise ConfigError(f"--num-envs {n} cannot be split into minibatches of {batch} envs; "
                                  "use a power of two")
            p.update(unroll_length=unroll, batch_size=batch, num_minibatches=n // batch)
        else:
            mb = p["num_minibatches"]
            if n % mb:
                raise ConfigError(f"--num-envs {n} cannot be split into the {self.preset} preset's {mb} "
                                  f"minibatches; use a multiple of {mb}")
            p["batch_size"] = n // mb
        if (p["batch_size"] * p["num_minibatches"]) % n:
            raise ConfigError(f"--num-envs {n} does not split into Brax's batches")
        rows_per_device = (n // self.devices) * (p["batch_size"] * p["num_minibatches"] // n)
        if rows_per_device % p["num_minibatches"]:
            raise ConfigError(f"--num-envs {n} on {self.devices} devices gives {n // self.devices} envs per device, "
                              f"which do not split into {p['num_minibatches']} minibatches; use a multiple of "
                              f"{p['num_minibatches'] * self.devices}")
        try:
            PPOSettings.from_spec(p)  # the PPO settings check themselves (the learning-rate schedule)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        return p


def evaluate_params(evaluator, params, env_params: EnvParams, key: jax.Array, num_episodes: int) -> dict:
    """``summarize`` over ``num_episodes`` fresh episodes, run as chunks of the
    evaluator's batch (rounded up to whole chunks), each chunk with its own key."""
    return collect_evaluation(dispatch_evaluation(evaluator, params, env_params, key, num_episodes), num_episodes)


def dispatch_evaluation(evaluator, params, env_params: EnvParams, key: jax.Array, num_episodes: int) -> list:
    """``evaluate_params``'s chunks, queued on the device (not waited for)."""
    chunks = [evaluator(params, env_params, jax.random.fold_in(key, 0))]
    size = int(np.shape(chunks[0]["success"])[0])
    chunks += [evaluator(params, env_params, jax.random.fold_in(key, k)) for k in range(1, -(-num_episodes // size))]
    return chunks


def collect_evaluation(chunks: list, num_episodes: int) -> dict:
    """Waits for ``dispatch_evaluation``'s chunks and summarises the first ``num_episodes`` episodes."""
    from dronegates_jax.evaluation import summarize

    merged = {n: np.concatenate([np.asarray(c[n]) for c in chunks])[:max(num_episodes, 1)] for n in chunks[0]}
    return summarize(merged)


def make_evaluator(spec: dict[str, Any], num_episodes: int, horizon: int, programs: ProgramCache | None = None,
                   env_params: EnvParams | None = None, compiler_options: dict[str, Any] | None = None):
    """(params, env_params, key) -> per-episode results of ``num_episodes`` fresh
    episodes (see evaluation.rollout), compiled once, at the first call, for
    that call's shapes (a LazyProgram: later calls must match them); through
    ``programs`` when given, so a later run loads it instead of tracing it (its
    file is told apart by ``env_params``, the values it will be called with),
    with XLA's ``compiler_options``."""
    from dronegates_jax.evaluation import rollout

    apply = make_apply_fn(spec)

    @jax.jit
    def run(params, env_params, key):
        return rollout(functools.partial(apply, params), env_params, key, num_episodes, horizon, pred_error=False)

    return LazyProgram(programs or ProgramCache(None), "evaluator", run,
                       {"spec": _jsonable(spec), "episodes": num_episodes, "horizon": horizon,
                        "env_params": env_params_to_json(env_params) if env_params is not None else None},
                       prefetch=True, compiler_options=compiler_options)


def _jsonable(spec: dict[str, Any]) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.items()}


# --- compilation cache and timing -------------------------------------------------------

# XLA:CPU options for train()'s programs that step the envs (initialisation,
# reset, PPO's collect step, the evaluator): at backend optimisation level 1
# with the classic loop emitters XLA compiles them in about half the CPU time
# and their runs take up to ~1.1-1.3x as long, a few milliseconds a call. The
# reset and collect programs then round some of the env's results differently
# from XLA's defaults (init and the evaluator do not): a different, equally
# valid trained policy. PPO's learn step keeps XLA's defaults: its SGD passes
# are most of a run's time (~80 ms a training step, ~1.1x under these options;
# benchmarks/bench_compile.py measures each program under both). Not for other backends, and not
# process-wide (XLA_FLAGS): a user's own programs keep XLA's defaults.
CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": False}


def compiler_options() -> dict[str, Any] | None:
    """The XLA options train() compiles with on this backend (None: XLA's defaults)."""
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None


DEFAULT_CACHE = Path.home() / ".cache" / "dronegates_jax" / "xla"
PROGRAM_DIR = "programs"  # ProgramCache's executables, inside the compilation cache directory


def enable_compile_cache(path: str | Path | None = None) -> Path | None:
    """Turns on JAX's persistent compilation cache (a second run of the same
    shapes loads instead of compiling). ``path`` None uses $DRONEGATES_JAX_CACHE
    or ~/.cache/dronegates_jax/xla; the value "off" disables it. train() keeps
    its program cache in <cache>/programs (none when "off")."""
    import os

    choice = str(path) if path is not None else os.environ.get("DRONEGATES_JAX_CACHE", str(DEFAULT_CACHE))
    if choice.lower() in ("off", "none", "0", ""):
        return None
    cache = Path(choice).expanduser()
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    # Everything, even sub-second programs: Brax's setup runs dozens of small
    # jitted helpers whose compiles add up to seconds.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


class CompileTimer:
    """Sums the seconds JAX spends compiling (XLA backend compile events)."""

    def __init__(self):
        self.seconds = 0.0
        from jax import monitoring

        monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, event: str, duration: float, **_):
        if event.endswith("backend_compile_duration"):
            self.seconds += duration


# --- training ----------------------------------------------------------------------------


@dataclasses.dataclass
class Progress:
    """What a progress callback receives: env steps done, of total planned."""

    env_steps: int
    total_steps: int
    wall_seconds: float
    metrics: dict[str, float]


def _env_params(config: TrainConfig, spec: dict[str, Any]) -> EnvParams:
    return EnvParams(obs_mode=config.obs_mode, **spec.get("env", {})).validate()


def plan_epochs(config: TrainConfig, spec: dict[str, Any]) -> tuple[int, int]:
    """(epochs, training steps per epoch) for ``config.timesteps``. As Brax's
    ppo.train does with num_evals, the timesteps are rounded up to a whole
    number of training steps in each epoch; the epoch count is the one nearest
    ``config.num_epochs`` whose overshoot stays within 2 % (plus one training
    step), else the one that overshoots least."""
    per_step = PPOSettings.from_spec(spec).env_steps_per_training_step

    def per_epoch(epochs):
        return math.ceil(config.timesteps / (epochs * per_step))

    slack = 1.02 * config.timesteps + per_step  # overshoot we accept to keep the epochs asked for
    candidates = range(max(1, (config.num_epochs + 1) // 2 - 1), 2 * config.num_epochs + 2)
    best = min(candidates, key=lambda e: (e * per_epoch(e) * per_step > slack, abs(e - config.num_epochs),
                                          e * per_epoch(e)))
    return best, per_epoch(best)


def make_loop(spec: dict[str, Any], env, num_envs: int, devices: int, training_steps_per_epoch: int,
              anneal_env_steps: int, **kwargs) -> PPOLoop:
    """The PPO loop train() runs for the resolved preset ``spec`` over ``env``
    (a DroneGatesEnv; vmapped and auto-reset here); ``kwargs`` are PPOLoop's
    (programs, description, compiler_options)."""
    from dronegates_jax.brax_env import wrap_for_training

    return PPOLoop(wrap_for_training(env, episode_length=env.episode_length), PPOSettings.from_spec(spec),
                   network_factory(spec), num_envs, devices, training_steps_per_epoch,
                   anneal_env_steps=anneal_env_steps, **kwargs)


@dataclasses.dataclass(frozen=True)
class TrainResult:
    summary: dict[str, Any]  # also in summary.json
    params: Any  # (normaliser, policy, value), as in policy.msgpack
    spec: dict[str, Any]  # the resolved preset
    env_params: EnvParams


def train(config: TrainConfig, out: str | Path, progress: Callable[[Progress], None] | None = None,
          compile_cache: str | Path | None = None, resume: "Resume | None" = None) -> TrainResult:
    """Trains a policy with Brax PPO and writes the run folder ``out``.

    With ``resume`` (see ``resume_point``) it continues that run in its own
    folder from its trainer_state.msgpack: optimiser moments, parameters,
    normaliser, env-step count, the envs mid-episode and the key are restored,
    so finishing the rest of the plan gives the run an uninterrupted one would
    have given (a test checks this bit for bit). Metrics are appended and the
    continuation is recorded in config.json and summary.json.

    On KeyboardInterrupt the last epoch's checkpoint stays loadable,
    summary.json records the interruption, and the KeyboardInterrupt is
    re-raised."""
    from dronegates_jax.brax_env import DroneGatesEnv

    t_start = time.perf_counter()
    spec = config.resolved()
    if config.devices > jax.local_device_count():
        raise ConfigError(f"--devices {config.devices} asks for more devices than the {jax.local_device_count()} "
                          "available; use at most that many")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = enable_compile_cache(compile_cache)
    programs = ProgramCache(cache / PROGRAM_DIR if cache else None)
    options = compiler_options()
    timer = CompileTimer()
    env_params = _env_params(config, spec)
    env = DroneGatesEnv(env_params)
    settings = PPOSettings.from_spec(spec)
    epochs, per_epoch = plan_epochs(config, spec)
    per_step = settings.env_steps_per_training_step
    if (resume and resume.steps_per_epoch and config.timesteps % (resume.steps_per_epoch * per_step) == 0
            and config.timesteps // (resume.steps_per_epoch * per_step) <= config.num_epochs):
        # the rest of the run's plan (whole epochs of it): keep its epoch length:
        # the key splits once per epoch, so the continuation then runs (and
        # checkpoints) what an uninterrupted run would have
        per_epoch = resume.steps_per_epoch
        epochs = config.timesteps // (per_epoch * per_step)
    planned = epochs * per_epoch * per_step
    start = resume.env_steps if resume else 0
    total = start + planned
    continuations = list(resume.config.get("continuations", [])) if resume else []
    # The loop and its first state come before anything is written, so a
    # trainer state that does not fit leaves the run folder as it was.
    # A linear learning rate reaches 0 at the end of the plan: the run's total
    # for a fresh run or a trainer-state resume (the optimiser's step count
    # travels), the added steps for a parameters-only resume (a fresh count).
    anneal = planned if resume and not resume.trainer_state else total
    loop = make_loop(spec, env, config.num_envs, config.devices, per_epoch, anneal, programs=programs,
                     description={"spec": _jsonable(spec), "env_params": env_params_to_json(env_params)},
                     compiler_options=options)
    init_seed = config.seed
    if resume and resume.trainer_state:
        try:
            loop_state = loop.from_bytes(resume.trainer_state, loop.init(config.seed))
        except ValueError as err:
            raise RunError(f"{out / TRAINER_FILE}: {err}") from None
    else:  # a fresh run, or a run from before trainer_state.msgpack: parameters only
        init_seed = config.seed + 1000 * len(continuations)  # new envs and keys for a continuation
        loop_state = loop.init(init_seed, restore_params=resume.params if resume else None, env_steps=start)
    if resume:
        continuations.append({"from_env_steps": start, "added_env_steps": planned, "seed": init_seed,
                              "optimizer_state": "restored" if resume.trainer_state else
                              f"reinitialised (no {TRAINER_FILE} in the run)"})
    write_json(out / CONFIG_FILE, {
        "train": dataclasses.asdict(config), "spec": _jsonable(spec),
        "env_params": env_params_to_json(env_params), "planned_env_steps": total,
        "training_steps_per_epoch": per_epoch,
        "continuations": continuations, "versions": _versions(),
        "compile_cache": str(cache) if cache else None,
    })
    writer = None
    if config.tensorboard:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))

    rows: list[dict[str, float]] = list(resume.rows) if resume else []
    state = {"snap_steps": [s for s in _snapshot_steps(total, config.snapshots) if s > start],
             "checkpoint_step": None, "writing": False}
    horizon = int(env_params.max_steps)
    # Progress comes from fresh evaluation episodes at every epoch boundary
    # (not from Brax's per-step training-metrics callback: a host callback
    # makes the training program uncacheable and syncs the host every step).
    probe = make_evaluator(spec, PROBE_EPISODES, horizon, programs, env_params, options)
    probe_key = jax.random.PRNGKey(20_000 + config.seed)

    def checkpoint(host_state, probe_result, wall):
        """Writes the checkpoint of ``host_state`` (a host copy of a LoopState,
        whose epoch ended ``wall`` seconds into the run) while later epochs
        run; ``probe_result`` is its evaluation, dispatched."""
        step = loop.env_steps(host_state)
        params = loop.params(host_state)
        res = {k: np.asarray(v) for k, v in probe_result.items()}  # waits for the probe first: then only writes
        data = params_to_bytes(params)
        atomic_write_bytes(out / POLICY_FILE, data)
        while state["snap_steps"] and step >= state["snap_steps"][0]:
            state["snap_steps"].pop(0)
            atomic_write_bytes(out / SNAPSHOT_DIR / f"step_{step:09d}.msgpack", data)
        row = {"env_steps": step, "wall_seconds": round(wall, 3),
               "episode_reward": float(res["return"].mean()), "episode_reward_std": float(res["return"].std()),
               "episode_length": float(res["length"].mean()), "episode_length_std": float(res["length"].std()),
               "success_rate": float(res["success"].mean()), "gates_passed": float(res["gates_passed"].mean()),
               "steps_per_s": round((step - start) / wall, 1)}
        rows.append(row)
        _write_metrics(out / METRICS_FILE, rows)
        # last: a resume starts from this state, so every step it counts has its metrics row
        atomic_write_bytes(out / TRAINER_FILE, loop.to_bytes(host_state))
        state["checkpoint_step"] = step
        if writer is not None:
            for name in ("episode_reward", "episode_length", "success_rate", "gates_passed", "steps_per_s"):
                writer.add_scalar(f"eval/{name}", row[name], step)
            writer.flush()
        if progress is not None:
            progress(Progress(step, total, wall, row))

    interrupted = False
    # JAX dispatches asynchronously: each epoch is queued before the previous
    # one's checkpoint is written and its probe episodes run beside it (the
    # epoch donates its input, so the checkpoint works from a host copy). The
    # evaluator is traced in a thread beside XLA's compile of collect and
    # compiled (or loaded) there while the first epochs run; their checkpoints
    # wait in ``pending`` until it is ready.
    pending: list[tuple[Any, float]] = []  # (host copy of a LoopState, seconds into the run when its epoch ended)

    def write_pending(wait: bool) -> None:
        """The pending epochs' checkpoints, in order, once the evaluator is
        ready (``wait``: waiting for it)."""
        if pending and (wait or probe.ready):
            state["writing"] = True
            results = [probe(loop.params(h), env_params, probe_key) for h, _ in pending]  # all queued first
            for result in results:
                host_state, wall = pending.pop(0)
                checkpoint(host_state, result, wall)
            state["writing"] = False

    try:
        # copies, not views of the device buffers the epoch is given
        first_params = jax.tree.map(np.array, loop.params(loop_state))

        epoch_compiled, stopped = threading.Event(), []

        def after_epoch_programs():
            epoch_compiled.wait()
            if stopped:  # the run ended before its first epoch: no evaluator to compile
                raise _Stopped()

        def prepare_probe():
            probe.prepare_in_background(first_params, env_params, probe_key, before_compile=after_epoch_programs)

        # A cold run traces the evaluator beside XLA's compile of the epoch's
        # first program (tracing is Python on one core, the compile leaves part
        # of the second), then compiles it once the epoch's programs are
        # compiled, while the first epochs run.
        try:
            loop.prepare(loop_state, before_compile=prepare_probe)
            loop_state, _ = loop.epoch(loop_state)
        except BaseException:
            stopped.append(True)
            raise
        finally:
            epoch_compiled.set()
        prepare_probe()  # when the epoch's programs were loaded instead (a no-op otherwise)
        from dronegates_jax import plots  # noqa: F401  (imported while the first epoch runs)

        for k in range(epochs):
            host_state = jax.device_get(loop_state)  # waits for epoch k
            pending.append((host_state, time.perf_counter() - t_start))
            if k + 1 < epochs:
                loop_state, _ = loop.epoch(loop_state)
            write_pending(wait=k + 1 == epochs)
        params = loop.params(host_state)
    except KeyboardInterrupt:
        interrupted = True
        # Ctrl-C while checkpoints are written stops there; otherwise the
        # epochs already run are kept (their checkpoints wait for the evaluator, seconds)
        if not state["writing"]:
            try:
                write_pending(wait=True)
            except KeyboardInterrupt:
                pass
    train_seconds = time.perf_counter() - t_start
    _write_metrics(out / METRICS_FILE, rows)
    if writer is not None:
        writer.close()
    summary: dict[str, Any] = {"interrupted": interrupted, "env_steps": state["checkpoint_step"] or start,
                               "planned_env_steps": total, "train_seconds": round(train_seconds, 2),
                               "compile_seconds": round(timer.seconds, 2), "continuations": continuations}
    if not interrupted:
        # Fresh episodes through the core env at the trained speeds, never seen
        # in training, in chunks of the probe's shape (one program), queued to
        # run while the training curve is drawn.
        t_eval = time.perf_counter()
        pending = dispatch_evaluation(probe, params, env_params, jax.random.PRNGKey(10_000 + config.seed),
                                      config.eval_episodes)
        eval_seconds = time.perf_counter() - t_eval
    if rows:
        from dronegates_jax import plots

        plots.training_curve(rows, out / "training_curve.png")
    if interrupted:
        summary["wall_seconds"] = round(time.perf_counter() - t_start, 2)
        write_json(out / SUMMARY_FILE, summary)
        raise KeyboardInterrupt
    summary["env_steps"] = total
    t_eval = time.perf_counter()
    summary.update(collect_evaluation(pending, config.eval_episodes))
    summary["eval_seconds"] = round(eval_seconds + time.perf_counter() - t_eval, 2)  # less the curve drawn between
    summary["steps_per_s"] = round(planned / max(train_seconds, 1e-9))
    summary["compile_seconds"] = round(timer.seconds, 2)
    # the init, reset, collect, learn and evaluator programs: loaded from the program cache or compiled
    summary["programs"] = {"loaded": programs.hits, "compiled": programs.misses}
    summary["peak_rss_mb"] = _peak_rss_mb()
    summary["wall_seconds"] = round(time.perf_counter() - t_start, 2)
    write_json(out / SUMMARY_FILE, summary)
    return TrainResult(summary=summary, params=params, spec=spec, env_params=env_params)


class _Stopped(Exception):
    """A background compile given up: the run it was for has stopped."""


@dataclasses.dataclass(frozen=True)
class Resume:
    """Where a run stopped: its config, parameters, env steps, metrics rows and,
    where the run has one, its trainer_state.msgpack (bytes) and epoch length
    (training steps per epoch)."""

    config: dict[str, Any]
    params: Any
    env_steps: int
    rows: list[dict[str, float]]
    trainer_state: bytes | None = None
    steps_per_epoch: int | None = None


def resume_point(path: str | Path) -> tuple[TrainConfig, Resume]:
    """The TrainConfig and checkpoint to continue the run in ``path`` (raises RunError).
    The env-step count is the trainer state's own where there is one (the
    checkpoint the continuation starts from), else the summary's or the last
    metrics row's."""
    run = load_run(path)
    try:
        config = TrainConfig(**run.config["train"])
    except (KeyError, TypeError) as err:
        raise RunError(f"{Path(path) / CONFIG_FILE} has no usable training settings ({err}); it cannot be resumed")
    metrics = Path(path) / METRICS_FILE
    rows = read_float_csv(metrics) if metrics.is_file() else []
    trainer_file = Path(path) / TRAINER_FILE
    trainer_state = trainer_file.read_bytes() if trainer_file.is_file() else None
    if trainer_state is not None:
        steps = _trainer_env_steps(trainer_state, trainer_file)
    else:
        steps = int((run.summary or {}).get("env_steps") or (rows[-1]["env_steps"] if rows else 0))
    if steps <= 0:
        raise RunError(f"{path} has no completed epoch to resume from; start a new run")
    rows = [r for r in rows if r["env_steps"] <= steps]
    per_epoch = run.config.get("training_steps_per_epoch")
    return config, Resume(config=run.config, params=run.params, env_steps=steps, rows=rows,
                          trainer_state=trainer_state, steps_per_epoch=int(per_epoch) if per_epoch else None)


def _trainer_env_steps(data: bytes, where: Path) -> int:
    try:
        count = serialization.msgpack_restore(data)["training"]["env_steps"]
        return (int(count["hi"]) << 32) | int(count["lo"])
    except Exception as err:  # msgpack raises several types for bad bytes
        raise RunError(f"{where} is not a readable trainer state ({type(err).__name__}); "
                       "delete it to resume from policy.msgpack alone") from None


def _snapshot_steps(total: int, n: int) -> list[int]:
    return [int(total * (i + 1) / (n + 1)) for i in range(n)]


def _write_metrics(path: Path, rows: list[dict[str, float]]) -> None:
    cols = ["env_steps", "wall_seconds", "episode_reward", "episode_reward_std", "episode_length",
            "episode_length_std", "success_rate", "gates_passed", "steps_per_s"]
    lines = [",".join(cols)] + [",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                                for r in rows]
    from dronegates_jax.io import atomic_write_text

    atomic_write_text(path, "\n".join(lines) + "\n")


def _peak_rss_mb() -> float:
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)  # KiB on Linux


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(name) for name in ("jax", "jaxlib", "brax", "flax", "optax")}
