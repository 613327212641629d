"""Prediction error at the actual crossing, and the scripted flyer's success.

    python benchmarks/prediction.py [--episodes 1024] [--gate-mults 1 3 6] [--modes none cv imm oracle]

For every gate pattern (each course made of that pattern only) x gate speed x
observation mode, the scripted controller (``scripted.steer_to_prediction``,
reading only the observation) flies ``--episodes`` fresh episodes through
``dg.reset``/``dg.step``. For each gate the drone reached (passed or hit), the
error is the distance between the predicted centre in each observation of
the approach (obs[10:12], every step while that gate was active) and the
gate's true centre when the drone actually crossed its plane (interpolated
within the crossing step); the figure is the mean over approach steps and
gates. Also the mean mode probability of each filter model over the same
steps, and the success rate. Saves benchmarks/results/prediction.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import dronegates_jax as dg  # noqa: E402
from dronegates_jax.scripted import steer_to_prediction  # noqa: E402


def _fly(params: dg.EnvParams, key: jax.Array, n: int, steps: int):
    k_reset, k_steps = jax.random.split(key)
    obs, state = jax.vmap(dg.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)
    start = (state.pos, state.gates.pos)

    def body(carry, k):
        obs, state = carry
        live = ~state.done
        action = steer_to_prediction(obs, params)
        obs, state, _, _, _ = jax.vmap(dg.step, in_axes=(0, 0, 0, None))(jax.random.split(k, n), state, action, params)
        probs = state.filt.mode_probs if state.filt is not None else jnp.zeros((n, 0))
        return (obs, state), {"pos": state.pos, "gates": state.gates.pos, "pred": obs[:, 10:12],
                              "gates_passed": state.gates_passed, "live": live, "probs": probs,
                              "horizon": obs[:, 15]}

    (_, final), trace = jax.lax.scan(body, (obs, state), jax.random.split(k_steps, steps))
    return trace, start, final.gates.pattern, final


fly = jax.jit(_fly, static_argnums=(2, 3))


def analyse(params: dg.EnvParams, trace, start, patterns, final) -> dict:
    """Per-gate errors at the actual crossing and mode probabilities over the approach."""
    box_yz = np.asarray(params.box_size)[1:]
    t = {k: np.asarray(v) for k, v in trace.items()}
    pos = np.concatenate([np.asarray(start[0])[None], t["pos"]])          # (T+1, N, 3)
    gates = np.concatenate([np.asarray(start[1])[None], t["gates"]])      # (T+1, N, G, 2)
    pred = (t["pred"] + 1.0) / 2.0 * box_yz                                # (T, N, 2)
    gp, live = t["gates_passed"], t["live"]
    gate_x = np.asarray(params.gate_x)
    T, N = gp.shape
    errors, probs, pats, horizons = [], [], [], []
    for i, gx in enumerate(gate_x):
        # crossing step: the step (index s, from pos[s] to pos[s+1]) that crosses the plane while alive
        cross = (pos[:-1, :, 0] < gx) & (pos[1:, :, 0] >= gx) & live
        has = cross.any(axis=0)
        s = np.argmax(cross, axis=0)
        n_idx = np.arange(N)
        x0, x1 = pos[s, n_idx, 0], pos[s + 1, n_idx, 0]
        frac = np.clip((gx - x0) / np.maximum(x1 - x0, 1e-9), 0, 1)[:, None]
        true = gates[s, n_idx, i] + frac * (gates[s + 1, n_idx, i] - gates[s, n_idx, i])  # (N, 2)
        # approach: observations after step u (u < s) while gate i was the active one
        u = np.arange(T)[:, None]
        active = (gp == i) & (u < s[None]) & live
        err = np.linalg.norm(pred - true[None], axis=-1)                   # (T, N)
        cnt = active.sum(axis=0)
        ok = has & (cnt > 0)
        errors.append(np.where(ok, (err * active).sum(0) / np.maximum(cnt, 1), np.nan))
        if t["probs"].shape[-1]:
            probs.append(np.where(ok[:, None], (t["probs"] * active[..., None]).sum(0) / np.maximum(cnt, 1)[:, None],
                                  np.nan))
        pats.append(np.asarray(patterns)[:, i])
    return {"errors": np.stack(errors, 1), "probs": np.stack(probs, 1) if probs else None,
            "patterns": np.stack(pats, 1), "success": np.asarray(final.success)}


def measure(params: dg.EnvParams, key, n: int) -> dict:
    trace, start, patterns, final = fly(params, key, n, int(params.max_steps))
    return analyse(params, trace, start, patterns, final)


def only(pattern: int) -> tuple:
    p = [0.0] * len(dg.PATTERNS)
    p[pattern] = 1.0
    return tuple(p)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--gate-mults", type=float, nargs="+", default=[1.0, 3.0, 6.0])
    ap.add_argument("--modes", nargs="+", default=["none", "cv", "imm", "oracle"])
    ap.add_argument("--scenario", default="paper")
    args = ap.parse_args(argv)
    base = dg.SCENARIOS[args.scenario]
    for g in args.gate_mults:
        for mode in args.modes:
            cells = []
            for pi, name in enumerate(dg.PATTERNS):
                p = base.replace(gate_speed_mult=g, obs_mode=mode, pattern_probs=only(pi))
                r = measure(p, jax.random.PRNGKey(0), args.episodes)
                e = np.nanmean(r["errors"])
                pr = np.nanmean(r["probs"], axis=(0, 1)) if r["probs"] is not None else []
                cells.append(f"{name} {e:.3f} ({100*r['success'].mean():.0f}%)" +
                             (f" p={np.round(pr, 2).tolist()}" if len(pr) > 1 else ""))
            pm = base.replace(gate_speed_mult=g, obs_mode=mode)
            succ = measure(pm, jax.random.PRNGKey(1), args.episodes)["success"].mean()
            print(f"x{g:g} {mode:6s} mix {100*succ:5.1f}% | " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
