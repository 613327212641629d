"""PPO's settings: Brax ppo.train's hyperparameters (``PPOSettings``, same
names and meaning), their checks, and the checks of a loop's layout.

Every check raises ValueError with one line naming the setting and what it
allows, before anything is traced. Units: the learning rate per gradient
step, ``unroll_length`` in env steps, ``batch_size`` in env unrolls per
minibatch; a training step is ``env_steps_per_training_step`` env steps and
``gradient_steps_per_training_step`` optimiser updates.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

AXIS = "i"  # the pmap axis Brax's trainer uses
LEARNING_RATE_SCHEDULES = ("constant", "linear")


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


def check_loop(settings: PPOSettings, num_envs: int, devices: int, processes: int,
               anneal_env_steps: int | None) -> None:
    """ValueError (one line) when ``num_envs`` envs on ``devices`` local
    devices of each of ``processes`` processes cannot run ``settings``'
    minibatches, or a linear learning rate has no ``anneal_env_steps``."""
    s = settings
    if (s.batch_size * s.num_minibatches) % num_envs or num_envs % (devices * processes):
        raise ValueError(f"{num_envs} envs do not split into {s.num_minibatches} minibatches of "
                         f"{s.batch_size} on {devices} devices" +
                         (f" of each of {processes} processes" if processes > 1 else ""))
    if s.learning_rate_schedule == "linear" and not anneal_env_steps:
        raise ValueError("a linear learning-rate schedule needs anneal_env_steps (the run's planned env steps)")
