"""Named courses: ``SCENARIOS[name]`` is an ``EnvParams``.

    params = dg.SCENARIOS["intercept"].replace(obs_mode="cv")

- ``"paper"``: the default course (``EnvParams()``): the paper's box, speeds
  and gates, with this project's documented choices where the paper is silent.
- ``"intercept"``: a course where prediction decides success (provisional:
  being tuned, see README "Scenarios").
"""

from __future__ import annotations

from dronegates_jax.params import EnvParams

SCENARIOS: dict[str, EnvParams] = {
    "paper": EnvParams(),
    "intercept": EnvParams(gate_speed_mult=6.0),
}
