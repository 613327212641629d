"""Names without JAX: the observation's slots, the action size, the outcomes
and the option tuples of ``EnvParams``. Reading them imports nothing but this
module, so a command line can check its flags before JAX starts.

Observation slots (``env.observation``, eq. 16 plus progress, every value O(1)):
positions map the box ``[0, box]`` to ``[-1, 1]``; offsets are ``2 * m / box``.
"""

from __future__ import annotations

ACTION_SIZE = 3
"""The action: velocity commands (x, y, z) in [-1, 1], times ``EnvParams.v_max``."""

OBS_SIZE = 20
"""Length of the observation vector, the same in every observation mode."""

POSITION = slice(0, 3)
"""The drone's position (x, y, z), mapped from [0, box] to [-1, 1]."""
GATE = slice(3, 6)
"""The active gate's centre as measured (x, y, z), mapped like positions."""
GATE_DISTANCE = 6
"""Distance from the drone to the measured gate / box x."""
AVERAGE_SPEED = 7
"""Path length / time so far, / |v_max| at nominal speed."""
GATE_VELOCITY = slice(8, 10)
"""The gate's velocity (y, z), a finite difference of measurements / the nominal gate speed."""
PREDICTED_GATE = slice(10, 12)
"""The predicted gate centre (y, z) at the crossing time, mapped like positions."""
CROSSING_OFFSET = slice(12, 15)
"""The predicted crossing point minus the drone (x, y, z), as 2 * m / box."""
HORIZON = 15
"""The crossing time in steps / ``max_horizon``."""
GATES_PASSED = 16
"""Gates passed / the number of gates."""
STEPS = 17
"""Steps so far / ``max_steps``."""
LATERAL_SHORTFALL = 18
"""How far full speed would miss the ring at the predicted crossing point (m) / box y."""
PACE = 19
"""The fraction of full x speed that reaches the gate's plane at the crossing
time, clipped to [0, 1] (the x action that arrives on time)."""

OBS_SLOTS = {name: globals()[name] for name in (
    "POSITION", "GATE", "GATE_DISTANCE", "AVERAGE_SPEED", "GATE_VELOCITY", "PREDICTED_GATE", "CROSSING_OFFSET",
    "HORIZON", "GATES_PASSED", "STEPS", "LATERAL_SHORTFALL", "PACE")}
"""Every slot by name, in the order they fill the observation."""

OUTCOMES = ("running", "success", "boundary", "missed_gate", "timeout", "infeasible")
"""Values of ``info["outcome"]`` / ``state.outcome``, by index."""
RUNNING, SUCCESS, BOUNDARY, MISSED_GATE, TIMEOUT, INFEASIBLE = range(len(OUTCOMES))

OBS_MODES = ("imm", "cv", "none", "oracle")
"""Observation modes: the IMM prediction (the paper), one constant-velocity
Kalman filter, no prediction (the current measured gate position stands in for
it), and an oracle (the true gate position at the predicted crossing time)."""
HORIZON_MODES = ("intercept", "paper")
"""Crossing-time rules (``EnvParams.horizon_mode``): the intercept (default) or Algorithm 2."""
PREDICTIONS = ("switching", "frozen")
"""Filter look-ahead rules (``EnvParams.imm_prediction``, ``imm.predict``)."""
HORIZON_GRID = 128
"""The intercept rule searches crossing times 0..HORIZON_GRID-1 steps (a static
size); ``max_horizon`` must stay below it."""
FILTER_MODELS = ("cv", "ca", "harmonic")
"""Motion models the IMM can hold (``filters/models.py`` explains each)."""
PATTERNS = ("static", "bounce", "sinusoid", "circle", "manoeuvre")
"""Gate motion patterns, in the order of ``EnvParams.pattern_probs``."""
