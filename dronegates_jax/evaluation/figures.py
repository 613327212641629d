"""Figures 4-8 of the paper and an animation, regenerated from a trained run.

``write_all(run, folder, key)`` records episodes of the run's policy on fixed
test courses (keys never used in training) and draws:
  fig4_imm_error.png      IMM error at the crossing time over one episode, gate changes marked
  fig5_training_curve.png from metrics.csv
  fig6_trajectories_3d.png 3-D paths through the gates, coloured by x-throttle
  fig7_snapshots.png      one course flown by the intermediate snapshots
  fig8_actions.png        normalised actions over an episode
  episode.gif             one episode: drone, moving gates and the predicted centre
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from dronegates_jax.viz import plots
from dronegates_jax.evaluation.episodes import rollout
from dronegates_jax.runtime.files import atomic_write_bytes, read_float_csv

plt = plots.plt
TEST_COURSES = 2**31 - 17  # base key of the fixed test courses (training keys are small integers)


def record(policy, params, key, episodes: int) -> dict[str, np.ndarray]:
    fn = jax.jit(rollout, static_argnums=(0, 3, 4, 5))
    res = fn(policy, params, key, episodes, int(params.max_steps), True)
    out = {k: np.asarray(v) for k, v in res.items() if k != "trace"}
    out.update({f"t_{k}": np.asarray(v) for k, v in res["trace"].items()})
    return out


def _episode(rec: dict, i: int) -> dict:
    """One episode's trace, cut at its end, with the start position prepended."""
    n = int(rec["t_live"][:, i].sum())
    pos = np.concatenate([rec["start_pos"][i][None], rec["t_pos"][:n, i]])
    return {"pos": pos, "action": rec["t_action"][:n, i], "gates": rec["t_gates"][:n, i],
            "gates0": rec["start_gates"][i], "pred": rec["t_pred"][:n, i], "err": rec["t_pred_error"][:n, i],
            "rel": rec["t_pred_error_rel"][:n, i], "passed": rec["t_gates_passed"][:n, i],
            "success": bool(rec["success"][i]), "length": n}


def fig4(ep: dict, params, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    steps = np.arange(1, ep["length"] + 1)
    live = ep["passed"] < params.num_gates
    ax.plot(steps[live], ep["err"][live], "-o", ms=3, label="|predicted - true| centre at crossing time")
    ax2 = ax.twinx()
    ax2.plot(steps[live], 100 * ep["rel"][live], color="tab:orange", alpha=0.6, label="relative error [%]")
    ax2.axhline(5, color="tab:orange", ls=":", lw=1)
    ax2.set_ylabel("relative error [%] (5 % dotted)", color="tab:orange")
    changes = steps[1:][np.diff(ep["passed"]) > 0]
    for c in changes:
        ax.axvline(c, color="grey", ls="--", lw=1)
    ax.set_xlabel("episode step (gate changes dashed)")
    ax.set_ylabel("absolute error [m]")
    ax.set_title("Figure 4: IMM prediction error at the crossing time")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    return plots._save(fig, path)


def _ring(ax, x, yz, r, **kw):
    t = np.linspace(0, 2 * np.pi, 60)
    ax.plot(np.full_like(t, x), yz[0] + r * np.cos(t), yz[1] + r * np.sin(t), **kw)


def _crossing_gates(ep: dict, params) -> list[np.ndarray]:
    """Each gate's centre at the step the drone crossed its plane (else its last position)."""
    out = []
    for g in range(params.num_gates):
        idx = np.flatnonzero(ep["passed"] > g)
        t = idx[0] if len(idx) else len(ep["gates"]) - 1
        out.append(ep["gates"][t, g])
    return out


def fig6(eps: list[dict], params, path: Path) -> Path:
    fig = plt.figure(figsize=(11, 8))
    box = np.asarray(params.box_size)
    sc = None
    for k, ep in enumerate(eps):
        ax = fig.add_subplot(2, 2, k + 1, projection="3d")
        p = ep["pos"]
        seg = np.stack([p[:-1], p[1:]], axis=1)
        # matplotlib's 3-D toolkit, loaded only for the one figure that draws in 3-D
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        lc = Line3DCollection(seg, cmap="viridis", norm=plt.Normalize(-1, 1), linewidths=2.5)
        lc.set_array(ep["action"][:, 0])
        ax.add_collection(lc)
        sc = lc
        for g, yz in enumerate(_crossing_gates(ep, params)):
            _ring(ax, float(params.gate_x[g]), yz, float(params.gate_radius), color="black", lw=1.2)
        ax.scatter(*p[0], color="grey", s=20)
        ax.set_xlim(0, box[0]); ax.set_ylim(0, box[1]); ax.set_zlim(0, box[2])
        ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.set_zlabel("z [m]")
        ax.set_title(f"test course {k + 1}: {'success' if ep['success'] else 'failure'}, {ep['length']} steps",
                     fontsize=9)
    fig.subplots_adjust(right=0.86, wspace=0.15)
    fig.colorbar(sc, cax=fig.add_axes([0.91, 0.25, 0.015, 0.5]), label="x-throttle (normalised action a_x)")
    fig.suptitle("Figure 6: trajectories through the gates (rings at the crossing time)")
    return plots._save(fig, path)


def fig7(traces: list[tuple[str, dict]], params, path: Path) -> Path:
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    colors = plt.cm.plasma(np.linspace(0.05, 0.85, len(traces)))
    for (label, ep), c in zip(traces, colors):
        p = ep["pos"]
        tag = f"{label} ({'success' if ep['success'] else 'failure'}, {ep['length']} steps)"
        ax1.plot(p[:, 0], p[:, 1], color=c, label=tag)
        ax2.plot(p[:, 0], p[:, 2], color=c)
    ref = traces[-1][1]
    for g, yz in enumerate(_crossing_gates(ref, params)):
        x, r = float(params.gate_x[g]), float(params.gate_radius)
        ax1.plot([x, x], [yz[0] - r, yz[0] + r], color="black", lw=3)
        ax2.plot([x, x], [yz[1] - r, yz[1] + r], color="black", lw=3)
    ax1.set_ylabel("y [m]"); ax2.set_ylabel("z [m]"); ax2.set_xlabel("x [m]")
    ax1.set_ylim(0, float(params.box_size[1])); ax2.set_ylim(0, float(params.box_size[2]))
    ax1.legend(fontsize=7, loc="upper left")
    ax1.set_title("Figure 7: one course flown at several training stages (gates at the final policy's crossings)")
    return plots._save(fig, path)


def fig8(ep: dict, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    for i, (name, c) in enumerate(zip("XYZ", ["tab:blue", "tab:green", "tab:red"])):
        ax.plot(np.arange(1, ep["length"] + 1), ep["action"][:, i], color=c, label=name)
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("episode step")
    ax.set_ylabel("normalised action (+1 = positive axis)")
    ax.legend(loc="lower right")
    ax.set_title("Figure 8: actions over an episode")
    return plots._save(fig, path)


def animation(ep: dict, params, path: Path, stride: int = 2) -> Path:
    # matplotlib's animation writer (Pillow), loaded only when an animation is drawn
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 3.6))
    box = np.asarray(params.box_size)
    r = float(params.gate_radius)

    def draw(t):
        for ax in (top, side):
            ax.clear()
        p = ep["pos"][: t + 2]
        top.plot(p[:, 0], p[:, 1], color="tab:blue")
        side.plot(p[:, 0], p[:, 2], color="tab:blue")
        for ax, k in ((top, 0), (side, 1)):
            for g in range(params.num_gates):
                x, c = float(params.gate_x[g]), ep["gates"][t, g, k]
                active = int(ep["passed"][t]) == g
                ax.plot([x, x], [c - r, c + r], color="black" if active else "grey", lw=3 if active else 1.5)
            g = min(int(ep["passed"][t]), params.num_gates - 1)
            if int(ep["passed"][t]) < params.num_gates:
                ax.plot(float(params.gate_x[g]), ep["pred"][t, k], "x", color="tab:orange", ms=9, mew=2)
        top.set_xlim(0, box[0]); top.set_ylim(0, box[1]); side.set_xlim(0, box[0]); side.set_ylim(0, box[2])
        top.set_xlabel("x [m]"); top.set_ylabel("y [m]"); side.set_xlabel("x [m]"); side.set_ylabel("z [m]")
        top.set_title(f"top view, step {t + 1}"); side.set_title("side view (x: predicted centre)")

    frames = list(range(0, ep["length"], stride))
    anim = FuncAnimation(fig, draw, frames=frames)
    buf_path = path.with_suffix(".tmp.gif")
    anim.save(buf_path, writer=PillowWriter(fps=8))
    plt.close(fig)
    data = buf_path.read_bytes()
    buf_path.unlink()
    return atomic_write_bytes(path, data)


def write_all(run, folder: str | Path, key=None) -> list[Path]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    params = run.env_params.replace(drone_speed_mult=1.0, gate_speed_mult=1.0)
    rec = record(run.policy, params, jax.random.PRNGKey(TEST_COURSES), 16)
    eps = [_episode(rec, i) for i in range(16)]
    i_main = next((i for i, e in enumerate(eps) if e["success"]), 0)
    main = eps[i_main]
    paths = [fig4(main, params, folder / "fig4_imm_error.png")]
    metrics = run.path / "metrics.csv"
    if metrics.is_file():
        rows = read_float_csv(metrics)
        if rows:
            paths.append(plots.training_curve(rows, folder / "fig5_training_curve.png"))
    paths.append(fig6(eps[:4], params, folder / "fig6_trajectories_3d.png"))
    traces = []
    for step, policy in run.snapshots():
        r = record(policy, params, jax.random.PRNGKey(TEST_COURSES), 16)
        traces.append((f"{step / 1e3:.0f}k steps", _episode(r, i_main)))
    traces.append((f"final ({run.summary['env_steps'] / 1e3:.0f}k steps)" if run.summary else "final", main))
    paths.append(fig7(traces, params, folder / "fig7_snapshots.png"))
    paths.append(fig8(main, folder / "fig8_actions.png"))
    paths.append(animation(main, params, folder / "episode.gif"))
    return paths
