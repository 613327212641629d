"""Where a run stopped, to continue it: ``resume_point(path)`` reads a run
folder (config.json, policy.msgpack, metrics.csv and, where there is one,
trainer_state.msgpack) into the TrainConfig it was trained with and a
``Resume`` that ``train(config, path, resume=...)`` continues from.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import msgpack
from flax import serialization

from dronegates_jax.params import EnvParams
from dronegates_jax.runtime.distributed import agree, broadcast_bytes, processes
from dronegates_jax.runtime.files import read_float_csv
from dronegates_jax.storage.run_folder import (CONFIG_FILE, METRICS_FILE, POLICY_FILE, SUMMARY_FILE, TRAINER_FILE,
                                               RunError, load_run)
from dronegates_jax.training.train_config import TrainConfig


@dataclasses.dataclass(frozen=True)
class Resume:
    """Where a run stopped: its config.json (dict), parameters ((normaliser,
    policy, value)), env steps done, metrics rows and, where the run has one,
    its trainer_state.msgpack (bytes) and epoch length (training steps per
    epoch); ``env_params``: the course config.json records, which the
    continuation trains on (a scenario may have been retuned since)."""

    config: dict[str, Any]
    params: Any
    env_steps: int
    rows: list[dict[str, float]]
    trainer_state: bytes | None = None
    steps_per_epoch: int | None = None
    env_params: EnvParams | None = None


def resume_point(path: str | Path) -> tuple[TrainConfig, Resume]:
    """The TrainConfig and checkpoint to continue the run in ``path`` (raises RunError).
    The env-step count is the trainer state's own where there is one (the
    checkpoint the continuation starts from), else the summary's or the last
    metrics row's."""
    run = load_run(path)
    try:
        config = TrainConfig(**run.config["train"])
    except (KeyError, TypeError) as err:
        raise RunError(f"{Path(path) / CONFIG_FILE} has no usable training settings ({err}); it cannot be resumed")
    metrics = Path(path) / METRICS_FILE
    rows = read_float_csv(metrics) if metrics.is_file() else []
    trainer_file = Path(path) / TRAINER_FILE
    trainer_state = trainer_file.read_bytes() if trainer_file.is_file() else None
    if trainer_state is not None:
        steps = _trainer_env_steps(trainer_state, trainer_file)
    else:
        steps = int((run.summary or {}).get("env_steps") or (rows[-1]["env_steps"] if rows else 0))
    if steps <= 0:
        raise RunError(f"{path} has no completed epoch to resume from; start a new run")
    rows = [r for r in rows if r["env_steps"] <= steps]
    per_epoch = run.config.get("training_steps_per_epoch")
    return config, Resume(config=run.config, params=run.params, env_steps=steps, rows=rows,
                          trainer_state=trainer_state, steps_per_epoch=int(per_epoch) if per_epoch else None,
                          env_params=run.env_params)


def _trainer_env_steps(data: bytes, where: Path) -> int:
    try:
        count = serialization.msgpack_restore(data)["training"]["env_steps"]
        return (int(count["hi"]) << 32) | int(count["lo"])
    except Exception as err:  # msgpack raises several types for bad bytes
        raise RunError(f"{where} is not a readable trainer state ({type(err).__name__}); "
                       "delete it to resume from policy.msgpack alone") from None


def shared_resume_point(path: str | Path) -> tuple[TrainConfig, Resume]:
    """``resume_point(path)`` on every process (a collective with several):
    process 0 reads the run, and a ``RunError`` there ends every process with
    its one line (``distributed.agree``; exit 2); it then sends the files it
    read to the others, which read the same from a private copy, so no other
    host needs a copy of the run folder."""
    point, problem = None, None
    if processes().writer:
        try:
            point = resume_point(path)
        except RunError as err:
            problem = str(err)
    agree(problem)
    if not processes().several:
        return point
    if processes().writer:
        names = (CONFIG_FILE, POLICY_FILE, TRAINER_FILE, METRICS_FILE, SUMMARY_FILE)
        files = {n: (Path(path) / n).read_bytes() for n in names if (Path(path) / n).is_file()}
        broadcast_bytes(msgpack.packb(files))
        return point
    files = msgpack.unpackb(broadcast_bytes(None))
    with tempfile.TemporaryDirectory(prefix="dronegates-resume-") as copy:
        for name, data in files.items():
            (Path(copy) / name).write_bytes(data)
        return resume_point(copy)
