"""The reward, eq. 6, one small function per term, and the optional shaping.

Every term has the signature ``(state, new, passed, params) -> scalar``:
``state`` before the step, ``new`` after it (before an ended episode is
frozen), ``passed`` whether the move passed the active gate. ``terms`` gives
them by their ``info`` names, in ``TERMS``' order (their sum, in that order,
is the reward), each float32 and zero once the episode had already ended.
Eq. 6's are r_gate, r_forward, r_complete, r_collision and r_time; r_timeout
and r_shaping are added to it and are zero with the paper's defaults.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dronegates_jax.env import target as target_lib
from dronegates_jax.env.types import EnvState
from dronegates_jax.params import EnvParams


def gate_reward(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_gate: reward_gate for passing the active gate."""
    return params.reward_gate * passed


def forward_reward(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_forward, eq. 6's M: reward_forward where the move points at the true
    target (cos > forward_cos_min) and brings the drone closer to it, or
    carries it across the target's plane (flying through a gate overshoots its
    centre, and still is progress)."""
    p0, p1 = state.pos, new.pos
    target = target_lib.target(state, params, true=True)
    move, to_target = p1 - p0, target - p0
    aligned = jnp.sum(move * to_target) > params.forward_cos_min * jnp.linalg.norm(move) * jnp.linalg.norm(to_target)
    closer = (jnp.linalg.norm(target - p1) < jnp.linalg.norm(to_target)) | ((p0[0] < target[0]) & (target[0] <= p1[0]))
    return params.reward_forward * (aligned & closer)


def complete_reward(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_complete: reward_complete for finishing the course."""
    return params.reward_complete * new.success


def collision_penalty(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_collision: penalty_collision for hitting a ring or leaving the box."""
    return params.penalty_collision * new.crashed


def time_penalty(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_time: penalty_time per step, times the number of the active gate (1, 2, ...)."""
    return params.penalty_time * (state.gates_passed + 1)


def timeout_penalty(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_timeout: penalty_timeout for running out of steps (0 by default)."""
    return params.penalty_timeout * new.truncated


def lateral_potential(state: EnvState, params: EnvParams) -> jax.Array:
    """-shaping_lateral * distance (m) from the drone to the active gate's axis."""
    gap = jnp.linalg.norm(target_lib.target(state, params, true=True)[1:] - state.pos[1:])
    return -params.shaping_lateral * gap


def shaping_reward(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> jax.Array:
    """r_shaping: potential-based shaping (Ng et al. 1999; off by default),
    F = gamma * phi(s') - phi(s) with phi = ``lateral_potential``, and phi = 0
    once the episode ends (after the last gate the target is straight ahead,
    so phi is 0 there too)."""
    phi0 = lateral_potential(state, params)
    phi1 = jnp.where(new.done, 0.0, lateral_potential(new, params))
    return params.shaping_gamma * phi1 - phi0


TERMS = {
    "r_gate": gate_reward, "r_forward": forward_reward, "r_complete": complete_reward,
    "r_collision": collision_penalty, "r_time": time_penalty, "r_timeout": timeout_penalty,
    "r_shaping": shaping_reward,
}
"""Every term by its ``info`` name, in the order the reward sums them."""


def terms(state: EnvState, new: EnvState, passed: jax.Array, params: EnvParams) -> dict[str, jax.Array]:
    """Every term of ``TERMS`` (float32 scalars), zero where ``state`` had
    already ended (past the end an episode earns nothing)."""
    live = ~state.done
    return {name: jnp.where(live, term(state, new, passed, params), 0.0).astype(jnp.float32)
            for name, term in TERMS.items()}
