"""How a command line of several processes ends: ``run_main(main)`` runs its
``main()`` and returns the exit status; ``fail_alone(message)`` fails this
process alone.

On success every process waits for the others (``collectives.sync``) before
leaving, so JAX's exit barrier then passes at once. A failure that not every
process shares ends this process at once, skipping JAX's shutdown barrier
(which would wait for the dead peer), so that the others' next collective
fails and they end too: a collective whose peer is gone (gloo: "Connection
closed by peer") as one line ``error: process I: ...`` and exit 2, a Ctrl-C
as ``interrupted: process I stopped`` and exit 130, any other error as its
traceback and exit 1, a nonzero status of ``main()`` with that status. With
one process ``run_main`` only returns ``main()``'s status and lets
exceptions through. A ``SystemExit`` (``fail``: every process fails there
alike, through ``collectives.agree``) always passes through.
"""

from __future__ import annotations

import os
import sys
import traceback
from typing import Callable

from dronegates_jax.runtime.collectives import sync
from dronegates_jax.runtime.errors import fail
from dronegates_jax.runtime.launch import first_line, processes


def fail_alone(message: str):
    """Fails this process (one line, exit 2) on a problem the others need not
    share: with several processes it leaves at once, without JAX's exit
    barrier, so the others' next collective fails and they end too."""
    if not processes().several:
        fail(message)
    print(f"error: {message}", file=sys.stderr, flush=True)
    _leave(2)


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
            _say(f"another process of the run stopped or cannot be reached ({first_line(err)})")
            _leave(2)
        traceback.print_exc()
        _leave(1)
    if processes().several:
        if code:
            _leave(code)
        try:
            sync("dronegates_jax: done")
        except Exception as err:
            _say(f"another process of the run stopped before the end ({first_line(err)})")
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
