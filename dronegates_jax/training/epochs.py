"""The epochs of a run, pipelined: JAX dispatches asynchronously, so each epoch
is queued before the previous one's checkpoint is written, and that
checkpoint's probe episodes run beside it (the epoch donates its input, so the
checkpoint works from a host copy). The evaluator is traced in a thread beside
XLA's compile of the first epoch's programs and compiled (or loaded) while the
first epochs run; their checkpoints wait until it is ready.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import jax
import numpy as np

from dronegates_jax.params import EnvParams
from dronegates_jax.training.checkpoints import Checkpoints


class _Stopped(Exception):
    """A background compile given up: the run it was for has stopped."""


class EpochPipeline:
    """Runs a PPOLoop's epochs and checkpoints each through ``checkpoints``,
    its probe being ``probe`` (make_evaluator's) on ``env_params`` with ``probe_key``;
    ``t_start`` (time.perf_counter()) is when the run began. With several
    processes only process 0 checkpoints: the others pass None for both (every
    process still joins the gather of each epoch's state, a collective)."""

    def __init__(self, loop, checkpoints: Checkpoints | None, probe, env_params: EnvParams, probe_key: jax.Array,
                 t_start: float):
        self.loop, self.checkpoints, self.probe = loop, checkpoints, probe
        self.env_params, self.probe_key, self.t_start = env_params, probe_key, t_start
        self.pending: list[tuple[Any, float]] = []  # (host copy of a LoopState, seconds into the run at its end)
        self.writing = False  # checkpoints being written (a Ctrl-C there stops the run at once)

    def run(self, loop_state, epochs: int) -> tuple[Any, bool]:
        """Runs ``epochs`` epochs from ``loop_state``: (the parameters after the
        last one, on the host, False), or (None, True) after a Ctrl-C, with the
        epochs already run checkpointed unless it came while checkpoints were written."""
        try:
            loop_state = self._first_epoch(loop_state)
            from dronegates_jax.viz import plots  # noqa: F401  (imported while the first epoch runs)

            for k in range(epochs):
                host_state = self.loop.host_state(loop_state)  # waits for epoch k
                self.pending.append((host_state, time.perf_counter() - self.t_start))
                if k + 1 < epochs:
                    loop_state, _ = self.loop.epoch(loop_state)
                self.write_pending(wait=k + 1 == epochs)
            return self.loop.params(host_state), False
        except KeyboardInterrupt:
            if not self.writing:
                try:
                    self.write_pending(wait=True)  # the evaluator is seconds away at most
                except KeyboardInterrupt:
                    pass
            return None, True

    def _first_epoch(self, loop_state):
        """Dispatches the first epoch; a cold run traces the evaluator beside
        XLA's compile of the epoch's first program (tracing is Python on one
        core, the compile leaves part of the second), then compiles it once
        the epoch's programs are compiled, while the first epochs run."""
        if self.probe is None:  # nothing to prepare beside the epoch's programs
            loop_state, _ = self.loop.epoch(loop_state)
            return loop_state
        first_params = jax.tree.map(np.array, self.loop.params(loop_state))  # copies, not views of donated buffers
        epoch_compiled, stopped = threading.Event(), []

        def after_epoch_programs():
            epoch_compiled.wait()
            if stopped:  # the run ended before its first epoch: no evaluator to compile
                raise _Stopped()

        def prepare_probe():
            self.probe.prepare_in_background(first_params, self.env_params, self.probe_key,
                                             before_compile=after_epoch_programs)

        try:
            self.loop.prepare(loop_state, before_compile=prepare_probe)
            loop_state, _ = self.loop.epoch(loop_state)
        except BaseException:
            stopped.append(True)
            raise
        finally:
            epoch_compiled.set()
        prepare_probe()  # when the epoch's programs were loaded instead (a no-op otherwise)
        return loop_state

    def write_pending(self, wait: bool) -> None:
        """The pending epochs' checkpoints, in order, once the evaluator is
        ready (``wait``: waiting for it)."""
        if self.checkpoints is None:
            self.pending.clear()
            return
        if self.pending and (wait or self.probe.ready):
            self.writing = True
            results = [self.probe(self.loop.params(h), self.env_params, self.probe_key)
                       for h, _ in self.pending]  # all queued first
            for result in results:
                host_state, wall = self.pending.pop(0)
                self.checkpoints.write(host_state, result, wall)
            self.writing = False
