"""Named courses: ``SCENARIOS[name]`` is an ``EnvParams``.

    params = dg.SCENARIOS["intercept"].replace(obs_mode="cv")

- ``"paper"``: the default course (``EnvParams()``): the paper's box, speeds
  and gates, with this project's documented choices where the paper is silent.
- ``"intercept"``: a course where prediction decides success: the paper's
  course with gates six times as fast (0.18 m/s, faster than the drone's 0.10
  m/s lateral reach, so a drone that chases the gate's measured centre falls
  behind it and must instead be where the gate will be), a noisier sensor
  (sigma 0.04 m) that misses 40 % of the measurements (the motion has to be
  filtered, not read off two measurements), and an IMM with a third,
  ``harmonic`` model for the circling and oscillating gates; both filters
  (imm and the cv mode's) tuned for it by ``studies/tune_imm``.
  Multipliers (``gate_speed_mult``, the speed sweep) scale its 0.18 m/s.
"""

from __future__ import annotations

from dronegates_jax.params import EnvParams

PAPER_FILTER = dict(imm_models=("cv", "ca"), imm_q=(1e-5, 1e-7), imm_rates=(0.0, 0.0),
                    imm_transition=((0.925, 0.075), (0.075, 0.925)), imm_prediction="frozen", cv_q=1e-5)
"""The paper's filter as it is (eq. 8-15: CV + CA, its transition matrix, each
model extrapolated alone), with this project's earlier noise levels:
``params.replace(**PAPER_FILTER)``. Gates bounce off the box in every filter here."""

SCENARIOS: dict[str, EnvParams] = {
    "paper": EnvParams(),
    "intercept": EnvParams(
        gate_speed=0.18, meas_noise_std=0.04, meas_dropout=0.4,
        # the filters tuned for this course by python -m studies.tune_imm.run --scenario intercept
        imm_models=("cv", "ca", "harmonic"),
        imm_q=(5.868e-06, 3.585e-06, 3.879e-05),
        imm_rates=(0, 2.86, 0.3219),
        imm_transition=((1, 0, 7e-06), (1.9e-05, 0.7561, 0.2438), (0.02152, 0.0345, 0.944)),
        cv_q=0.0009864),
}
