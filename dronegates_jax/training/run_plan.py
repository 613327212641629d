"""How long a call to train() runs: epochs of whole training steps, from which
env step, and over how many env steps a linear learning rate falls to 0.

A training step is ``PPOSettings.env_steps_per_training_step`` env steps
(num_envs x unroll_length x batches); an epoch is ``steps_per_epoch`` training
steps, followed by a checkpoint and a progress update.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

from dronegates_jax.training.ppo_settings import PPOSettings
from dronegates_jax.training.train_config import TrainConfig

if TYPE_CHECKING:
    from dronegates_jax.training.resume import Resume


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """``epochs`` epochs of ``steps_per_epoch`` training steps, ``planned`` env
    steps in all, after the ``start`` env steps a resumed run already has;
    ``anneal`` env steps for a linear learning rate to reach 0 over."""

    epochs: int
    steps_per_epoch: int
    planned: int
    start: int
    anneal: int

    @property
    def total(self) -> int:
        """The env-step count at the end of the plan."""
        return self.start + self.planned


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


def plan_run(config: TrainConfig, spec: dict[str, Any], resume: "Resume | None" = None) -> RunPlan:
    """The plan of ``config.timesteps`` more env steps for the resolved preset
    ``spec``, continuing ``resume`` where given."""
    per_step = PPOSettings.from_spec(spec).env_steps_per_training_step
    epochs, per_epoch = plan_epochs(config, spec)
    if (resume and resume.steps_per_epoch and config.timesteps % (resume.steps_per_epoch * per_step) == 0
            and config.timesteps // (resume.steps_per_epoch * per_step) <= config.num_epochs):
        # the rest of the run's plan (whole epochs of it): keep its epoch length:
        # the key splits once per epoch, so the continuation then runs (and
        # checkpoints) what an uninterrupted run would have
        per_epoch = resume.steps_per_epoch
        epochs = config.timesteps // (per_epoch * per_step)
    planned = epochs * per_epoch * per_step
    start = resume.env_steps if resume else 0
    # A linear learning rate reaches 0 at the end of the plan: the run's total
    # for a fresh run or a trainer-state resume (the optimiser's step count
    # travels), the added steps for a parameters-only resume (a fresh count).
    anneal = planned if resume and not resume.trainer_state else start + planned
    return RunPlan(epochs=epochs, steps_per_epoch=per_epoch, planned=planned, start=start, anneal=anneal)
