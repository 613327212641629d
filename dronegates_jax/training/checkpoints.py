"""A run's per-epoch checkpoint: policy.msgpack, a snapshot when one is due, a
metrics.csv row from the epoch's probe episodes, trainer_state.msgpack (last:
a resume starts from it, so every step it counts has its metrics row), the
TensorBoard scalars and the progress callback. Every file is written
atomically, so an interrupted run stays loadable and resumable.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dronegates_jax.runtime.files import atomic_write_bytes, atomic_write_text
from dronegates_jax.storage.run_folder import METRICS_FILE, POLICY_FILE, SNAPSHOT_DIR, TRAINER_FILE, params_to_bytes

METRIC_COLUMNS = ["env_steps", "wall_seconds", "episode_reward", "episode_reward_std", "episode_length",
                  "episode_length_std", "success_rate", "gates_passed", "steps_per_s"]
"""metrics.csv's columns: env steps, seconds into the run, the probe episodes'
mean and std of return and length (steps), success (fraction) and gates
passed, and env steps per second since the run (or its continuation) began."""


@dataclasses.dataclass
class Progress:
    """What a progress callback receives: env steps done, of total planned."""

    env_steps: int
    total_steps: int
    wall_seconds: float
    metrics: dict[str, float]


def snapshot_steps(total: int, n: int) -> list[int]:
    """The env steps after which the ``n`` snapshots of a ``total``-step run are due (evenly spread)."""
    return [int(total * (i + 1) / (n + 1)) for i in range(n)]


class Checkpoints:
    """Writes the checkpoints of a run in ``out`` whose ``loop`` (a PPOLoop)
    runs from env step ``start`` to ``total``; ``rows`` are the metrics rows
    so far (a resumed run's), appended to in place."""

    def __init__(self, out: Path, loop, start: int, total: int, rows: list[dict[str, float]], snapshots: int,
                 tensorboard: bool = False, progress: Callable[[Progress], None] | None = None):
        self.out, self.loop, self.start, self.total, self.rows = out, loop, start, total, rows
        self.progress = progress
        self.due = [s for s in snapshot_steps(total, snapshots) if s > start]
        self.last_step: int | None = None  # the env-step count of the last checkpoint written
        self.writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter  # only with --tensorboard: optional, not a declared dependency

            self.writer = SummaryWriter(str(out / "tensorboard"))

    def write(self, host_state: Any, probe_result: dict, wall: float) -> None:
        """Writes the checkpoint of ``host_state`` (a host copy of a LoopState,
        whose epoch ended ``wall`` seconds into the run); ``probe_result`` is
        its evaluation (the evaluator's per-episode dict), possibly still running."""
        step = self.loop.env_steps(host_state)
        params = self.loop.params(host_state)
        res = {k: np.asarray(v) for k, v in probe_result.items()}  # waits for the probe first: then only writes
        data = params_to_bytes(params)
        atomic_write_bytes(self.out / POLICY_FILE, data)
        while self.due and step >= self.due[0]:
            self.due.pop(0)
            atomic_write_bytes(self.out / SNAPSHOT_DIR / f"step_{step:09d}.msgpack", data)
        row = {"env_steps": step, "wall_seconds": round(wall, 3),
               "episode_reward": float(res["return"].mean()), "episode_reward_std": float(res["return"].std()),
               "episode_length": float(res["length"].mean()), "episode_length_std": float(res["length"].std()),
               "success_rate": float(res["success"].mean()), "gates_passed": float(res["gates_passed"].mean()),
               "steps_per_s": round((step - self.start) / wall, 1)}
        self.rows.append(row)
        self.write_metrics()
        atomic_write_bytes(self.out / TRAINER_FILE, self.loop.to_bytes(host_state))
        self.last_step = step
        if self.writer is not None:
            for name in ("episode_reward", "episode_length", "success_rate", "gates_passed", "steps_per_s"):
                self.writer.add_scalar(f"eval/{name}", row[name], step)
            self.writer.flush()
        if self.progress is not None:
            self.progress(Progress(step, self.total, wall, row))

    def write_metrics(self) -> None:
        lines = [",".join(METRIC_COLUMNS)] + [
            ",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in METRIC_COLUMNS)
            for r in self.rows]
        atomic_write_text(self.out / METRICS_FILE, "\n".join(lines) + "\n")

    def close(self) -> None:
        """Writes metrics.csv (also when no checkpoint was written) and closes the TensorBoard writer."""
        self.write_metrics()
        if self.writer is not None:
            self.writer.close()
