"""The relay of a process of several: its C-level stdout and stderr (file
descriptors 1 and 2, where XLA, gloo and JAX's distributed runtime write)
pass through a small separate process that writes them to the real ones.

Why: when the coordinator (process 0) or a heartbeat is lost, JAX's C++
runtime aborts the process itself (exit status 134), writing a fatal log with
a stack trace to the C-level stderr. The relay writes such an abort as one
line, ``error: process I: JAX's distributed runtime ended this process: ...``,
and drops the rest of that log and the runtime's chatter (gloo's "connected
to 1 peer ranks", C++ INFO/WARNING/ERROR lines; kept with
DRONEGATES_JAX_XLA_LOGS=1). A line ``error: ...`` that ``run_main`` writes
first is the one line: what follows it is dropped. Python's sys.stdout and
sys.stderr keep writing to the terminal directly.

``relay_output(process_id)`` starts the relay (once, before
``jax.distributed.initialize``); ``process_id`` names the process in its
lines (None: the rank SLURM or Open MPI gives, else "?").
"""

from __future__ import annotations

import os
import subprocess
import sys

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


def relay_output(process_id: int | None) -> None:
    """Routes the C-level stdout and stderr (fd 1 and 2: XLA, gloo, the
    distributed runtime) through the relay; Python's sys.stdout and sys.stderr
    keep writing to the terminal directly (a terminal stays one)."""
    rank = os.environ.get("SLURM_PROCID", os.environ.get("OMPI_COMM_WORLD_RANK", "?"))
    who = f"process {process_id if process_id is not None else rank}"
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
