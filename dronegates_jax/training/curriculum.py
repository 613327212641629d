"""A curriculum over the course: one scalar field of the course starts at an
easier value and moves linearly to the course's own over the first part of
training; the probe and the final evaluation always fly the course itself.

Preset settings (presets.py): ``curriculum_field`` (an EnvParams field in
``CURRICULUM_FIELDS``, or "none"), ``curriculum_start`` (its value at env step
0, in the field's units) and ``curriculum_fraction`` (the share of the run's
planned env steps over which it reaches the course's value; 0 = off). The
value is computed inside the rollout program from the env-step count, as the
learning rate's schedule is, and handed to the envs in
``state.info["course"]`` (brax_env.py): nothing is recompiled as it moves.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from dronegates_jax.params import EnvParams

CURRICULUM_FIELDS = ("gate_radius", "gate_speed_mult", "meas_dropout", "meas_noise_std")
"""The course fields a curriculum may move: each a float32 scalar that makes
the course easier at one end (larger rings, slower gates, fewer missing or less
noisy measurements) and fixes no array shape."""


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """``field`` goes from ``start`` at env step 0 to ``target`` (the course's
    own value) at ``ramp_env_steps`` env steps, linearly, and stays there."""

    field: str
    start: float
    target: float
    ramp_env_steps: float

    def values(self, env_steps: jax.Array) -> dict[str, jax.Array]:
        """{field: its float32 value after ``env_steps`` (a scalar) env steps}."""
        left = jnp.clip(1.0 - jnp.asarray(env_steps, jnp.float32) / self.ramp_env_steps, 0.0, 1.0)
        return {self.field: jnp.asarray(self.target + (self.start - self.target) * left, jnp.float32)}


def check_curriculum_spec(spec: dict[str, Any], params: EnvParams) -> None:
    """Raises ValueError (one line) for curriculum settings that cannot run on ``params``."""
    field = spec.get("curriculum_field", "none")
    if field == "none":
        return
    if field not in CURRICULUM_FIELDS:
        raise ValueError(f"curriculum_field {field!r} is unknown; use none or one of {', '.join(CURRICULUM_FIELDS)}")
    fraction, start = spec.get("curriculum_fraction", 0.0), spec.get("curriculum_start", 0.0)
    if not (isinstance(fraction, (int, float)) and 0.0 <= fraction <= 1.0):
        raise ValueError(f"curriculum_fraction must be in [0, 1], got {fraction}")
    if not (isinstance(start, (int, float)) and math.isfinite(start)):
        raise ValueError(f"curriculum_start must be a finite number, got {start}")
    try:  # the easiest course must itself be a valid one (every course on the way lies between)
        params.replace(**{field: jnp.float32(start)}).validate()
    except ValueError as err:
        raise ValueError(f"curriculum_start={start} for {field}: {err}") from None


def make_curriculum(spec: dict[str, Any], params: EnvParams, planned_env_steps: int) -> Curriculum | None:
    """The curriculum of a resolved preset over a run of ``planned_env_steps``
    on ``params`` (the course itself), or None when it is off."""
    field = spec.get("curriculum_field", "none")
    if field == "none" or spec.get("curriculum_fraction", 0.0) <= 0.0:
        return None
    return Curriculum(field=field, start=float(spec["curriculum_start"]), target=float(getattr(params, field)),
                      ramp_env_steps=max(1.0, float(spec["curriculum_fraction"]) * planned_env_steps))
