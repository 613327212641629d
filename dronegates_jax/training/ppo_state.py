"""The PPO loop's state (``TrainingState``, ``LoopState``) and its trainer
state on disk: flax msgpack bytes, no pickle.

Shapes: ``D`` local devices, ``N`` envs in all, ``P`` processes. In a running
loop ``LoopState.training`` and ``LoopState.env_state`` carry a leading device
axis ``D`` (the envs (D, N / (D * P), ...)); ``LoopState.key`` is the (2,)
uint32 host key of the next epoch. On disk the training state is one copy
(device 0's), and the envs and key are every process's (``gather_processes``):
(P * D, ...) and, with several processes, (P, 2). ``state_from_bytes`` checks
every leaf's shape and dtype against a template and returns this process's
share, for the loop to lay out on its devices again.
"""

from __future__ import annotations

import flax
import jax
import numpy as np
import optax
from flax import serialization

from dronegates_jax._brax import envs, ppo_losses, running_statistics, types
from dronegates_jax.runtime.distributed import gather_trees


@flax.struct.dataclass
class TrainingState:
    """Brax ppo.train's ``TrainingState``, field for field (the same pytree and
    state dict). Defined here because importing Brax's module imports its
    checkpointing (orbax), which every run would pay for at start-up."""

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


def unreplicate(tree):
    """Device 0's copy of every leaf of a device tree or of its host copy
    (``jax.device_get``), as host arrays: numpy indexing, no program per leaf shape."""

    def first(x):
        if isinstance(x, jax.Array):
            return np.asarray(x.addressable_shards[0].data)[0, ...]
        return x[0, ...] if isinstance(x, np.ndarray) else x

    return jax.tree.map(first, tree)


def gather_processes(host: LoopState) -> LoopState:
    """A host LoopState with every process's envs along the device axis
    (P * D, ...) and every process's key (P, 2): a collective, every process
    calls it. The training state stays this process's (the same on every
    process: the gradients are averaged across all of them)."""
    every = gather_trees((host.env_state, host.key))
    env_state = jax.tree.map(lambda *parts: np.concatenate(parts), *[e for e, _ in every])
    return host.replace(env_state=env_state, key=np.stack([k for _, k in every]))


def state_to_bytes(state: LoopState) -> bytes:
    """The whole LoopState as flax msgpack: one copy of the training state,
    the env states with their device axis, the key."""
    host = {"training": unreplicate(state.training), "env_state": state.env_state, "key": state.key}
    return serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(host)))


def state_from_bytes(data: bytes, template: LoopState, processes: int, process_index: int, devices: int):
    """Inverse of ``state_to_bytes`` for process ``process_index`` of
    ``processes`` with ``devices`` local devices: (the training state, one
    copy; this process's env states, (D, ...); its key, (2,)), host arrays.
    ``template`` (a running loop's state) fixes the structure, and every
    leaf's shape and dtype is checked against it. Raises ValueError with a
    one-line message on any mismatch."""
    try:
        raw = serialization.msgpack_restore(data)
    except Exception as err:  # msgpack raises several types for bad bytes
        raise ValueError(f"not a readable trainer state ({type(err).__name__})") from None
    if not isinstance(raw, dict) or set(raw) != {"training", "env_state", "key"}:
        raise ValueError("not a trainer state (expected training, env_state and key)")
    like = {"training": unreplicate(template.training), "env_state": template.env_state, "key": template.key}
    if processes > 1:  # every process's envs and keys, as gather_processes holds them
        like = {**jax.device_get(like), "key": np.stack([np.asarray(template.key)] * processes)}
        like["env_state"] = jax.tree.map(lambda x: np.concatenate([x] * processes), like["env_state"])
    try:
        host = serialization.from_state_dict(jax.device_get(like), raw)
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"the trainer state does not fit this run's settings ({err})") from None
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(host), jax.tree.leaves(like), strict=True):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise ValueError(f"the trainer state's {jax.tree_util.keystr(path)} has shape {np.shape(a)}, "
                             f"this run needs {np.shape(b)}; it comes from different settings")
    env_state, key = host["env_state"], host["key"]
    if processes > 1:  # this process's share
        mine = slice(process_index * devices, (process_index + 1) * devices)
        env_state, key = jax.tree.map(lambda x: x[mine], env_state), key[process_index]
    return host["training"], env_state, key
