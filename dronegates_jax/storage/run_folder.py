"""A run folder on disk: the parameter file (flax msgpack, never a pickle),
config.json's env parameters, and ``load_run``.

Layout (what ``training.run.train`` writes):
  config.json            everything needed to rebuild the env and the network
  policy.msgpack         (normaliser, policy, value) parameters
  trainer_state.msgpack  the whole PPO state after the last epoch (see training/ppo_state.py)
  snapshots/             policy.msgpack at a few intermediate steps (Figure 7)
  metrics.csv, summary.json, training_curve.png
Loading reads JSON and msgpack only, and checks every parameter's shape
against the network config.json describes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from dronegates_jax._brax import running_statistics, specs
from dronegates_jax.env import core
from dronegates_jax.params import EnvParams, is_static
from dronegates_jax.policy.networks import make_policy_fn, network_factory
from dronegates_jax.runtime.files import read_json

CONFIG_FILE, POLICY_FILE, SUMMARY_FILE, METRICS_FILE = "config.json", "policy.msgpack", "summary.json", "metrics.csv"
TRAINER_FILE = "trainer_state.msgpack"
SNAPSHOT_DIR = "snapshots"


# --- parameters on disk ------------------------------------------------------------


def params_template(spec: dict[str, Any], seed: int = 0):
    """(normaliser state, policy params, value params) with the right shapes."""
    nets = network_factory(spec)(core.OBS_SIZE, 3)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    norm = running_statistics.init_state(specs.Array((core.OBS_SIZE,), jnp.dtype("float32")))
    return norm, nets.policy_network.init(k1), nets.value_network.init(k2)


def params_to_bytes(params) -> bytes:
    return serialization.msgpack_serialize(serialization.to_state_dict(
        {"normalizer": params[0], "policy": params[1], "value": params[2]}))


def params_from_bytes(data: bytes, spec: dict[str, Any], where: str = "parameters"):
    """Parameters from msgpack bytes, checked leaf by leaf against the shapes
    the config implies; raises RunError with a one-line message."""
    try:
        raw = serialization.msgpack_restore(data)
    except Exception as err:  # msgpack raises several types for bad bytes
        raise RunError(f"{where} is not a readable msgpack parameter file ({type(err).__name__}); "
                       "re-run train.py or point --run at a complete run") from None
    if not isinstance(raw, dict) or set(raw) != {"normalizer", "policy", "value"}:
        raise RunError(f"{where} does not hold (normalizer, policy, value) parameters; re-run train.py")
    # shapes and structure only: initialising the networks for real compiles
    # ~30 small programs, most of a fresh process's load_run
    template = jax.eval_shape(lambda: params_template(spec))
    t_state = serialization.to_state_dict({"normalizer": template[0], "policy": template[1], "value": template[2]})
    t_flat = _flatten(t_state)
    r_flat = _flatten(raw)
    if set(t_flat) != set(r_flat):
        missing = sorted(set(t_flat) - set(r_flat))[:3]
        raise RunError(f"{where} does not match config.json's network (missing {missing}); "
                       "the config and parameters come from different runs")
    for k, v in t_flat.items():
        if np.shape(r_flat[k]) != np.shape(v):
            raise RunError(f"{where}: {k} has shape {np.shape(r_flat[k])} but config.json's network needs "
                           f"{np.shape(v)}; the config and parameters come from different runs, or the run from a "
                           f"version with another observation size (re-train it)")
    state = serialization.from_state_dict({"normalizer": template[0], "policy": template[1],
                                           "value": template[2]}, raw)
    return state["normalizer"], state["policy"], state["value"]


def _flatten(tree, prefix=""):
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}/{k}"))
    else:
        out[prefix] = tree
    return out


# --- runs ----------------------------------------------------------------------------


class RunError(ValueError):
    """A run folder that cannot be loaded, with a one-line message saying why."""


def env_params_to_json(params: EnvParams) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        out[f.name] = v if isinstance(v, str) else np.asarray(v).tolist()  # a tuple of str: a list of str
    return out


def spec_to_json(spec: dict[str, Any]) -> dict[str, Any]:
    """A resolved preset (TrainConfig.resolved) as JSON values (tuples as lists),
    as config.json and the program cache keep it."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.items()}


def env_params_from_json(d: dict[str, Any]) -> EnvParams:
    names = {f.name for f in dataclasses.fields(EnvParams)}
    unknown = set(d) - names
    if unknown:
        raise RunError(f"config.json has unknown env parameters {sorted(unknown)}; it comes from another version")
    kw = {k: (v if is_static(k) else np.asarray(v, np.float32)) for k, v in d.items()}
    return EnvParams(**kw)


@dataclasses.dataclass(frozen=True)
class Run:
    """A trained run loaded from its folder."""

    path: Path
    config: dict[str, Any]
    env_params: EnvParams
    params: Any
    policy: Callable[[jax.Array], jax.Array]
    summary: dict[str, Any] | None

    def snapshots(self) -> list[tuple[int, Callable[[jax.Array], jax.Array]]]:
        """(env step, policy) of every intermediate snapshot, in order of steps."""
        out = []
        spec = self.config["spec"]
        for f in sorted((self.path / SNAPSHOT_DIR).glob("step_*.msgpack")):
            params = params_from_bytes(f.read_bytes(), spec, where=str(f))
            out.append((int(f.stem.split("_")[1]), make_policy_fn(spec, params)))
        return out


def load_run(path: str | Path) -> Run:
    """Loads what train.py wrote. ``run.policy(obs)`` is jittable and
    deterministic, for a single observation (OBS_SIZE,) or a batch (N, OBS_SIZE);
    ``run.env_params`` is the EnvParams it was trained with."""
    path = Path(path)
    if not path.is_dir():
        raise RunError(f"run folder {path} does not exist; train one with train.py or pass --run")
    cfg_file, pol_file = path / CONFIG_FILE, path / POLICY_FILE
    if not cfg_file.is_file():
        raise RunError(f"{cfg_file} is missing; {path} is not a complete run folder")
    if not pol_file.is_file():
        raise RunError(f"{pol_file} is missing; the run was interrupted before its first checkpoint")
    try:
        config = read_json(cfg_file)
        spec, env_json = config["spec"], config["env_params"]
    except (ValueError, KeyError, TypeError) as err:
        raise RunError(f"{cfg_file} is not a valid run config ({err}); re-run train.py") from None
    try:
        env_params = env_params_from_json(env_json).validate()
    except ValueError as err:
        raise RunError(f"{cfg_file}: {err}") from None
    params = params_from_bytes(pol_file.read_bytes(), spec, where=str(pol_file))
    summary = None
    if (path / SUMMARY_FILE).is_file():
        try:
            summary = read_json(path / SUMMARY_FILE)
        except ValueError:
            summary = None
    return Run(path=path, config=config, env_params=env_params, params=params,
               policy=make_policy_fn(spec, params), summary=summary)
