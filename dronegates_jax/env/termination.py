"""How a move ends: whether it passes the active gate or hits its ring, leaves
the box, finishes the course (feasibly or not) or runs out of steps, and the
outcome index (``constants.OUTCOMES``) that names how the episode ended.

Termination (success or failure) and truncation (max_steps without either)
are kept apart: a learner bootstraps the value of a truncated episode, not
of a terminated one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dronegates_jax.constants import BOUNDARY, INFEASIBLE, MISSED_GATE, RUNNING, SUCCESS, TIMEOUT
from dronegates_jax.env import gates as gates_lib
from dronegates_jax.env import trajectory
from dronegates_jax.env.geometry import gate_crossing, is_inside_boundaries
from dronegates_jax.env.types import EnvState
from dronegates_jax.params import EnvParams


class Events(NamedTuple):
    """What one move did, every field a scalar: passed (bool) the active gate;
    gates_passed, steps (int32) counted after it; crashed (bool) into the ring
    or out of the box; success, terminated, truncated (bool); outcome (int32,
    index into OUTCOMES)."""

    passed: jax.Array
    gates_passed: jax.Array
    steps: jax.Array
    crashed: jax.Array
    success: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    outcome: jax.Array


def judge(state: EnvState, course: gates_lib.GateState, p1: jax.Array, path: trajectory.PathStats,
          params: EnvParams) -> Events:
    """The events of the move from ``state.pos`` to ``p1`` (3,) m while the
    gates moved from ``state.gates`` to ``course``; ``path`` holds the
    smoothness statistics including this move. A success needs every gate
    passed and x >= end_x, and with ``check_feasibility`` a feasible path."""
    G = params.num_gates
    p0, moved = state.pos, state.gates
    idx = jnp.minimum(state.gates_passed, G - 1)
    all_before = state.gates_passed >= G
    crossed, passed = gate_crossing(p0, p1, moved.pos[idx], course.pos[idx], params.gate_x[idx],
                                    params.gate_radius)
    crossed, passed = crossed & ~all_before, passed & ~all_before
    hit = crossed & ~passed
    out = ~is_inside_boundaries(p1, params.box_size)
    gates_passed = state.gates_passed + passed.astype(jnp.int32)
    feasible = trajectory.is_feasible(path, params.max_accel, params.max_jerk_rms)
    reached = (gates_passed >= G) & (p1[0] >= params.end_x)
    crashed = out | hit
    infeasible = reached & ~crashed & (params.check_feasibility > 0.5) & ~feasible
    success = reached & ~crashed & ~infeasible
    terminated = crashed | success | infeasible
    steps = state.steps + 1
    truncated = (steps >= params.max_steps) & ~terminated
    outcome = jnp.select([success, hit, out, infeasible, truncated],
                         [SUCCESS, MISSED_GATE, BOUNDARY, INFEASIBLE, TIMEOUT], RUNNING)
    return Events(passed=passed, gates_passed=gates_passed, steps=steps, crashed=crashed, success=success,
                  terminated=terminated, truncated=truncated, outcome=outcome.astype(jnp.int32))
