"""The paper's figures, drawn with matplotlib (Agg backend, files only).

Every function writes one image atomically and returns its path."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dronegates_jax.runtime.files import atomic_write_bytes  # noqa: E402


def _save(fig, path: str | Path, dpi: int = 120) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def rolling(values: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Rolling mean and std over the last ``window`` values (shorter at the start)."""
    values = np.asarray(values, float)
    mean = np.array([values[max(0, i - window + 1): i + 1].mean() for i in range(len(values))])
    std = np.array([values[max(0, i - window + 1): i + 1].std() for i in range(len(values))])
    return mean, std


def training_curve(rows: Sequence[dict], path: str | Path, window: int = 3) -> Path:
    """Figure 5: episode reward and episode length over training env steps.

    Each row is one evaluation of the current policy on fresh episodes (see
    training.train): points are its means, the solid lines a rolling mean over
    ``window`` evaluations, and the shading +- 1 std across that evaluation's
    episodes (blue: reward, red: length); below, the success rate."""
    steps = np.array([r["env_steps"] for r in rows], float)
    fig, (ax1, ax3) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True, height_ratios=[2, 1])
    ax2 = ax1.twinx()
    for ax, key, color, label in [(ax1, "episode_reward", "tab:blue", "episode reward"),
                                  (ax2, "episode_length", "tab:red", "episode length")]:
        y = np.array([r[key] for r in rows], float)
        spread = np.array([r.get(f"{key}_std", np.nan) for r in rows], float)
        m, s = rolling(y, window)
        if np.all(np.isfinite(spread)):
            s = spread
        ax.plot(steps, y, "o", color=color, alpha=0.5, ms=4)
        ax.plot(steps, m, "-", color=color, label=f"{label} (rolling mean of {window})")
        ax.fill_between(steps, y - s, y + s, color=color, alpha=0.15)
    ax1.set_ylabel("episode reward", color="tab:blue")
    ax2.set_ylabel("episode length [steps]", color="tab:red")
    lines = ax1.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax1.legend(lines, [ln.get_label() for ln in lines], loc="lower right", fontsize=8)
    ax1.set_title("Training curve (fresh evaluation episodes after each epoch, shading = +-1 std)")
    success = np.array([r["success_rate"] for r in rows], float)
    ax3.plot(steps, 100 * success, "-o", color="tab:green", ms=3)
    ax3.set_ylabel("success [%]")
    ax3.set_ylim(-2, 102)
    ax3.set_xlabel("environment steps")
    ax3.grid(alpha=0.3)
    return _save(fig, path)


def sweep_heatmap(rows: Sequence[dict], drone_mults, gate_mults, path: str | Path) -> Path:
    """Figure 9: success rate (%) for every drone x gate speed multiplier, each
    cell annotated "mean ± std", darker green = higher success."""
    drone_mults, gate_mults = list(drone_mults), list(gate_mults)
    mean = np.full((len(gate_mults), len(drone_mults)), np.nan)
    std = np.full_like(mean, np.nan)
    for r in rows:
        i, j = gate_mults.index(r["gate_speed_mult"]), drone_mults.index(r["drone_speed_mult"])
        mean[i, j], std[i, j] = 100 * r["success_rate"], 100 * r["success_rate_std"]
    fig, ax = plt.subplots(figsize=(1.2 * len(drone_mults) + 2.5, 0.9 * len(gate_mults) + 1.8))
    im = ax.imshow(mean, cmap="Greens", vmin=0, vmax=100, origin="lower", aspect="auto")
    for i in range(len(gate_mults)):
        for j in range(len(drone_mults)):
            color = "white" if mean[i, j] > 60 else "black"
            ax.text(j, i + 0.08, f"{mean[i, j]:.1f}", ha="center", va="center", color=color, fontsize=10)
            ax.text(j, i - 0.22, f"± {std[i, j]:.1f}", ha="center", va="center", color=color, fontsize=7)
    ax.set_xticks(range(len(drone_mults)), [f"{m:g}" for m in drone_mults])
    ax.set_yticks(range(len(gate_mults)), [f"{m:g}" for m in gate_mults])
    ax.set_xlabel("drone speed multiplier (× nominal v_max = [0.15, 0.10, 0.10] m/s)")
    ax.set_ylabel("gate speed multiplier (× 0.03 m/s)")
    ax.set_title("Success rate [%] by drone and gate speed")
    fig.colorbar(im, ax=ax, label="success rate [%]")
    return _save(fig, path)


def render_state(state, params, size=(6.4, 3.2), dpi=80) -> np.ndarray:
    """An RGB image (H, W, 3) uint8 of one state: top (x-y) and side (x-z)
    views with the drone, the gates (active one black) and the box."""
    fig, (top, side) = plt.subplots(1, 2, figsize=size, dpi=dpi)
    box = np.asarray(params.box_size)
    pos, gates = np.asarray(state.pos), np.asarray(state.gates.pos)
    passed, r = int(state.gates_passed), float(params.gate_radius)
    for ax, k, name in ((top, 1, "y"), (side, 2, "z")):
        for g in range(gates.shape[0]):
            x, c = float(np.asarray(params.gate_x)[g]), gates[g, k - 1]
            ax.plot([x, x], [c - r, c + r], color="black" if g == passed else "grey", lw=3)
        ax.plot(pos[0], pos[k], "o", color="tab:blue")
        ax.set_xlim(0, box[0])
        ax.set_ylim(0, box[k])
        ax.set_xlabel("x [m]")
        ax.set_ylabel(f"{name} [m]")
    top.set_title(f"step {int(state.steps)}, gates passed {passed}", fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image
