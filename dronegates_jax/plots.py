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

from dronegates_jax.io import atomic_write_bytes  # noqa: E402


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
