"""Starting a run of several processes on JAX's multi-controller runtime
(``jax.distributed``) from the command lines' flags, and this process's place
among them.

    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0
    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1

``add_flags(ap)`` adds --coordinator, --num-processes, --process-id and
--connect-timeout. ``check_flags(args)`` turns them into a ``Launch`` (None:
one process), or fails with one line and exit 2 (only some of the three
given, a process id outside [0, N), an address that is not HOST:PORT, a
timeout <= 0); it imports no JAX, so it runs before XLA_FLAGS is set.
``start(launch)`` checks that process 0's port is free or waits (at most the
connect timeout, seconds) for the coordinator to answer, routes the C-level
output through the relay (``relay.relay_output``), sets the CPU collectives
to gloo and calls ``jax.distributed.initialize`` with a heartbeat timeout of
HEARTBEAT_SECONDS, so that a process that dies ends the others within
seconds; it returns this process's ``Processes``. Under SLURM or Open MPI
with more than one task the flags may be left out: JAX then reads the job's
own variables.

``processes()`` is this process's place, one process until ``start`` joined
several; the collectives and the exit handling read it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import socket
import time

from dronegates_jax.runtime.errors import fail
from dronegates_jax.runtime.relay import relay_output

HEARTBEAT_SECONDS = 10  # JAX's default is 100: a dead peer would keep the others waiting that long
SHUTDOWN_SECONDS = 30  # the exit barrier; run_main syncs every process first, so it is passed at once
CONNECT_SECONDS = 60  # --connect-timeout's default: time for the other processes to be started


@dataclasses.dataclass(frozen=True)
class Processes:
    """This process's place: ``index`` in [0, ``count``); process 0 writes the outputs."""

    index: int = 0
    count: int = 1

    @property
    def writer(self) -> bool:
        return self.index == 0

    @property
    def several(self) -> bool:
        return self.count > 1


_state = {"processes": Processes()}


def processes() -> Processes:
    """This process's place among the processes (one process until ``start`` made it several)."""
    return _state["processes"]


def add_flags(ap: argparse.ArgumentParser) -> None:
    """--coordinator, --num-processes, --process-id and --connect-timeout."""
    ap.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                    help="several processes: the address of process 0, which runs JAX's coordinator there "
                         "(with --num-processes and --process-id; under SLURM or Open MPI all three may be left out)")
    ap.add_argument("--num-processes", type=int, default=None, metavar="N", help="how many processes the run has")
    ap.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's id, 0 to N-1")
    ap.add_argument("--connect-timeout", type=float, default=CONNECT_SECONDS, metavar="S",
                    help=f"seconds to wait for the coordinator and the other processes (default {CONNECT_SECONDS})")


@dataclasses.dataclass(frozen=True)
class Launch:
    """What ``check_flags`` made of the flags: the three values, or ``auto``
    (JAX reads them from SLURM / Open MPI), and the connect timeout."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    connect_timeout: float
    auto: bool = False


def check_flags(args) -> Launch | None:
    """The launch the flags ask for, None for one process; fails (one line,
    exit 2) on flags that cannot work. No JAX here: it runs before JAX starts."""
    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes,
             "--process-id": args.process_id}
    timeout = args.connect_timeout
    if not timeout > 0:
        fail(f"--connect-timeout must be > 0 seconds, got {timeout:g}")
    if all(v is None for v in given.values()):
        return Launch(None, None, None, timeout, auto=True) if _cluster_job() else None
    missing = [flag for flag, value in given.items() if value is None]
    if missing:
        have = [flag for flag in given if flag not in missing]
        fail(f"{' and '.join(have)} given without {' and '.join(missing)}: several processes need all three "
             "(--coordinator HOST:PORT --num-processes N --process-id I), or none for one process")
    n, i = args.num_processes, args.process_id
    if n < 1:
        fail(f"--num-processes must be a positive integer, got {n}")
    if not 0 <= i < n:
        fail(f"--process-id {i} is outside 0..{n - 1} (--num-processes {n})")
    _address(args.coordinator)
    if n == 1:
        return None  # one process: nothing to coordinate
    return Launch(args.coordinator, n, i, timeout)


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        fail(f"--coordinator {text!r} is not HOST:PORT (e.g. 127.0.0.1:12345, a port in 1..65535)")
    return host.strip("[]"), int(port)


def _cluster_job() -> bool:
    """A SLURM step or an Open MPI job of more than one task (JAX detects its settings)."""
    env = os.environ
    slurm = "SLURM_JOB_ID" in env and "SLURM_STEP_NODELIST" in env and int(env.get("SLURM_NTASKS", "1") or 1) > 1
    ompi = "OMPI_MCA_orte_hnp_uri" in env and int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1
    return slurm or ompi


def start(launch: Launch | None) -> Processes:
    """Joins the run's processes (``check_flags``' launch; None: one process)
    and returns this process's place. Call it before any JAX computation."""
    if launch is None:
        return processes()
    if not launch.auto:
        host, port = _address(launch.coordinator)
        if launch.process_id == 0:
            _check_port_free(port, launch.coordinator)
        else:
            _wait_for_coordinator(host, port, launch)
    # here, not at the top: the command lines import this module before
    # prepare_jax_env sets XLA_FLAGS, which JAX reads when it is imported
    import jax

    relay_output(launch.process_id)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=launch.coordinator, num_processes=launch.num_processes,
            process_id=launch.process_id, initialization_timeout=max(1, int(round(launch.connect_timeout))),
            heartbeat_timeout_seconds=HEARTBEAT_SECONDS, shutdown_timeout_seconds=SHUTDOWN_SECONDS)
    except (RuntimeError, ValueError) as err:  # e.g. a cluster JAX cannot read
        fail(f"could not join the other processes: {first_line(err)}")
    _state["processes"] = Processes(index=jax.process_index(), count=jax.process_count())
    return _state["processes"]


def _check_port_free(port: int, address: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port))
        except OSError as err:
            fail(f"--coordinator {address}: process 0 runs the coordinator on port {port}, which is taken on "
                 f"this host ({err.strerror}); choose another port for every process")


def _wait_for_coordinator(host: str, port: int, launch: Launch) -> None:
    """Until process 0's coordinator takes connections, at most the connect timeout."""
    deadline = time.monotonic() + launch.connect_timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(2.0, launch.connect_timeout)):
                return
        except OSError as err:
            if time.monotonic() >= deadline:
                reason = err.strerror or type(err).__name__
                fail(f"--coordinator {launch.coordinator}: no coordinator answered within "
                     f"{launch.connect_timeout:g} s ({reason}); start process 0 with the same --coordinator, "
                     "or check the address")
            time.sleep(0.25)


def first_line(err: BaseException) -> str:
    """The error's own words: its first line, or a failed collective's cause
    (XLA wraps it in "Error dispatching computation: " once per pending program)."""
    text = str(err).strip()
    cause = re.search(r"(Gloo [\w-]+ failed): (?:\[[^\]]*\] )?([^\n]*)", text)
    if cause:
        return f"{cause.group(1)}: {cause.group(2)}"[:300]
    lines = text.splitlines()
    return (lines[0] if lines else type(err).__name__)[:300]
