"""EnvParams: every number of the course a user may sweep, as a frozen pytree.

All numeric fields are pytree leaves, so ``jax.vmap`` can map over any of them
(e.g. a grid of speed multipliers) and changing one never recompiles. The
static fields (``obs_mode``, ``horizon_mode``, ``imm_models``,
``imm_prediction``) fix the program; the number of gates is the length of
``gate_x``. ``validate()`` checks every value outside jit (ValueError, one
line naming the field).

Units: metres, seconds, metres per second. Axes: x is the course direction
(gates have their axis along x), y lateral, z vertical; the box spans
``[0, box_size]`` on each axis.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np
from flax import struct

from dronegates_jax.constants import (  # noqa: F401  (re-exported: EnvParams's options)
    FILTER_MODELS, HORIZON_GRID, HORIZON_MODES, OBS_MODES, PATTERNS, PREDICTIONS)


def _f32(*values: float) -> Any:
    """A field default: a float32 scalar or a float32 vector (never weak-typed)."""
    if len(values) == 1:
        return struct.field(default=np.float32(values[0]))
    return struct.field(default_factory=lambda: np.asarray(values, np.float32))


def _coerce(value: Any) -> Any:
    """Python numbers/sequences -> float32 NumPy (strips weak types, so that
    ``params.replace(drone_speed_mult=2)`` and ``=2.5`` hit the same trace).
    Arrays, tracers and anything else (jax's unflatten sentinels) pass through."""
    if isinstance(value, (bool, int, float)):
        return np.asarray(value, np.float32)
    if isinstance(value, (list, tuple)):  # a vector, or a matrix as rows (imm_transition)
        arr = np.asarray(value)
        if arr.dtype.kind in "biuf":
            return arr.astype(np.float32)
    return value


@struct.dataclass
class EnvParams:
    """Parameters of the moving-gate course. Defaults are the paper's nominal
    values (Tables 1 and 3, eq. 6, eq. 15) and, where the paper is silent, the
    documented choices of this project (see README, "Choices")."""

    # --- geometry (Table 1) -------------------------------------------------
    box_size: jax.Array = _f32(10.0, 5.0, 3.0)  # (3,) m
    spawn_low: jax.Array = _f32(0.0, 0.0, 0.0)  # (3,) m
    spawn_high: jax.Array = _f32(2.0, 5.0, 3.0)  # (3,) m
    end_x: jax.Array = _f32(9.5)  # m; success = all gates passed and x >= end_x
    # --- drone (eq. 1-2, Table 3) --------------------------------------------
    v_max: jax.Array = _f32(0.15, 0.10, 0.10)  # (3,) m/s per axis
    drone_speed_mult: jax.Array = _f32(1.0)
    dt: jax.Array = _f32(1.0)  # s per step (choice: 300k steps / 6k episodes)
    max_steps: jax.Array = _f32(200.0)  # steps before truncation (choice)
    # --- gates (choice: 3 rings at fixed x) ----------------------------------
    gate_x: jax.Array = _f32(3.5, 5.5, 7.5)  # (G,) m; its length sets G
    gate_radius: jax.Array = _f32(0.5)  # m
    gate_speed: jax.Array = _f32(0.03)  # m/s, nominal (Table 3)
    gate_speed_mult: jax.Array = _f32(1.0)
    pattern_probs: jax.Array = _f32(0.2, 0.2, 0.2, 0.2, 0.2)  # (5,) over PATTERNS
    sinusoid_amp: jax.Array = _f32(0.3, 1.0)  # (2,) m, amplitude range
    circle_radius: jax.Array = _f32(0.3, 0.8)  # (2,) m, radius range
    manoeuvre_interval: jax.Array = _f32(4.0, 15.0)  # (2,) steps between switches
    # --- sensing of the active gate (choice) ---------------------------------
    meas_noise_std: jax.Array = _f32(0.01)  # m, Gaussian on the gate centre
    meas_dropout: jax.Array = _f32(0.0)  # probability a measurement is missing
    max_horizon: jax.Array = _f32(100.0)  # steps, cap of Alg. 2's t_to_gate
    # --- gate filters (eq. 8-15; imm.py) -------------------------------------------
    # The IMM's models (static: they fix the filter's shapes), in imm.MODELS'
    # names; the paper's pair is ("cv", "ca"). Per model: process noise q
    # ((m/s^2)^2, see filters/models.py) and rate (ca: 1/s a manoeuvre fades at,
    # 0 = the paper's CA; harmonic: rad/s; cv: unused); transition (M, M), row = from.
    # Defaults: the paper's pair, tuned for this course (studies/tune_imm;
    # PAPER_FILTER in scenarios.py holds the paper's own values).
    imm_transition: jax.Array = struct.field(
        default_factory=lambda: np.asarray([[0.997, 0.003025], [0.08846, 0.9115]], np.float32)
    )  # (M, M), row = from, column = to
    imm_q: jax.Array = _f32(8.571e-10, 3.712e-06)  # (M,)
    imm_rates: jax.Array = _f32(0, 0.1115)  # (M,)
    cv_q: jax.Array = _f32(3.33e-05)  # (m/s^2)^2, the single filter of obs_mode "cv"
    imm_init_std: jax.Array = _f32(0.5, 0.05, 0.001)  # prior std (m, m/s, m/s^2) at a gate change
    # --- reward (eq. 6) --------------------------------------------------------
    reward_gate: jax.Array = _f32(25.0)  # G_c
    reward_forward: jax.Array = _f32(0.5)  # G_f
    reward_complete: jax.Array = _f32(100.0)  # G_comp
    penalty_collision: jax.Array = _f32(-100.0)  # P_c
    penalty_time: jax.Array = _f32(-0.65)  # P_t, times (gates passed + 1)
    penalty_timeout: jax.Array = _f32(0.0)  # choice beyond eq. 6 (0 = paper)
    forward_cos_min: jax.Array = _f32(0.0)  # M = 1 needs cos(move, to-gate) > this
    shaping_lateral: jax.Array = _f32(0.0)  # c of the potential -c * lateral gap (per m); 0 = off (paper)
    shaping_gamma: jax.Array = _f32(0.99)  # gamma of the shaping term (match the learner's)
    # --- trajectory feasibility (section 2.1) ----------------------------------
    max_accel: jax.Array = _f32(0.25)  # m/s^2, peak |dv/dt| allowed
    max_jerk_rms: jax.Array = _f32(0.2)  # m/s^3, RMS |da/dt| allowed
    check_feasibility: jax.Array = _f32(0.0)  # 1 = infeasible path is no success
    # --- static ---------------------------------------------------------------
    obs_mode: str = struct.field(pytree_node=False, default="imm")
    # crossing time of the prediction: "intercept" (the earliest step the drone
    # can be at the predicted centre, env.intercept) or "paper" (Algorithm 2)
    horizon_mode: str = struct.field(pytree_node=False, default="intercept")
    imm_models: tuple[str, ...] = struct.field(pytree_node=False, default=("cv", "ca"))
    # how the filters predict ahead: "switching" (the models keep switching over
    # the horizon, imm.predict) or "frozen" (the paper's: each extrapolated alone)
    imm_prediction: str = struct.field(pytree_node=False, default="switching")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata.get("pytree_node", True):
                object.__setattr__(self, f.name, _coerce(value))
            elif isinstance(value, list):  # a static field from JSON (imm_models): hashable, as jit needs
                object.__setattr__(self, f.name, tuple(value))

    @property
    def num_gates(self) -> int:
        return int(np.shape(self.gate_x)[-1])

    def validate(self) -> "EnvParams":
        """Checks the values (outside jit) and returns self; raises ValueError
        with a one-line message naming the field and what to change."""
        models = _check_static(self)
        v = {f.name: np.asarray(getattr(self, f.name), np.float64)
             for f in dataclasses.fields(self) if f.metadata.get("pytree_node", True)}
        _check_shapes(v, len(models))
        _check_signs(v)
        _check_geometry(v)
        _check_distributions(v, models)
        return self


def _check_static(params: EnvParams) -> tuple[str, ...]:
    """The static fields name known modes and models; returns the filter models."""
    if params.obs_mode not in OBS_MODES:
        _bad(f"obs_mode={params.obs_mode!r} is unknown; use one of {', '.join(OBS_MODES)}")
    if params.horizon_mode not in HORIZON_MODES:
        _bad(f"horizon_mode={params.horizon_mode!r} is unknown; use one of {', '.join(HORIZON_MODES)}")
    if params.imm_prediction not in PREDICTIONS:
        _bad(f"imm_prediction={params.imm_prediction!r} is unknown; use one of {', '.join(PREDICTIONS)}")
    models = tuple(params.imm_models)
    if not models or any(m not in FILTER_MODELS for m in models):
        _bad(f"imm_models={list(models)} must name at least one of {', '.join(FILTER_MODELS)}")
    return models


def _check_shapes(v: dict[str, np.ndarray], M: int) -> None:
    """Every leaf ``v[name]`` (float64) is finite and has its shape (``M`` filter models)."""
    for name, arr in v.items():
        if not np.all(np.isfinite(arr)):
            _bad(f"{name} must be finite, got {arr.tolist()}")
    shapes = {"box_size": (3,), "spawn_low": (3,), "spawn_high": (3,), "v_max": (3,),
              "pattern_probs": (len(PATTERNS),), "imm_transition": (M, M), "imm_q": (M,), "imm_rates": (M,),
              "imm_init_std": (3,), "sinusoid_amp": (2,), "circle_radius": (2,),
              "manoeuvre_interval": (2,)}
    for name, shape in shapes.items():
        if v[name].shape != shape:
            _bad(f"{name} must have shape {shape}, got {v[name].shape}")
    if v["gate_x"].ndim != 1 or v["gate_x"].size < 1:
        _bad(f"gate_x must be a 1-D list of at least one gate x position, got {v['gate_x'].tolist()}")


def _check_signs(v: dict[str, np.ndarray]) -> None:
    """Sizes, speeds and rates are positive or non-negative; step counts whole and in range."""
    positive = ["box_size", "v_max", "drone_speed_mult", "dt", "max_steps", "gate_radius",
                "max_horizon", "imm_init_std", "max_accel", "max_jerk_rms",
                "sinusoid_amp", "circle_radius", "manoeuvre_interval"]
    for name in positive:
        if np.any(v[name] <= 0):
            _bad(f"{name} must be > 0, got {v[name].tolist()}")
    for name in ["gate_speed", "gate_speed_mult", "meas_noise_std", "imm_q", "cv_q", "imm_rates"]:
        if np.any(v[name] < 0):
            _bad(f"{name} must be >= 0, got {v[name].tolist()}")
    if v["max_horizon"] > HORIZON_GRID - 1:
        _bad(f"max_horizon={float(v['max_horizon'])} must be at most {HORIZON_GRID - 1} steps")
    if v["max_steps"] != math.floor(v["max_steps"]):
        _bad(f"max_steps must be a whole number, got {v['max_steps']}")


def _check_geometry(v: dict[str, np.ndarray]) -> None:
    """The spawn area, the gates and the end line fit in the box, in course order."""
    box = v["box_size"]
    if np.any(v["spawn_low"] < 0) or np.any(v["spawn_high"] > box) or np.any(v["spawn_low"] > v["spawn_high"]):
        _bad(f"spawn area {v['spawn_low'].tolist()}..{v['spawn_high'].tolist()} must lie inside "
             f"the box 0..{box.tolist()} with spawn_low <= spawn_high")
    r = float(v["gate_radius"])
    if 2 * r >= min(box[1], box[2]):
        _bad(f"gate_radius={r} m leaves no room for a gate in a {box[1]} x {box[2]} m cross-section; "
             "make it smaller than half the box's y and z sizes")
    gx = v["gate_x"]
    if np.any(gx <= v["spawn_high"][0]) or np.any(gx >= v["end_x"]) or np.any(np.diff(gx) <= 0):
        _bad(f"gate_x={gx.tolist()} must be increasing and lie between the spawn area's end "
             f"(x={v['spawn_high'][0]}) and end_x={float(v['end_x'])}")
    if not 0 < v["end_x"] <= box[0]:
        _bad(f"end_x={float(v['end_x'])} must lie inside the box (0, {box[0]}]")


def _check_distributions(v: dict[str, np.ndarray], models: tuple[str, ...]) -> None:
    """Probabilities, fractions, (low, high) ranges and flags lie in their intervals."""
    p = v["pattern_probs"]
    if np.any(p < 0) or abs(p.sum() - 1) > 1e-4:
        _bad(f"pattern_probs={p.tolist()} must be >= 0 and sum to 1 (order: {', '.join(PATTERNS)})")
    rated = [m for m, r in zip(models, v["imm_rates"]) if m == "harmonic" and r <= 0]
    if rated:
        _bad(f"imm_rates must be > 0 for the harmonic model, got {v['imm_rates'].tolist()}")
    t = v["imm_transition"]
    if np.any(t < 0) or np.any(np.abs(t.sum(axis=1) - 1) > 1e-4):
        _bad(f"imm_transition={t.tolist()} must be >= 0 with each row (from-model) summing to 1")
    if not 0 <= v["meas_dropout"] < 1:
        _bad(f"meas_dropout={float(v['meas_dropout'])} must be in [0, 1)")
    if v["shaping_lateral"] < 0 or not 0 < v["shaping_gamma"] <= 1:
        _bad(f"shaping_lateral={float(v['shaping_lateral'])} must be >= 0 and shaping_gamma="
             f"{float(v['shaping_gamma'])} in (0, 1]")
    if not -1 <= v["forward_cos_min"] < 1:
        _bad(f"forward_cos_min={float(v['forward_cos_min'])} must be in [-1, 1)")
    for name in ["sinusoid_amp", "circle_radius", "manoeuvre_interval"]:
        if v[name][0] > v[name][1]:
            _bad(f"{name}={v[name].tolist()} must be a (low, high) range with low <= high")
    if v["check_feasibility"] not in (0.0, 1.0):
        _bad(f"check_feasibility must be 0 or 1, got {float(v['check_feasibility'])}")


def is_static(name: str) -> bool:
    """Whether EnvParams field ``name`` is static (a str or tuple that fixes the
    program: obs_mode, horizon_mode, imm_models, imm_prediction), not a pytree leaf."""
    return not _FIELDS[name].metadata.get("pytree_node", True)


_FIELDS = {f.name: f for f in dataclasses.fields(EnvParams)}


def _bad(message: str) -> None:
    raise ValueError(f"EnvParams: {message}")
