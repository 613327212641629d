"""Several processes, one run, on JAX's own multi-controller runtime
(``jax.distributed``, the runtime of Brax's ``ppo.train`` on a pod), started
from the command lines' flags, and the few collectives the command lines
need beside the training loop's ``pmap``.

    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0
    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1

``start(args)`` checks the flags (one line, exit 2: only some of the three
given, a process id outside [0, N), a coordinator that does not answer within
``--connect-timeout``), sets the CPU collectives to gloo and calls
``jax.distributed.initialize`` (before any JAX computation) with that connect
timeout and a heartbeat timeout of HEARTBEAT_SECONDS, so a process that dies
ends the others within seconds instead of leaving them waiting. Under SLURM or
Open MPI with more than one task the flags may be left out: JAX then reads the
job's own variables.

How a process of several ends: a collective whose peer is gone raises
(gloo: "Connection closed by peer"); ``run_main`` turns that into one line,
``error: ...``, and exit 2, skipping JAX's shutdown barrier (which would wait
for the dead peer). When the coordinator (process 0) or a heartbeat is lost,
JAX's C++ runtime aborts the process itself, writing a fatal log with a stack
trace to the C-level stderr; ``start`` routes the C-level stdout and stderr
(not Python's sys.stdout and sys.stderr, which stay the terminal) through a
small relay process that writes such an abort as one ``error:`` line and
drops the runtime's chatter (gloo's "connected to 1 peer ranks", C++
INFO/WARNING/ERROR lines; kept with DRONEGATES_JAX_XLA_LOGS=1). A process
aborted so exits with status 134.

Failures every process meets at the same point (a bad setting, process 0's
unusable output folder) go through ``agree``: each process says what it found,
all of them fail with the same line and leave together, cleanly; one a
process meets alone, ``fail_alone``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import socket
import subprocess
import sys
import time
import traceback
from typing import Any, Callable

import numpy as np

from dronegates_jax.runtime.errors import fail

HEARTBEAT_SECONDS = 10  # JAX's default is 100: a dead peer would keep the others waiting that long
SHUTDOWN_SECONDS = 30  # the exit barrier; run_main syncs every process first, so it is passed at once
CONNECT_SECONDS = 60  # --connect-timeout's default: time for the other processes to be started
MESSAGE_BYTES = 1024  # an agree() message, truncated to this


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
    import jax

    _relay_output(launch)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=launch.coordinator, num_processes=launch.num_processes,
            process_id=launch.process_id, initialization_timeout=max(1, int(round(launch.connect_timeout))),
            heartbeat_timeout_seconds=HEARTBEAT_SECONDS, shutdown_timeout_seconds=SHUTDOWN_SECONDS)
    except (RuntimeError, ValueError) as err:  # e.g. a cluster JAX cannot read
        fail(f"could not join the other processes: {_first_line(err)}")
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


# The relay: the C-level stdout and stderr of a process of several, read by a
# separate small process (it must outlive an abort of this one) and written to
# the real ones: an abort of JAX's runtime as one line, its chatter dropped.
_RELAY = r"""
import os, re, signal, sys, threading
signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is for the process it relays
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # it ends when that process does
who, keep_logs, out_pipe, err_pipe = sys.argv[1], sys.argv[2] == "1", int(sys.argv[3]), int(sys.argv[4])
chatter = re.compile(r"\[Gloo\] |[IWE]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\] |WARNING: All log messages before absl")
fatal = re.compile(r"F\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\] (.*)")


def relay(pipe, target, fatal_too):
    ended = False
    with os.fdopen(pipe, "rb") as stream:
        lines = (raw.decode("utf-8", "replace") for raw in stream)
        for line in lines:
            if ended:
                continue  # the rest of the fatal log: its status' other lines and the stack trace
            m = fatal.match(line) if fatal_too else None
            if fatal_too and line.startswith("error: "):  # run_main's own: the one line, whatever follows
                ended = True
            elif m:
                text, rest = m.group(1), ""
                for more in lines:  # the status' other lines, up to the stack trace
                    if more.startswith("*** Check failure"):
                        break
                    rest += more
                status = text.split("absl::Status: ", 1)[-1].strip().split(". ", 1)[0].rstrip(".")[:240]
                if "Terminating process because the JAX distributed service" in text:
                    why = ("not every process joined in time" if "RegisterTask" in text + rest
                           else "another process of the run stopped, or the coordinator (process 0) is gone")
                    line = f"error: {who}: JAX's distributed runtime ended this process: {why} ({status})\n"
                else:
                    line = f"error: {who}: JAX's runtime ended this process ({text.strip()[:300]})\n"
                ended = True
            elif not keep_logs and chatter.match(line):
                continue
            target.write(line)
            target.flush()


t = threading.Thread(target=relay, args=(out_pipe, sys.stdout, False))
t.start()
relay(err_pipe, sys.stderr, True)
t.join()
"""


def _relay_output(launch: Launch) -> None:
    """Routes the C-level stdout and stderr (fd 1 and 2: XLA, gloo, the
    distributed runtime) through the relay; Python's sys.stdout and sys.stderr
    keep writing to the terminal directly (a terminal stays one)."""
    rank = os.environ.get("SLURM_PROCID", os.environ.get("OMPI_COMM_WORLD_RANK", "?"))
    who = f"process {launch.process_id if launch.process_id is not None else rank}"
    keep = "1" if os.environ.get("DRONEGATES_JAX_XLA_LOGS") else "0"
    sys.stdout.flush()
    sys.stderr.flush()
    ends = {fd: (os.dup(fd), *os.pipe()) for fd in (1, 2)}  # fd -> (the real one, read end, write end)
    subprocess.Popen([sys.executable, "-c", _RELAY, who, keep, str(ends[1][1]), str(ends[2][1])],
                     stdout=ends[1][0], stderr=ends[2][0], pass_fds=(ends[1][1], ends[2][1]), close_fds=True)
    for fd, (real, read_end, write_end) in ends.items():
        os.close(read_end)
        os.dup2(write_end, fd)
        os.close(write_end)
    sys.stdout = os.fdopen(ends[1][0], "w", buffering=1)
    sys.stderr = os.fdopen(ends[2][0], "w", buffering=1)


def _first_line(err: BaseException) -> str:
    """The error's own words: its first line, or a failed collective's cause
    (XLA wraps it in "Error dispatching computation: " once per pending program)."""
    text = str(err).strip()
    cause = re.search(r"(Gloo [\w-]+ failed): (?:\[[^\]]*\] )?([^\n]*)", text)
    if cause:
        return f"{cause.group(1)}: {cause.group(2)}"[:300]
    lines = text.splitlines()
    return (lines[0] if lines else type(err).__name__)[:300]


# --- the few collectives beside the training loop's pmap -----------------------------------


def allgather_bytes(data: bytes) -> list[bytes]:
    """Every process's ``data``, in process order (a collective: every process calls it)."""
    if not processes().several:
        return [data]
    from jax.experimental import multihost_utils

    sizes = multihost_utils.process_allgather(np.asarray([len(data)], np.int32))
    size = int(np.max(sizes))
    buf = np.zeros(max(size, 1), np.uint8)
    buf[:len(data)] = np.frombuffer(data, np.uint8)
    parts = multihost_utils.process_allgather(buf)
    return [parts[k, :int(sizes[k, 0])].tobytes() for k in range(parts.shape[0])]


def broadcast_bytes(data: bytes | None) -> bytes:
    """Process 0's ``data`` on every process (the others pass None; a collective)."""
    if not processes().several:
        return data or b""
    from jax.experimental import multihost_utils

    size = int(multihost_utils.broadcast_one_to_all(np.asarray([len(data or b"")], np.int32))[0])
    buf = np.zeros(max(size, 1), np.uint8)
    if processes().writer:
        buf[:size] = np.frombuffer(data, np.uint8)
    return multihost_utils.broadcast_one_to_all(buf)[:size].tobytes()


def broadcast_json(value: Any) -> Any:
    """Process 0's JSON-able ``value`` on every process (a collective)."""
    return json.loads(broadcast_bytes(json.dumps(value).encode() if processes().writer else None))


def decided(compute: Callable[[], tuple[Any, str | None]]) -> Any:
    """Something process 0 alone decides (a collective): ``compute()`` runs on
    process 0 and returns (a JSON-able value, what is wrong or None); every
    process agrees on the problem (one line, exit 2 everywhere, ``agree``),
    then gets process 0's value."""
    value, problem = compute() if processes().writer else (None, None)
    agree(problem)
    return broadcast_json(value)


def gather_trees(tree) -> list:
    """Every process's ``tree`` of host arrays (the same structure, shapes and
    dtypes on every process), in process order, as numpy (a collective: one
    gather of the leaves' bytes, so one program serves every call of a shape)."""
    import jax

    leaves, treedef = jax.tree.flatten(jax.tree.map(np.asarray, tree))
    if not processes().several:
        return [jax.tree.unflatten(treedef, leaves)]
    from jax.experimental import multihost_utils

    flat = np.concatenate([np.ascontiguousarray(x).reshape(-1).view(np.uint8) for x in leaves] or
                          [np.zeros(0, np.uint8)])
    parts = multihost_utils.process_allgather(flat)
    out = []
    for part in parts:
        pos, rebuilt = 0, []
        for x in leaves:
            rebuilt.append(part[pos:pos + x.nbytes].view(x.dtype).reshape(x.shape))
            pos += x.nbytes
        out.append(jax.tree.unflatten(treedef, rebuilt))
    return out


def agree(problem: str | None) -> None:
    """Every process calls it at the same point with what it found (None:
    nothing wrong). If any process found a problem, every process fails with
    one line (exit 2; its own problem, else the first process's, named) and
    all leave together. One process: fails on its own problem."""
    if not processes().several:
        if problem:
            fail(problem)
        return
    found = [m.decode("utf-8", "replace") for m in
             allgather_bytes((problem or "").encode()[:MESSAGE_BYTES])]
    first = next(((k, m) for k, m in enumerate(found) if m), None)
    if first is not None:
        fail(problem if problem else f"process {first[0]}: {first[1]}")


def fail_alone(message: str):
    """Fails this process (one line, exit 2) on a problem the others need not
    share: with several processes it leaves at once, without JAX's exit
    barrier, so the others' next collective fails and they end too."""
    if not processes().several:
        fail(message)
    print(f"error: {message}", file=sys.stderr, flush=True)
    _leave(2)


def agree_on_settings(settings: dict[str, Any]) -> None:
    """Fails on every process (one line) unless every process was started
    with the same ``settings`` (JSON-able: the flags that must match)."""
    if not processes().several:
        return
    mine = json.dumps(settings, sort_keys=True, default=str)
    theirs = [b.decode() for b in allgather_bytes(mine.encode())]
    odd = next((k for k, s in enumerate(theirs) if s != theirs[0]), None)
    problem = None
    if odd is not None:
        a, b = json.loads(theirs[0]), json.loads(theirs[odd])
        diff = [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        problem = (f"the processes were started with different flags (process 0 vs process {odd}: "
                   f"{'; '.join(diff)[:400]}); give every process the same flags but --process-id")
    agree(problem)


def sync(name: str) -> None:
    """Waits until every process gets here (a collective)."""
    if processes().several:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def run_main(main: Callable[[], int]) -> int:
    """Runs a command line's ``main()`` and returns its exit status. With
    several processes: on success every process waits for the others before
    leaving (JAX's exit barrier then passes at once); a failure that not every
    process shares (an error, a peer gone, a Ctrl-C) ends this process at once
    with one line, so the others' collectives fail and they end too."""
    try:
        code = main()
    except SystemExit:  # fail(): every process fails there alike (agree), and they leave together
        raise
    except KeyboardInterrupt:
        if not processes().several:
            raise
        print(f"\ninterrupted: process {processes().index} stopped", file=sys.stderr, flush=True)
        _leave(130)
    except Exception as err:
        if not processes().several:
            raise
        if _is_runtime_error(err):
            _say(f"another process of the run stopped or cannot be reached ({_first_line(err)})")
            _leave(2)
        traceback.print_exc()
        _leave(1)
    if processes().several:
        if code:
            _leave(code)
        try:
            sync("dronegates_jax: done")
        except Exception as err:
            _say(f"another process of the run stopped before the end ({_first_line(err)})")
            _leave(2)
    return code


_PEER_GONE = ("Gloo", "gloo", "Connection closed", "Connection reset", "UNAVAILABLE", "heartbeat", "Socket closed")


def _say(message: str) -> None:
    """``error: process I: message`` through the relay (the C-level stderr):
    when JAX's runtime aborts this process at the same moment, the relay
    writes whichever of the two lines comes first, not both."""
    sys.stderr.flush()
    os.write(2, f"error: process {processes().index}: {message}\n".encode())


def _is_runtime_error(err: BaseException) -> bool:
    """A collective or the runtime failing because a peer is gone (not a bug here)."""
    return any(s in str(err) for s in _PEER_GONE)


def _leave(code: int):
    """Ends this process now, without JAX's exit barrier (the others may never reach it)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
