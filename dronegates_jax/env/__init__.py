"""The moving-gate course, pure JAX.

``core`` holds ``reset`` / ``step`` and hands each step's phases to one
module each: ``termination`` (gate passage and the episode's end),
``sensing`` (the sensor and the gate filter), ``reward`` (eq. 6),
``crossing`` (the crossing time and the predicted centre), ``observation``
(eq. 16). Beneath them: ``types`` (``EnvState``), ``target`` (what the drone
chases), ``gates`` and ``fold`` (the gates' motion), ``geometry``,
``trajectory`` and ``scenarios``.

``from dronegates_jax import env`` gives the core API: ``env.reset``, ``env.step``,
``env.EnvState`` and the observation / outcome names.
"""

from dronegates_jax.env.core import (  # noqa: F401  (the env's public names, re-exported)
    CROSSING_OFFSET, GATES_PASSED, HORIZON, OBS_SIZE, OUTCOMES, PACE, PACE_EARLY, EnvState, filter_config,
    observation, reset, step)
