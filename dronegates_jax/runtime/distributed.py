"""Several processes, one run, on JAX's own multi-controller runtime
(``jax.distributed``, the runtime of Brax's ``ppo.train`` on a pod), started
from the command lines' flags, and the few collectives the command lines
need beside the training loop's ``pmap``: the one name the command lines and
the trainer import them by.

    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 0
    python train.py --coordinator 127.0.0.1:12345 --num-processes 2 --process-id 1

Where each part lives:

- ``launch``: the flags (``add_flags``, ``check_flags`` -> ``Launch``),
  ``start`` (joins the processes; one line and exit 2 on flags that cannot
  work or a coordinator that does not answer within --connect-timeout) and
  ``processes()``, this process's ``Processes``.
- ``relay``: the C-level output of a process of several, an abort of JAX's
  runtime written as one ``error:`` line (the process exits 134).
- ``collectives``: ``allgather_bytes``, ``broadcast_bytes``,
  ``broadcast_json``, ``gather_trees``, ``agree``, ``decided``,
  ``agree_on_settings``, ``sync``.
- ``exits``: ``run_main`` (a peer gone: one line, exit 2, without JAX's
  shutdown barrier) and ``fail_alone``.

None of them imports JAX at import time: the command lines import this
module before ``prepare_jax_env`` sets XLA_FLAGS.
"""

from __future__ import annotations

from dronegates_jax.runtime.collectives import (  # noqa: F401  (re-exported)
    MESSAGE_BYTES, agree, agree_on_settings, allgather_bytes, broadcast_bytes, broadcast_json, decided, gather_trees,
    sync)
from dronegates_jax.runtime.exits import fail_alone, run_main  # noqa: F401  (re-exported)
from dronegates_jax.runtime.launch import (  # noqa: F401  (re-exported)
    CONNECT_SECONDS, HEARTBEAT_SECONDS, SHUTDOWN_SECONDS, Launch, Processes, add_flags, check_flags, processes,
    start)
