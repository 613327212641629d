"""PPO's training loop, assembled from Brax's own pieces, with its whole state exposed.

``brax.training.agents.ppo.train`` runs the loop internally and returns only
(normaliser, policy, value): the optimiser's moments, the environments' states
and the random key stay inside, so a run cannot be checkpointed and continued
where it stopped. This module is the same loop, built from the same Brax parts
(``ppo.losses.compute_ppo_loss``, ``gradients.loss_and_pgrad``,
``acting.generate_unroll``, ``running_statistics``, the same optax chain, the
same key splits and the same ``pmap``), stepped one epoch at a time by the
caller, with a ``LoopState`` that holds everything. For the same settings it
gives Brax's parameters (tests/test_ppo_loop.py checks this against
``ppo.train``), and a run restored from a saved ``LoopState`` continues
exactly as if it had never stopped.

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
import functools
import numbers
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from dronegates_jax._brax import acting, envs, gradients, ppo_losses, ppo_networks, running_statistics, specs, types
from dronegates_jax.runtime.program_cache import LazyProgram, ProgramCache

AXIS = "i"  # the pmap axis Brax's trainer uses
LEARNING_RATE_SCHEDULES = ("constant", "linear")


@flax.struct.dataclass
class TrainingState:
    """Brax ppo.train's ``TrainingState``, field for field (the same pytree and
    state dict). Defined here because importing Brax's module imports its
    checkpointing (orbax), a quarter of a second of every run."""

    optimizer_state: optax.OptState
    params: ppo_losses.PPONetworkParams
    normalizer_params: running_statistics.RunningStatisticsState
    env_steps: types.UInt64


@flax.struct.dataclass
class LoopState:
    """Everything a PPO run needs to continue: optimiser state, parameters,
    normaliser and env-step count (``training``, a TrainingState, one copy
    per device), the environments mid-episode (``env_state``, (D, N/D, ...))
    and the key of the next epoch (``key``, (2,) uint32, on the host)."""

    training: TrainingState
    env_state: envs.State
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class PPOSettings:
    """Brax ppo.train's hyperparameters (same names and meaning)."""

    learning_rate: float
    discounting: float
    gae_lambda: float
    clipping_epsilon: float
    entropy_cost: float
    normalize_advantage: bool
    max_grad_norm: float | None
    vf_loss_coefficient: float
    reward_scaling: float
    unroll_length: int
    batch_size: int
    num_minibatches: int
    num_updates_per_batch: int
    normalize_observations: bool
    # Beyond ppo.train (which keeps the learning rate constant): "linear"
    # anneals it to 0 over ``PPOLoop(anneal_env_steps=...)`` env steps, as
    # CleanRL's PPO does; the optimiser's own step count drives it.
    learning_rate_schedule: str = "constant"

    def __post_init__(self):
        """One-line ValueErrors for settings Brax's loop cannot run with."""
        if self.learning_rate_schedule not in LEARNING_RATE_SCHEDULES:
            raise ValueError(f"learning_rate_schedule {self.learning_rate_schedule!r} is unknown; use one of "
                             f"{', '.join(LEARNING_RATE_SCHEDULES)}")
        positive, fraction = (lambda v: v > 0, "> 0"), (lambda v: 0 <= v <= 1, "in [0, 1]")
        for name, (ok, allowed) in {"learning_rate": positive, "clipping_epsilon": positive,
                                    "vf_loss_coefficient": positive, "reward_scaling": positive,
                                    "max_grad_norm": positive, "gae_lambda": fraction,
                                    "discounting": (lambda v: 0 < v <= 1, "in (0, 1]"),
                                    "entropy_cost": (lambda v: v >= 0, ">= 0")}.items():
            value = getattr(self, name)
            if not (value is None and name == "max_grad_norm") and not (  # None: no clipping
                    isinstance(value, numbers.Real) and ok(value)):
                raise ValueError(f"{name} must be {allowed}, got {value}")
        for name in ("unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {value}")

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> "PPOSettings":
        return cls(**{f.name: spec[f.name] for f in dataclasses.fields(cls)
                      if f.name in spec or f.default is dataclasses.MISSING})

    @property
    def gradient_steps_per_training_step(self) -> int:
        return self.num_updates_per_batch * self.num_minibatches

    @property
    def env_steps_per_training_step(self) -> int:
        return self.batch_size * self.unroll_length * self.num_minibatches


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
    length.
    With ``settings.learning_rate_schedule == "linear"`` the learning rate falls
    linearly from ``learning_rate`` to 0 at ``anneal_env_steps`` env steps (the
    run's planned length; it stays 0 beyond).

    With ``programs`` (a ProgramCache) the initialisation, the reset, collect
    and learn are compiled through it at their first call, so a later process
    with the same settings loads them instead of tracing them; ``description``
    then says what the env and the network factory bake in (JSON-able: the
    preset and env parameters), the loop adds its own settings.
    ``course_schedule`` (a curriculum, curriculum.py) maps the env-step count
    (a float32 scalar) to course values; each rollout starts by writing them
    into every env's ``info["course"]`` (the env's reset must create that dict).
    ``compiler_options`` (XLA's) are used for the compiles of the
    initialisation, the reset and collect: the programs that step the envs,
    where XLA's compile is most of the cost; learn, where most of the run time
    goes, keeps XLA's defaults."""

    def __init__(self, env: envs.Env, settings: PPOSettings, network_factory: Callable, num_envs: int,
                 devices: int, training_steps_per_epoch: int, anneal_env_steps: int | None = None,
                 programs: ProgramCache | None = None, description: dict[str, Any] | None = None,
                 compiler_options: dict[str, Any] | None = None,
                 course_schedule: Callable[[jax.Array], dict[str, jax.Array]] | None = None):
        s = settings
        self.processes, self.process_index = jax.process_count(), jax.process_index()
        if (s.batch_size * s.num_minibatches) % num_envs or num_envs % (devices * self.processes):
            raise ValueError(f"{num_envs} envs do not split into {s.num_minibatches} minibatches of "
                             f"{s.batch_size} on {devices} devices" +
                             (f" of each of {self.processes} processes" if self.processes > 1 else ""))
        if s.learning_rate_schedule == "linear" and not anneal_env_steps:
            raise ValueError("a linear learning-rate schedule needs anneal_env_steps (the run's planned env steps)")
        self.env, self.settings, self.num_envs, self.devices = env, s, num_envs, devices
        self.course_schedule = course_schedule
        self.training_steps_per_epoch = int(training_steps_per_epoch)
        self.env_steps_per_epoch = self.training_steps_per_epoch * s.env_steps_per_training_step
        self.obs_size = int(env.observation_size)
        normalize = running_statistics.normalize if s.normalize_observations else (lambda x, y: x)
        self.network = network_factory((self.obs_size,), env.action_size, preprocess_observations_fn=normalize)
        self.make_policy = ppo_networks.make_inference_fn(self.network)
        lr = s.learning_rate
        if s.learning_rate_schedule == "linear":
            gradient_steps = -(-int(anneal_env_steps) // s.env_steps_per_training_step) * s.gradient_steps_per_training_step
            lr = optax.linear_schedule(s.learning_rate, 0.0, gradient_steps)
        adam = optax.adam(learning_rate=lr)
        self.optimizer = (optax.chain(optax.clip_by_global_norm(s.max_grad_norm), adam)
                          if s.max_grad_norm is not None else adam)
        loss_fn = functools.partial(
            ppo_losses.compute_ppo_loss, ppo_network=self.network, entropy_cost=s.entropy_cost,
            discounting=s.discounting, reward_scaling=s.reward_scaling, gae_lambda=s.gae_lambda,
            clipping_epsilon=s.clipping_epsilon, normalize_advantage=s.normalize_advantage,
            vf_coefficient=s.vf_loss_coefficient)
        self._loss_fn = loss_fn  # (params, normalizer, data, key) -> (loss, metrics)
        self._loss_and_grad = (gradients.loss_and_pgrad(loss_fn, pmap_axis_name=AXIS, has_aux=True)
                               if self.processes == 1 else _loss_and_flat_pgrad(loss_fn))
        self._reset = jax.pmap(env.reset, axis_name=AXIS)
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
        if self.processes > 1:
            # Compiled ahead of time, a pmap over several processes wants the
            # global shapes and the stored executable every process's devices:
            # dispatched as a plain pmap instead (JAX's persistent cache still
            # serves it; process 0 writes its entries), under XLA's defaults.
            programs = compiler_options = None
        if programs is None and compiler_options is not None:
            programs, description = ProgramCache(None), description or {}
        if programs is not None:
            if description is None:
                raise ValueError("a ProgramCache needs a description of the env and the network")
            described = {**description, "loop": {**dataclasses.asdict(s), "num_envs": num_envs, "devices": devices,
                                                 "anneal_env_steps": anneal_env_steps}}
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
        t = _unreplicate(state.training)
        return t.normalizer_params, t.params.policy, t.params.value

    @staticmethod
    def optimizer_state(state: LoopState):
        """The optax state of device 0: clip, then Adam's count, mu and nu, then the
        learning rate's (empty when constant, the schedule's step count when linear)."""
        return _unreplicate(state.training).optimizer_state

    @staticmethod
    def env_steps(state: LoopState) -> int:
        return int(_unreplicate(state.training).env_steps.to_numpy())

    def host_state(self, state: LoopState) -> LoopState:
        """``state`` copied to the host, as ``to_bytes`` and the checkpoints
        take it: with several processes (a collective: every process calls it)
        the envs of every process along the device axis (P * D, ...) and every
        process's key (P, 2); the training state is this process's (the same
        on every process: the gradients are averaged across all of them)."""
        host = jax.device_get(state)
        if self.processes == 1:
            return host
        from dronegates_jax.runtime.distributed import gather_trees

        every = gather_trees((host.env_state, host.key))
        env_state = jax.tree.map(lambda *parts: np.concatenate(parts), *[e for e, _ in every])
        return host.replace(env_state=env_state, key=np.stack([k for _, k in every]))

    def to_bytes(self, state: LoopState) -> bytes:
        """The whole LoopState as flax msgpack (no pickle): one copy of the
        training state, the env states with their device axis, the key. With
        several processes ``state`` is ``host_state``'s (every process's envs and keys)."""
        host = {"training": _unreplicate(state.training), "env_state": state.env_state, "key": state.key}
        return serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(host)))

    def from_bytes(self, data: bytes, template: LoopState) -> LoopState:
        """Inverse of ``to_bytes``; ``template`` (e.g. ``init(0)``) fixes the
        structure, and every leaf's shape and dtype is checked against it.
        Raises ValueError with a one-line message on any mismatch."""
        try:
            raw = serialization.msgpack_restore(data)
        except Exception as err:  # msgpack raises several types for bad bytes
            raise ValueError(f"not a readable trainer state ({type(err).__name__})") from None
        if not isinstance(raw, dict) or set(raw) != {"training", "env_state", "key"}:
            raise ValueError("not a trainer state (expected training, env_state and key)")
        like = {"training": _unreplicate(template.training), "env_state": template.env_state, "key": template.key}
        if self.processes > 1:  # every process's envs and keys, as host_state holds them
            like = {**jax.device_get(like), "key": np.stack([np.asarray(template.key)] * self.processes)}
            like["env_state"] = jax.tree.map(lambda x: np.concatenate([x] * self.processes), like["env_state"])
        try:
            host = serialization.from_state_dict(jax.device_get(like), raw)
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"the trainer state does not fit this run's settings ({err})") from None
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(host), jax.tree.leaves(like), strict=True):
            if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
                raise ValueError(f"the trainer state's {jax.tree_util.keystr(path)} has shape {np.shape(a)}, "
                                 f"this run needs {np.shape(b)}; it comes from different settings")
        env_state, key = host["env_state"], host["key"]
        if self.processes > 1:  # this process's share
            mine = slice(self.process_index * self.devices, (self.process_index + 1) * self.devices)
            env_state, key = jax.tree.map(lambda x: x[mine], env_state), key[self.process_index]
        return LoopState(training=self._replicate(host["training"]), env_state=self._reshard(env_state),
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
        """A training step's rollout (Brax's key splits): the next env states, the
        transitions (batch_size * num_minibatches / N unrolls per env, as rows of
        unroll_length steps), the normaliser updated with their observations,
        the SGD key and the next step's key. The normaliser is updated here,
        where the transitions are made, as in Brax's one program: XLA then sums
        them in the same order (in learn it rounds differently)."""
        s = self.settings
        key_sgd, key_unroll, new_key = jax.random.split(key, 3)
        if self.course_schedule is not None:
            steps = training.env_steps.hi.astype(jnp.float32) * 2.0**32 + training.env_steps.lo.astype(jnp.float32)
            course = {name: jnp.broadcast_to(value, env_state.info["course"][name].shape)
                      for name, value in self.course_schedule(steps).items()}
            env_state = env_state.replace(info={**env_state.info, "course": course})
        policy = self.make_policy((training.normalizer_params, training.params.policy, training.params.value))

        def unroll(c, _):
            current, k = c
            k, next_k = jax.random.split(k)
            nxt, data = acting.generate_unroll(self.env, current, policy, k, s.unroll_length,
                                               extra_fields=("truncation", "episode_metrics", "episode_done"))
            return (nxt, next_k), data

        (env_state, _), data = jax.lax.scan(unroll, (env_state, key_unroll), (),
                                            length=s.batch_size * s.num_minibatches // self.num_envs)
        # (rollouts, T, envs, ...) -> (rollouts * envs, T, ...): one row per env unroll
        data = jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2), data)
        data = jax.tree.map(lambda x: jnp.reshape(x, (-1,) + x.shape[2:]), data)
        normalizer = running_statistics.update(training.normalizer_params, data.observation, pmap_axis_name=AXIS)
        return env_state, data, normalizer, key_sgd, new_key

    def _learn_step(self, training: TrainingState, data, normalizer, key_sgd: jax.Array):
        """A training step's learning: num_updates_per_batch passes of minibatch
        SGD over ``data`` with the updated ``normalizer``; the next
        TrainingState and the step's mean loss metrics."""
        s = self.settings
        (opt_state, params, _), metrics = jax.lax.scan(
            functools.partial(self._sgd_pass, data=data, normalizer=normalizer),
            (training.optimizer_state, training.params, key_sgd), (), length=s.num_updates_per_batch)
        training = TrainingState(optimizer_state=opt_state, params=params, normalizer_params=normalizer,
                                 env_steps=training.env_steps + s.env_steps_per_training_step)
        return training, jax.tree.map(jnp.mean, metrics)

    def _sgd_pass(self, carry, _, data, normalizer):
        opt_state, params, key = carry
        key, key_perm, key_grad = jax.random.split(key, 3)
        mbs = self.settings.num_minibatches
        shuffled = jax.tree.map(lambda x: jax.random.permutation(key_perm, x).reshape((mbs, -1) + x.shape[1:]),
                                data)
        (opt_state, params, _), metrics = jax.lax.scan(
            functools.partial(self._minibatch, normalizer=normalizer), (opt_state, params, key_grad), shuffled,
            length=mbs)
        return (opt_state, params, key), metrics

    def _minibatch(self, carry, data, normalizer):
        opt_state, params, key = carry
        key, key_loss = jax.random.split(key)
        (_, metrics), grads = self._loss_and_grad(params, normalizer, data, key_loss)
        updates, opt_state = self.optimizer.update(grads, opt_state)
        return (opt_state, optax.apply_updates(params, updates), key), metrics


def _loss_and_flat_pgrad(loss_fn: Callable):
    """Brax's ``loss_and_pgrad`` with the gradients averaged across the pmap
    axis as one vector: one all-reduce per minibatch instead of one per
    parameter array. Across processes (gloo on CPU) an all-reduce costs
    milliseconds whatever its size, and each waits for the slower process:
    a training step of PPO's 40 minibatches at 64 envs, 2 processes on 2
    busy cores, once took 1.7 s with the 12 arrays and 0.16 s packed, though
    at other times the two were close (benchmarks/bench_scale.py measures
    both). The same averages (the elements are summed alike), only packed."""
    from jax.flatten_util import ravel_pytree

    value_and_grad = jax.value_and_grad(loss_fn, has_aux=True)

    def loss_and_grad(*args, **kwargs):
        value, grad = value_and_grad(*args, **kwargs)
        flat, unravel = ravel_pytree(grad)
        return value, unravel(jax.lax.pmean(flat, axis_name=AXIS))

    return loss_and_grad


def _mean_metrics(metrics: list[dict[str, jax.Array]]) -> dict[str, jax.Array]:
    """The mean over training steps of each step's metrics (per device, under pmap)."""
    return jax.tree.map(lambda *steps: jnp.mean(jnp.stack(steps), axis=0), *metrics)


def _unreplicate(tree):
    """Device 0's copy of every leaf of a device tree or of its host copy
    (``jax.device_get``), as host arrays: numpy indexing, no program per leaf shape."""

    def first(x):
        if isinstance(x, jax.Array):
            return np.asarray(x.addressable_shards[0].data)[0, ...]
        return x[0, ...] if isinstance(x, np.ndarray) else x

    return jax.tree.map(first, tree)
