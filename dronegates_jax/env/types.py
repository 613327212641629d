"""The episode's state, ``EnvState``: a flax pytree of fixed shapes, so a
batch of episodes is the same tree with a leading batch axis.

The field order is the leaf order: tests/test_step_reference.py maps the
frozen reference's states onto this one leaf by leaf, so it stays as it is.
"""

from __future__ import annotations

import jax
from flax import struct

from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env import trajectory
from dronegates_jax.filters import imm


@struct.dataclass
class EnvState:
    """One episode. pos (3,) m; gates: the course; gates_passed, steps int32;
    path_length m flown so far; filt: the gate filter (None in modes without
    one); meas (2,) m last valid measurement of the active gate, meas_age steps
    since it, meas_vel (2,) m/s finite-difference gate velocity; path:
    smoothness statistics; done/success/crashed/truncated bool and outcome
    (index into OUTCOMES), sticky once the episode has ended."""

    pos: jax.Array
    gates: gates_lib.GateState
    gates_passed: jax.Array
    steps: jax.Array
    path_length: jax.Array
    filt: imm.IMMState | None
    meas: jax.Array
    meas_age: jax.Array
    meas_vel: jax.Array
    path: trajectory.PathStats
    done: jax.Array
    success: jax.Array
    crashed: jax.Array
    truncated: jax.Array
    outcome: jax.Array
