"""The moving-gate course, pure JAX: gates, geometry, the drone's trajectory,
scenarios, and the core ``reset`` / ``step`` (observation eq. 16, reward eq. 6).

``from dronegates_jax import env`` gives the core API: ``env.reset``, ``env.step``,
``env.EnvState`` and the observation / outcome names.
"""

from dronegates_jax.env.core import (  # noqa: F401  (the env's public names, re-exported)
    CROSSING_OFFSET, GATES_PASSED, HORIZON, OBS_SIZE, OUTCOMES, PACE, PACE_EARLY, EnvState, filter_config,
    observation, reset, step)
