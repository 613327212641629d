"""Slow, obvious references for every kernel of the env step, in plain Python
and NumPy (float64), written from the definitions in the docstrings and
DESIGN.md, never by calling the package's own kernels: the tests in
test_oracles_*.py compare the JAX code with these.

Inputs are read from the JAX state (``np.asarray``) and the EnvParams; nothing
here imports ``dronegates_jax`` beyond the pattern and outcome names.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.linalg import expm

STATIC, BOUNCE, SINUSOID, CIRCLE, MANOEUVRE = range(5)
RUNNING, SUCCESS, BOUNDARY, MISSED_GATE, TIMEOUT, INFEASIBLE = range(6)
K_GRID = 128  # crossing times 0..127 are searched (params.HORIZON_GRID)


def f64(a):
    return np.asarray(a, np.float64)


# --- gates --------------------------------------------------------------------------


def gate_bounds(params):
    """Lowest and highest centre (y, z) keeping the ring in the box."""
    r = float(params.gate_radius)
    box = f64(params.box_size)
    return np.array([r, r]), box[1:] - r


def bounce_fold(p: float, lo: float, hi: float) -> float:
    """Where a gate that starts at ``lo`` and travels ``p - lo`` along the axis
    ends up, bounced elastically between the walls lo and hi, wall by wall."""
    if not math.isfinite(p):
        raise ValueError(f"cannot fold {p}")
    x, remaining = lo, abs(p - lo)
    direction = 1.0 if p >= lo else -1.0
    while True:
        wall = hi if direction > 0 else lo
        room = abs(wall - x)
        if remaining <= room:
            return x + direction * remaining
        x, remaining, direction = wall, remaining - room, -direction


def fold2(p, lo, hi):
    return np.array([bounce_fold(float(p[i]), float(lo[i]), float(hi[i])) for i in range(2)])


_M32 = 0xFFFFFFFF


def lowbias32(x: int) -> int:
    """Chris Wellons' lowbias32 hash on Python ints (uint32 wrap-around by masking)."""
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)


def hash_uniforms(seed: int, count: int, n: int) -> list[float]:
    """The manoeuvre draws: n uniforms in [0, 1) from (seed, switch count)."""
    base = lowbias32(seed ^ lowbias32((count * 0x9E3779B9) & _M32))
    return [(lowbias32((base + i) & _M32) >> 8) / float(1 << 24) for i in range(n)]


def gate_dict(gates, i: int) -> dict:
    """Gate i of a GateState as plain Python / float64 values."""
    return dict(pattern=int(gates.pattern[i]), pos=f64(gates.pos[i]), unit=f64(gates.unit[i]),
                accel=f64(gates.accel[i]), anchor=f64(gates.anchor[i]), size=float(gates.size[i]),
                phase=float(gates.phase[i]), spin=float(gates.spin[i]), timer=int(gates.timer[i]),
                seed=int(gates.seed[i]), count=int(gates.count[i]))


def gate_step(g: dict, params) -> dict:
    """One step of dt seconds of one gate, by its pattern's law (gates.py's docstring)."""
    g = dict(g)
    lo, hi = gate_bounds(params)
    s = float(params.gate_speed) * float(params.gate_speed_mult)
    dt = float(params.dt)
    old = g["pos"].copy()
    pat = g["pattern"]
    if pat in (BOUNCE, MANOEUVRE):
        a = g["accel"] if pat == MANOEUVRE else np.zeros(2)
        pos = old + s * (g["unit"] * dt + 0.5 * a * dt * dt)  # the velocity is s * unit
        unit = g["unit"] + a * dt
        accel = g["accel"].copy()
        for ax in range(2):  # an elastic bounce: mirrored, the motion on that axis reversed
            if pos[ax] > hi[ax] or pos[ax] < lo[ax]:
                wall = hi[ax] if pos[ax] > hi[ax] else lo[ax]
                pos[ax] = 2 * wall - pos[ax]
                unit[ax], accel[ax] = -unit[ax], -accel[ax]
        g.update(pos=pos, unit=unit)
        if pat == MANOEUVRE:
            g["accel"] = accel
            g["timer"] -= 1
            if g["timer"] <= 0:
                g = manoeuvre_switch(g, params)
    elif pat == SINUSOID:  # peak speed s on a line through the anchor
        g["phase"] += s * dt / max(g["size"], 1e-6)
        g["pos"] = g["anchor"] + g["size"] * math.sin(g["phase"]) * g["unit"]
    elif pat == CIRCLE:  # speed s around the anchor, in the sense of spin
        g["phase"] += g["spin"] * s * dt / max(g["size"], 1e-6)
        g["pos"] = g["anchor"] + g["size"] * np.array([math.cos(g["phase"]), math.sin(g["phase"])])
    g["vel"] = (g["pos"] - old) / dt
    return g


def manoeuvre_switch(g: dict, params) -> dict:
    """A new segment: n steps (uniform whole number in the interval) of the
    constant acceleration that brings the velocity (units of s) to a target
    uniform in the unit disc."""
    u = hash_uniforms(g["seed"], g["count"], 3)
    n_lo, n_hi = (float(v) for v in f64(params.manoeuvre_interval))
    n = float(np.clip(math.floor(np.float32(n_lo) + np.float32(u[0]) * np.float32(n_hi - n_lo + 1.0)), n_lo, n_hi))
    target = math.sqrt(u[1]) * np.array([math.cos(2 * math.pi * u[2]), math.sin(2 * math.pi * u[2])])
    return dict(g, accel=(target - g["unit"]) / (n * float(params.dt)), timer=int(n), count=g["count"] + 1)


def gate_after(g: dict, k: int, params) -> np.ndarray:
    """Centre (2,) of a gate after k more steps."""
    for _ in range(int(k)):
        g = gate_step(g, params)
    return g["pos"]


# --- the filter's look-ahead ---------------------------------------------------------


def model_f3(kind: str, rate: float, dt: float) -> np.ndarray:
    """Per-axis transition (position, velocity, acceleration) over dt, from the
    model's definition (imm.py's docstring): cv forgets the acceleration."""
    if kind == "cv":
        return np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    if kind == "ca":  # dv/dt = a - rate v, da/dt = -rate a
        A = np.array([[0.0, 1.0, 0.0], [0.0, -rate, 1.0], [0.0, 0.0, -rate]])
    elif kind == "harmonic":  # da/dt = -rate^2 v
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -rate * rate, 0.0]])
    else:
        raise ValueError(kind)
    return expm(A * dt)


def model_f(kind: str, rate: float, dt: float) -> np.ndarray:
    """F (6, 6) over the state [y, z, vy, vz, ay, az]."""
    F = np.zeros((6, 6))
    F3 = model_f3(kind, rate, dt)
    for r in range(3):
        for c in range(3):
            for ax in range(2):
                F[2 * r + ax, 2 * c + ax] = F3[r, c]
    return F


def filter_models(params):
    """(kinds, rates, transition) of the env's filter for its obs_mode."""
    if params.obs_mode == "cv":
        return ("cv",), np.zeros(1), np.ones((1, 1))
    kinds = tuple(params.imm_models)
    return kinds, f64(params.imm_rates), f64(params.imm_transition)


@functools.lru_cache(maxsize=64)
def _model_f_cached(kind: str, rate: float, dt: float) -> np.ndarray:
    return model_f(kind, rate, dt)


class IMMPath:
    """The filter's predicted centre k steps ahead without measurements, row by
    row on demand. "switching": k IMM cycles of mixing then each model's
    prediction, the mode probabilities becoming the predicted ones (as
    filterpy's IMMEstimator does with no update); "frozen": each model
    extrapolated alone, weighted by today's mode probabilities."""

    def __init__(self, means, mode_probs, params):
        kinds, rates, self.T = filter_models(params)
        self.F = [_model_f_cached(k, float(r), float(params.dt)) for k, r in zip(kinds, rates)]
        self.frozen = params.imm_prediction == "frozen"
        self.mu0 = self.mu = f64(mode_probs)
        self.x0 = self.x = [f64(m) for m in means]
        self.rows = []

    def __call__(self, k: int) -> np.ndarray:
        M, T = len(self.F), self.T
        while len(self.rows) <= int(k):
            n = len(self.rows)
            if self.frozen:
                self.rows.append(sum(self.mu0[j] * (np.linalg.matrix_power(self.F[j], n) @ self.x0[j])[:2]
                                     for j in range(M)))
                continue
            self.rows.append(sum(self.mu[j] * self.x[j][:2] for j in range(M)))
            cbar = np.array([sum(T[i, j] * self.mu[i] for i in range(M)) for j in range(M)])
            # a model no probability flows into keeps its mean (its weight is 0)
            mixed = [sum(T[i, j] * self.mu[i] / cbar[j] * self.x[i] for i in range(M)) if cbar[j] > 0 else self.x[j]
                     for j in range(M)]
            self.x = [self.F[j] @ mixed[j] for j in range(M)]
            self.mu = cbar  # as filterpy: not renormalised (a row of a float32 transition sums to 1 +- 1e-5)
        return self.rows[int(k)]


def imm_path(means, mode_probs, params, num_steps: int) -> np.ndarray:
    """IMMPath's rows 0..num_steps-1, (num_steps, 2)."""
    path = IMMPath(means, mode_probs, params)
    return np.array([path(k) for k in range(num_steps)])


# --- the crossing time ---------------------------------------------------------------


def per_step(params) -> np.ndarray:
    return f64(params.v_max) * float(params.drone_speed_mult) * float(params.dt)


def target_x(pos, gates_passed, params) -> float:
    G = len(f64(params.gate_x))
    return float(params.end_x) if gates_passed >= G else float(f64(params.gate_x)[gates_passed])


def excess(k, centre, pos, gates_passed, params) -> float:
    """Steps the drone lacks to be on the gate's plane at ``centre`` after k
    steps at full speed on each axis, axis by axis (x alone after the last gate)."""
    step = per_step(params)
    need = [max(target_x(pos, gates_passed, params) - pos[0], 0.0) / step[0]]
    if gates_passed < len(f64(params.gate_x)):
        need += [abs(centre[0] - pos[1]) / step[1], abs(centre[1] - pos[2]) / step[2]]
    return max(need) - k


def crossing_time(centre_at, pos, gates_passed, params, tol=2e-4):
    """The earliest k <= max_horizon (k < 128) with excess <= 0, else the k of
    least excess (the earliest of equals). ``centre_at(k)`` gives the centre.
    Returns (k, ks): ks holds every k a float32 evaluation may pick instead,
    where an excess lies within ``tol`` steps of 0 or of the least."""
    pos = f64(pos)
    ex = {}
    for k in range(K_GRID):
        if k > float(params.max_horizon):
            break
        ex[k] = excess(k, centre_at(k), pos, gates_passed, params)
        if ex[k] <= -tol:
            break
    ks, earlier_surely_out = set(), True
    for j, e in ex.items():  # j can be the first reachable k if nothing before surely is
        if e <= tol and earlier_surely_out:
            ks.add(j)
        earlier_surely_out &= e > -tol
    reach = [j for j, e in ex.items() if e <= 0.0]
    if reach:
        return reach[0], ks | {reach[0]}
    best = min(ex.values())
    k = min(j for j, e in ex.items() if e == best)
    return k, {k} | ks | {j for j, e in ex.items() if e - best < tol}


def paper_horizon(pos, meas, gates_passed, steps, path_length, params) -> float:
    """Algorithm 2: round(distance to the measured gate / average speed)."""
    G = len(f64(params.gate_x))
    pos = f64(pos)
    if gates_passed >= G:
        target = np.array([float(params.end_x), pos[1], pos[2]])
    else:
        target = np.array([f64(params.gate_x)[gates_passed], *f64(meas)])
    dt = float(params.dt)
    avg = path_length / max(steps, 1) / dt if steps > 0 else np.linalg.norm(f64(params.v_max) * float(params.drone_speed_mult))
    k = round(np.linalg.norm(target - pos) / max(avg, 1e-6) / dt)
    return float(np.clip(k, 0.0, float(params.max_horizon)))


# --- observation (eq. 16 and the slots after it) ----------------------------------------


def observation(pos, meas, meas_vel, gates_passed, steps, path_length, pred, k, params) -> np.ndarray:
    """Every slot of env.observation's docstring, one by one."""
    box = f64(params.box_size)
    G = len(f64(params.gate_x))
    pos = f64(pos)
    done_all = gates_passed >= G
    if done_all:
        target = np.array([float(params.end_x), pos[1], pos[2]])
        pred = pos[1:]
    else:
        target = np.array([f64(params.gate_x)[gates_passed], *f64(meas)])
    dt = float(params.dt)
    v = f64(params.v_max)
    avg = path_length / max(steps, 1) / dt
    pred3 = np.array([target[0], *f64(pred)])
    offset = pred3 - pos
    reach = max(offset[0], 0.0) * min(v[1], v[2]) / v[0]
    shortfall = max(np.linalg.norm(offset[1:]) - float(params.gate_radius) - reach, 0.0)
    x_step = v[0] * float(params.drone_speed_mult) * dt
    obs = [
        *(2 * pos / box - 1),
        *(2 * target / box - 1),
        np.linalg.norm(target - pos) / box[0],
        avg / np.linalg.norm(v),
        *((np.zeros(2) if done_all else f64(meas_vel)) / max(float(params.gate_speed), 1e-3)),
        *(2 * pred3[1:] / box[1:] - 1),
        *(2 * offset / box),
        k / float(params.max_horizon),
        gates_passed / G,
        steps / float(params.max_steps),
        shortfall / box[1],
        float(np.clip(offset[0] / (max(k, 1.0) * x_step), 0.0, 1.0)),
    ]
    return np.array(obs)


# --- one step's motion, passage, outcome and reward (eq. 6) -------------------------------


def crossing_of_ring(p0, p1, g0, g1, gate_x, radius):
    """(crossed, passed): the segment p0 -> p1 crosses x = gate_x forwards, and
    at that moment lies within ``radius`` of the ring's centre, both moving
    linearly over the step."""
    if not (p0[0] < gate_x <= p1[0]):
        return False, False
    s = (gate_x - p0[0]) / (p1[0] - p0[0])
    at = p0[1:] + s * (p1[1:] - p0[1:])
    centre = g0 + s * (g1 - g0)
    return True, bool(np.sum((at - centre) ** 2) <= radius**2)


class PathRecord:
    """The flown velocities from rest, for peak acceleration and RMS jerk."""

    def __init__(self):
        self.vels = [np.zeros(3)]

    def add(self, vel):
        self.vels.append(f64(vel))

    def stats(self, dt) -> tuple[float, float]:
        """(peak |acceleration| m/s^2, RMS |jerk| m/s^3) of the path so far."""
        v = np.array(self.vels)
        acc = np.diff(v, axis=0) / dt
        if len(acc) == 0:
            return 0.0, 0.0
        jerk = np.diff(np.vstack([np.zeros(3), acc]), axis=0) / dt
        return float(np.linalg.norm(acc, axis=1).max()), math.sqrt(np.sum(jerk**2) / len(acc))

    def feasible(self, params, dt) -> bool:
        v = np.array(self.vels)
        acc = np.diff(v, axis=0) / dt
        if len(acc) == 0:
            return True
        jerk = np.diff(np.vstack([np.zeros(3), acc]), axis=0) / dt
        peak = np.linalg.norm(acc, axis=1).max()
        rms = math.sqrt(np.sum(jerk**2) / len(acc))
        return peak <= float(params.max_accel) and rms <= float(params.max_jerk_rms)


def step_outcome(pos0, gates_passed, steps, gate_pos0, gate_pos1, action, params, record: PathRecord,
                 done=False):
    """Everything one step decides before sensing: the new position, the
    passage of the active gate, the outcome, and the reward terms of eq. 6
    plus the project's timeout penalty and lateral shaping.

    gate_pos0 / gate_pos1 (G, 2): every gate's centre before and after the step."""
    G = len(f64(params.gate_x))
    dt = float(params.dt)
    a = np.clip(f64(action), -1.0, 1.0)
    vel = a * f64(params.v_max) * float(params.drone_speed_mult)
    p0 = f64(pos0)
    p1 = p0 + vel * dt
    crossed = passed = False
    if gates_passed < G:
        crossed, passed = crossing_of_ring(p0, p1, gate_pos0[gates_passed], gate_pos1[gates_passed],
                                           float(f64(params.gate_x)[gates_passed]), float(params.gate_radius))
    hit = crossed and not passed
    box = f64(params.box_size)
    out = not bool(np.all((p1 >= 0) & (p1 <= box)))
    new_passed = gates_passed + int(passed)
    record.add(vel)
    feasible = record.feasible(params, dt)
    reached = new_passed >= G and p1[0] >= float(params.end_x)
    crashed = out or hit
    infeasible = reached and not crashed and float(params.check_feasibility) > 0.5 and not feasible
    success = reached and not crashed and not infeasible
    terminated = crashed or success or infeasible
    truncated = steps + 1 >= float(params.max_steps) and not terminated
    if success:
        outcome = SUCCESS
    elif hit:
        outcome = MISSED_GATE
    elif out:
        outcome = BOUNDARY
    elif infeasible:
        outcome = INFEASIBLE
    elif truncated:
        outcome = TIMEOUT
    else:
        outcome = RUNNING

    def true_target(gp, pos, gpos):
        if gp >= G:
            return np.array([float(params.end_x), pos[1], pos[2]])
        return np.array([f64(params.gate_x)[gp], *gpos[gp]])

    target = true_target(gates_passed, p0, gate_pos0)
    move, to_target = p1 - p0, target - p0
    aligned = float(move @ to_target) > float(params.forward_cos_min) * np.linalg.norm(move) * np.linalg.norm(to_target)
    closer = np.linalg.norm(target - p1) < np.linalg.norm(to_target) or (p0[0] < target[0] <= p1[0])
    c = float(params.shaping_lateral)
    phi0 = -c * np.linalg.norm(target[1:] - p0[1:])
    phi1 = 0.0 if (terminated or truncated) else -c * np.linalg.norm(true_target(new_passed, p1, gate_pos1)[1:] - p1[1:])
    terms = {
        "r_gate": float(params.reward_gate) * passed,
        "r_forward": float(params.reward_forward) * (aligned and closer),
        "r_complete": float(params.reward_complete) * success,
        "r_collision": float(params.penalty_collision) * crashed,
        "r_time": float(params.penalty_time) * (gates_passed + 1),
        "r_timeout": float(params.penalty_timeout) * truncated,
        "r_shaping": float(params.shaping_gamma) * phi1 - phi0,
    }
    if done:
        terms = {n: 0.0 for n in terms}
    return dict(pos=p1, passed=passed, crossed=crossed, gates_passed=new_passed, outcome=outcome,
                success=success, crashed=crashed, truncated=truncated, terminated=terminated,
                done=terminated or truncated, terms=terms, reward=sum(terms.values()))
