"""PPO's training loop, assembled from Brax's own pieces, with its whole state exposed.

``brax.training.agents.ppo.train`` runs the loop internally and returns only
(normaliser, policy, value): the optimiser's moments, the environments' states
and the random key stay inside, so a run cannot be checkpointed and continued
where it stopped. ``PPOLoop`` is the same loop, built from the same Brax parts
(``ppo.losses.compute_ppo_loss``, ``gradients.loss_and_pgrad``,
``acting.generate_unroll``, ``running_statistics``, the same optax chain, the
same key splits and the same ``pmap``), stepped one epoch at a time by the
caller, with a ``LoopState`` that holds everything. For the same settings it
gives Brax's parameters (tests/test_ppo_loop.py checks this against
``ppo.train``), and a run restored from a saved ``LoopState`` continues
exactly as if it had never stopped.

This module holds the loop (the first state, the rollout, the epoch, the
compiled programs); ppo_settings.py, ppo_state.py, ppo_rollout.py and
ppo_loss.py / ppo_update.py its parts, whose names it re-exports.

Shapes: ``D`` local devices, ``N`` envs in all (``N / D`` per device; with
``P`` processes (jax.distributed), as in ppo.train, ``N / (D * P)`` per device:
each process steps ``N / P`` envs from keys folded with its index, and the
pmap's ``pmean`` of the gradients and ``psum`` of the normaliser span every
process's devices). ``LoopState.training`` and ``LoopState.env_state`` carry a
leading device axis ``D``; ``LoopState.key`` is the host-side key of the next
epoch. A trainer state on disk (``to_bytes``) holds every process's envs and
key (``host_state`` gathers them): (P * D, ...) and, with several processes, (P, 2).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dronegates_jax._brax import envs, ppo_losses, ppo_networks, running_statistics, specs, types
from dronegates_jax.runtime.program_cache import LazyProgram, ProgramCache
from dronegates_jax.training.ppo_rollout import CourseSchedule, collect_step
from dronegates_jax.training.ppo_settings import AXIS, LEARNING_RATE_SCHEDULES, PPOSettings, check_loop
from dronegates_jax.training.ppo_state import (LoopState, TrainingState, gather_processes, state_from_bytes,
                                               state_to_bytes, unreplicate)
from dronegates_jax.training.ppo_loss import make_loss_and_grad, make_loss_fn
from dronegates_jax.training.ppo_update import learn_step, make_optimizer

__all__ = ["AXIS", "LEARNING_RATE_SCHEDULES", "LoopOptions", "LoopState", "PPOLoop", "PPOSettings", "TrainingState"]


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """What a PPOLoop may be given beyond its settings and layout, by name.

    anneal_env_steps: the run's planned env steps; a linear learning rate
        falls from ``learning_rate`` to 0 over them and stays 0 beyond.
    course_schedule: a curriculum (curriculum.py), the env-step count (a
        float32 scalar) -> course values; each rollout starts by writing them
        into every env's ``info["course"]`` (the env's reset must create it).
    programs: a ProgramCache that the initialisation, the reset, collect and
        learn are compiled through at their first call, so a later process
        with the same settings loads them instead of tracing them.
    description: with ``programs``, what the env and the network factory bake
        in (JSON-able: the preset and env parameters); the loop adds its own.
    compiler_options: XLA's, for the compiles of the initialisation, the reset
        and collect (the programs that step the envs, where XLA's compile is
        most of the cost); learn, where most of the run time goes, keeps
        XLA's defaults."""

    anneal_env_steps: int | None = None
    course_schedule: CourseSchedule | None = None
    programs: ProgramCache | None = None
    description: dict[str, Any] | None = None
    compiler_options: dict[str, Any] | None = None


class PPOLoop:
    """Brax's PPO over a wrapped (auto-resetting, vectorised) Brax env.

    ``init(seed)`` builds the first LoopState exactly as ``ppo.train`` does;
    ``epoch(state)`` runs ``training_steps_per_epoch`` training steps (one
    rollout of N x unroll_length x (batch_size * num_minibatches / N) steps and
    ``num_updates_per_batch`` passes of minibatch SGD each) and returns the next
    LoopState and the epoch's mean loss metrics. A training step is two
    compiled programs, ``collect`` (the rollout and the normaliser update) and
    ``learn`` (the SGD passes), the same bits as Brax's one program under the
    same XLA options; one compile of each serves every epoch, whatever its
    length. ``options`` are LoopOptions' fields, by name. Raises ValueError
    (one line) for a layout or options the settings cannot run with."""

    def __init__(self, env: envs.Env, settings: PPOSettings, network_factory: Callable, num_envs: int,
                 devices: int, training_steps_per_epoch: int, **options):
        self.options = o = LoopOptions(**options)
        s = settings
        self.processes, self.process_index = jax.process_count(), jax.process_index()
        check_loop(s, num_envs, devices, self.processes, o.anneal_env_steps)
        self.env, self.settings, self.num_envs, self.devices = env, s, num_envs, devices
        self.course_schedule = o.course_schedule
        self.training_steps_per_epoch = int(training_steps_per_epoch)
        self.env_steps_per_epoch = self.training_steps_per_epoch * s.env_steps_per_training_step
        self.obs_size = int(env.observation_size)
        normalize = running_statistics.normalize if s.normalize_observations else (lambda x, y: x)
        self.network = network_factory((self.obs_size,), env.action_size, preprocess_observations_fn=normalize)
        self.make_policy = ppo_networks.make_inference_fn(self.network)
        self.optimizer = make_optimizer(s, o.anneal_env_steps)
        self._loss_fn = make_loss_fn(s, self.network)  # (params, normalizer, data, key) -> (loss, metrics)
        self._loss_and_grad = make_loss_and_grad(self._loss_fn, self.processes)
        self._build_programs()

    def _build_programs(self) -> None:
        """The loop's compiled programs: pmapped (jitted for the first keys and
        parameters) and, with a ProgramCache (or compiler options), compiled
        through the cache at their first call."""
        self._reset = jax.pmap(self.env.reset, axis_name=AXIS)
        # One identity pass through pmap lays every leaf out on the devices as
        # collect's and learn's own outputs are (device_put_replicated's layout
        # differs), so their first programs serve every training step instead
        # of the second being traced and compiled again.
        self._reshard = jax.pmap(lambda tree: tree, axis_name=AXIS)
        # A training step is two programs: ``collect`` steps the envs (most of
        # the compile: the env step with its reset inside), ``learn`` runs the
        # SGD passes (most of the run time). ``compiler_options`` are not used
        # for learn, so the learning step keeps XLA's fastest code.
        self._collect = jax.pmap(self._collect_step, axis_name=AXIS, donate_argnums=(1,))
        self._learn = jax.pmap(self._learn_step, axis_name=AXIS, donate_argnums=(0,))
        # pmapped, not jitted: with several processes a jit cannot take pmap's outputs (jax 0.9.2)
        self._mean = jax.pmap(_mean_metrics, axis_name=AXIS)
        self._first = jax.jit(self._first_keys_and_params)
        o = self.options
        programs, description, compiler_options = o.programs, o.description, o.compiler_options
        if self.processes > 1:
            # Compiled ahead of time, a pmap over several processes wants the
            # global shapes and the stored executable every process's devices:
            # dispatched as a plain pmap instead (JAX's persistent cache still
            # serves it; process 0 writes its entries), under XLA's defaults.
            programs = compiler_options = None
        if programs is None and compiler_options is not None:
            programs, description = ProgramCache(None), description or {}
        if programs is None:
            return
        if description is None:
            raise ValueError("a ProgramCache needs a description of the env and the network")
        described = {**description, "loop": {**dataclasses.asdict(self.settings), "num_envs": self.num_envs,
                                             "devices": self.devices, "anneal_env_steps": o.anneal_env_steps}}
        self._first = LazyProgram(programs, "init", self._first, described, compiler_options=compiler_options)
        self._reset = LazyProgram(programs, "reset", self._reset, described, compiler_options=compiler_options)
        # the largest programs load in the background while init and reset run
        self._collect = LazyProgram(programs, "collect", self._collect, described, prefetch=True,
                                    compiler_options=compiler_options)
        self._learn = LazyProgram(programs, "learn", self._learn, described, prefetch=True)

    # -- the state ------------------------------------------------------------------

    def init(self, seed: int, restore_params: Any = None, env_steps: int = 0) -> LoopState:
        """The first LoopState for ``seed`` (Brax's key splits); ``restore_params``
        (normaliser, policy, value) replaces the initial parameters as Brax's
        ``restore_params`` does (the optimiser starts fresh), and the env-step
        count starts at ``env_steps`` (it does not enter the PPO maths)."""
        key_envs, local_key, params, optimizer_state, normalizer = self._first(jax.random.PRNGKey(seed))
        env_state = self._reset(key_envs)
        training = TrainingState(optimizer_state=optimizer_state, params=params, normalizer_params=normalizer,
                                 env_steps=types.UInt64(hi=env_steps >> 32, lo=env_steps & 0xFFFFFFFF))
        if restore_params is not None:
            training = training.replace(normalizer_params=restore_params[0], params=training.params.replace(
                policy=restore_params[1], value=restore_params[2]))
        return LoopState(training=self._replicate(training), env_state=env_state, key=local_key)

    def _first_keys_and_params(self, key: jax.Array):
        """Brax's key splits for the (2,) key of a seed, then the envs' reset keys
        (D, N/D, 2), the next epoch's key, the initial networks, optimiser state
        and normaliser; one jitted program instead of dozens of eager ops."""
        global_key, local_key = jax.random.split(key)
        local_key, key_env, _eval_key = jax.random.split(self._process_key(local_key), 3)
        key_policy, key_value = jax.random.split(global_key)
        key_envs = self._env_keys(key_env)
        params = ppo_losses.PPONetworkParams(policy=self.network.policy_network.init(key_policy),
                                             value=self.network.value_network.init(key_value))
        normalizer = running_statistics.init_state(specs.Array((self.obs_size,), jnp.dtype("float32")))
        return key_envs, local_key, params, self.optimizer.init(params), normalizer

    def _process_key(self, key: jax.Array) -> jax.Array:
        """This process's own key (ppo.train folds in the process index)."""
        return jax.random.fold_in(key, self.process_index)

    def _env_keys(self, key_env: jax.Array) -> jax.Array:
        """The reset keys of this process's envs, (D, N / (D * P), 2): as
        ppo.train, each process steps num_envs / process_count of them."""
        return jax.random.split(key_env, self.num_envs // self.processes).reshape(self.devices, -1, *key_env.shape)

    def _replicate(self, tree):
        """One copy per device, laid out as the epoch's own outputs are."""
        stacked = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (self.devices, *np.shape(x))), tree)
        return self._reshard(stacked)

    @staticmethod
    def params(state: LoopState):
        """(normaliser, policy, value) of device 0, as ppo.train returns them
        (host arrays; ``state`` may also be a ``jax.device_get`` copy)."""
        t = unreplicate(state.training)
        return t.normalizer_params, t.params.policy, t.params.value

    @staticmethod
    def optimizer_state(state: LoopState):
        """The optax state of device 0: clip, then Adam's count, mu and nu, then the
        learning rate's (empty when constant, the schedule's step count when linear)."""
        return unreplicate(state.training).optimizer_state

    @staticmethod
    def env_steps(state: LoopState) -> int:
        return int(unreplicate(state.training).env_steps.to_numpy())

    def host_state(self, state: LoopState) -> LoopState:
        """``state`` copied to the host, as ``to_bytes`` and the checkpoints
        take it: with several processes (a collective: every process calls it)
        the envs of every process along the device axis (P * D, ...) and every
        process's key (P, 2); the training state is this process's (the same
        on every process: the gradients are averaged across all of them)."""
        host = jax.device_get(state)
        return host if self.processes == 1 else gather_processes(host)

    def to_bytes(self, state: LoopState) -> bytes:
        """The whole LoopState as flax msgpack (no pickle): one copy of the
        training state, the env states with their device axis, the key. With
        several processes ``state`` is ``host_state``'s (every process's envs and keys)."""
        return state_to_bytes(state)

    def from_bytes(self, data: bytes, template: LoopState) -> LoopState:
        """Inverse of ``to_bytes``; ``template`` (e.g. ``init(0)``) fixes the
        structure, and every leaf's shape and dtype is checked against it.
        Raises ValueError with a one-line message on any mismatch."""
        training, env_state, key = state_from_bytes(data, template, self.processes, self.process_index,
                                                    self.devices)
        return LoopState(training=self._replicate(training), env_state=self._reshard(env_state),
                         key=jnp.asarray(key))

    # -- one epoch ----------------------------------------------------------------------

    def epoch(self, state: LoopState) -> tuple[LoopState, dict[str, jax.Array]]:
        """``training_steps_per_epoch`` PPO training steps. Donates ``state``.
        Returns as soon as the epoch is dispatched (JAX's asynchronous
        dispatch): the next state and the epoch's mean loss metrics, each (D,)
        (one per device), are device arrays that reading waits for."""
        keys, local_key = self._epoch_keys(state)
        training, env_state, metrics = state.training, state.env_state, []
        for _ in range(self.training_steps_per_epoch):
            env_state, data, normalizer, key_sgd, keys = self._collect(training, env_state, keys)
            training, step_metrics = self._learn(training, data, normalizer, key_sgd)
            metrics.append(step_metrics)
        return LoopState(training=training, env_state=env_state, key=local_key), self._mean(metrics)

    def prepare(self, state: LoopState, before_compile: Callable[[], None] | None = None) -> None:
        """With a ProgramCache: compiles (or loads) the program an epoch from
        ``state`` starts with, without running it. ``before_compile`` is called
        on this thread once that program is traced, just before XLA compiles it
        (not when it is loaded): the caller can start tracing other programs in
        a thread, beside XLA's compile. Without a ProgramCache it does nothing."""
        if isinstance(self._collect, LazyProgram):
            self._collect.prepare(state.training, state.env_state, self._epoch_keys(state)[0],
                                  before_compile=before_compile)

    def _epoch_keys(self, state: LoopState) -> tuple[jax.Array, jax.Array]:
        """Brax's split of the host key: the epoch's device keys (D, 2) and the next epoch's key."""
        epoch_key, local_key = jax.random.split(state.key)
        return jax.random.split(epoch_key, self.devices), local_key

    def _collect_step(self, training: TrainingState, env_state: envs.State, key: jax.Array):
        """A training step's rollout (ppo_rollout.collect_step) of this loop's envs."""
        return collect_step(self.env, self.make_policy, self.settings, self.num_envs, self.course_schedule,
                            training, env_state, key)

    def _learn_step(self, training: TrainingState, data, normalizer, key_sgd: jax.Array):
        """A training step's learning (ppo_update.learn_step) with this loop's
        optimiser and gradients (``_loss_and_grad``, read at each trace)."""
        return learn_step(self.settings, self.optimizer, self._loss_and_grad, training, data, normalizer, key_sgd)


def _mean_metrics(metrics: list[dict[str, jax.Array]]) -> dict[str, jax.Array]:
    """The mean over training steps of each step's metrics (per device, under pmap)."""
    return jax.tree.map(lambda *steps: jnp.mean(jnp.stack(steps), axis=0), *metrics)
