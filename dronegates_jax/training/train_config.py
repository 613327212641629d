"""A training run's settings: ``TrainConfig`` (what train.py's flags set),
its checks (``ConfigError``, one line saying what to change), and what it
resolves to: the preset's settings with the batch geometry worked out
(``resolved()``, the "spec") and the course it trains on (``env_params``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dronegates_jax.config.course import build_course
from dronegates_jax.config.presets import PRESETS, default_timesteps
from dronegates_jax.env.scenarios import SCENARIOS
from dronegates_jax.params import OBS_MODES, EnvParams
from dronegates_jax.policy.networks import check_network_spec
from dronegates_jax.training.curriculum import check_curriculum_spec
from dronegates_jax.training.ppo_settings import PPOSettings


class ConfigError(ValueError):
    """A training setting that cannot work, with a one-line message saying what to change."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What a run is asked for: ``timesteps`` env steps over ``num_envs``
    parallel envs on ``devices`` local devices of each of ``processes``
    processes (jax.distributed; the envs are split over all of their devices), the preset by name (PRESETS)
    with ``overrides`` of its settings (``overrides["env"]``: EnvParams fields,
    merged into the preset's), the course (``scenario``, a name in
    dg.SCENARIOS; the order the course is built in: course.py), the
    observation mode, and how many epochs (checkpoints), final evaluation
    episodes and snapshots. Stored in config.json as ``train``."""

    num_envs: int = 1024
    timesteps: int | None = None  # None: the scenario's default budget (presets.default_timesteps)
    seed: int = 0
    obs_mode: str = "imm"
    preset: str = "fast"
    devices: int = 1
    num_epochs: int = 10  # about this many checkpoints / progress updates (see plan_epochs)
    eval_episodes: int = 1024
    snapshots: int = 4
    overrides: dict = dataclasses.field(default_factory=dict)  # preset fields to replace (env: merged)
    tensorboard: bool = False  # also write TensorBoard scalars to <run>/tensorboard/
    scenario: str = "paper"  # the course before the preset's and the overrides' env fields
    processes: int = 1  # jax.process_count() of the run (a resume needs the same)

    def __post_init__(self):
        if self.timesteps is None:
            object.__setattr__(self, "timesteps", default_timesteps(self.scenario))

    def resolved(self) -> dict[str, Any]:
        """The preset's settings with the batch geometry worked out for num_envs,
        checked against what Brax can split."""
        self._check_flags()
        p = self._preset_settings()
        self._batch_geometry(p)
        try:
            PPOSettings.from_spec(p)  # the PPO settings check themselves
            check_network_spec(p)
            check_curriculum_spec(p, self.env_params(p))
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None
        return p

    def _check_flags(self) -> None:
        """The names and counts a command line sets, each on its own."""
        if self.preset not in PRESETS:
            raise ConfigError(f"--preset {self.preset!r} is unknown; use one of {', '.join(PRESETS)}")
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"--scenario {self.scenario!r} is unknown; use one of {', '.join(SCENARIOS)}")
        if self.obs_mode not in OBS_MODES:
            raise ConfigError(f"--obs-mode {self.obs_mode!r} is unknown; use one of {', '.join(OBS_MODES)}")
        if self.num_envs < 1:
            raise ConfigError(f"--num-envs must be a positive integer, got {self.num_envs}")
        if self.timesteps < 1:
            raise ConfigError(f"--timesteps must be a positive integer, got {self.timesteps}")
        if self.devices < 1:
            raise ConfigError(f"--devices must be a positive integer, got {self.devices}")
        if self.processes < 1:
            raise ConfigError(f"--num-processes must be a positive integer, got {self.processes}")
        devices = self.devices * self.processes  # every process's devices: the envs are split over all
        where = (f"--devices {self.devices}" if self.processes == 1 else
                 f"the {devices} devices ({self.processes} processes x {self.devices})")
        if self.num_envs % devices:
            raise ConfigError(f"--num-envs {self.num_envs} must be a multiple of {where}")
        if self.num_epochs < 1 or self.eval_episodes < 1 or self.snapshots < 0:
            raise ConfigError("num_epochs and eval_episodes must be >= 1 and snapshots >= 0")

    def _preset_settings(self) -> dict[str, Any]:
        """The preset's settings with the overrides (``env``: merged), checked:
        known names, a valid course, whole-number batch settings."""
        p = {k: v for k, v in PRESETS[self.preset].items()}
        unknown = set(self.overrides) - set(p) - {"unroll_length", "num_minibatches", "batch_size"}
        if unknown:
            raise ConfigError(f"unknown preset settings {sorted(unknown)}; known: {sorted(p)}")
        for k, v in self.overrides.items():
            p[k] = {**p.get("env", {}), **v} if k == "env" else v
        if "obs_mode" in p.get("env", {}):
            raise ConfigError("obs_mode is set by --obs-mode (TrainConfig.obs_mode), not as an env override")
        try:
            self.env_params(p)
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None
        for k in ("rollout_transitions", "minibatch_transitions", "unroll_length", "num_minibatches"):
            if k in p and (isinstance(p[k], bool) or not isinstance(p[k], int) or p[k] < 1):
                raise ConfigError(f"{k} must be a whole number >= 1, got {p[k]}")
        return p

    def _batch_geometry(self, p: dict[str, Any]) -> None:
        """Sets ``p``'s unroll_length, batch_size and num_minibatches for
        num_envs (the paper preset's from its transition counts), checked
        against the envs of every device."""
        n, devices = self.num_envs, self.devices * self.processes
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
        rows_per_device = (n // devices) * (p["batch_size"] * p["num_minibatches"] // n)
        if rows_per_device % p["num_minibatches"]:
            raise ConfigError(f"--num-envs {n} on {devices} devices gives {n // devices} envs per device, "
                              f"which do not split into {p['num_minibatches']} minibatches; use a multiple of "
                              f"{p['num_minibatches'] * devices}")

    def env_params(self, spec: dict[str, Any] | None = None) -> EnvParams:
        """The course the run trains on, validated (ValueError): the scenario,
        then the resolved preset's env fields (``spec``, default
        ``self.resolved()``: the preset's, then the overrides'), then ``obs_mode``."""
        spec = self.resolved() if spec is None else spec
        return build_course(self.scenario, spec.get("env", {}), obs_mode=self.obs_mode)

