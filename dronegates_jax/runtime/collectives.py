"""The few collectives the command lines need beside the training loop's
``pmap``, on JAX's distributed runtime (``launch.start`` joined the
processes). Every process calls each of them at the same point; with one
process they do no communication.

Bytes, JSON values and trees of host arrays go between processes
(``allgather_bytes``, ``broadcast_bytes``, ``broadcast_json``,
``gather_trees``: every process's, in process order, or process 0's).
Failures every process meets at the same point (a bad setting, process 0's
unusable output folder) go through ``agree``: each process says what it
found, all of them fail with the same line (exit 2) and leave together,
cleanly; ``decided`` is a value process 0 alone computes, agreed on that way;
``agree_on_settings`` fails unless every process got the same flags.
A collective whose peer is gone raises (gloo: "Connection closed by peer");
``exits.run_main`` turns that into one line.
"""

from __future__ import annotations

import json
from typing import Any, Callable

import numpy as np

from dronegates_jax.runtime.errors import fail
from dronegates_jax.runtime.launch import processes

MESSAGE_BYTES = 1024  # an agree() message, truncated to this


def allgather_bytes(data: bytes) -> list[bytes]:
    """Every process's ``data``, in process order (a collective: every process calls it)."""
    if not processes().several:
        return [data]
    # JAX loads only here: the command lines import this module before prepare_jax_env sets XLA_FLAGS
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
    # JAX loads only here (see allgather_bytes)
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
    # JAX loads only here (see allgather_bytes)
    import jax

    leaves, treedef = jax.tree.flatten(jax.tree.map(np.asarray, tree))
    if not processes().several:
        return [jax.tree.unflatten(treedef, leaves)]
    # JAX loads only here (see allgather_bytes)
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
        # JAX loads only here (see allgather_bytes)
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)

