"""The speed sweep (the paper's Figure 9): a policy evaluated at every drone x
gate speed multiplier.

``sweep_speed(policy, params, key, drone_mults, gate_mults, options)``
returns one row per cell, row-major in gate multiplier (cell i is
``(gate_mults[i // D], drone_mults[i % D])`` with D drone multipliers), each
with drone_speed_mult, gate_speed_mult and the metrics of
``summarize_batches`` over ``options.num_episodes`` fresh episodes.

The grid is EnvParams with a leading axis of cells (``speed_grid``), vmapped
over, a chunk of cells per compiled call, every call the same shape, so the
whole grid compiles once (``make_sweep_fn``; for a run's policy, a pytree of
its parameters, once for every run of that network). The cells are taken
column by column (one drone multiplier, the gate multipliers in order): a
call runs until its longest episode ends, and how long an episode lasts is
mostly the drone's speed, so a chunk of like cells does not wait on the
slowest drone's episodes. Each cell has its own key and a finished episode is
frozen, so a cell's results depend neither on the chunk it is in, nor on the
devices its chunk is sharded over (jax.sharding), nor on the process that
computes it (``SweepOptions``: chunk, devices, across_processes).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dronegates_jax.evaluation.episodes import Policy, rollout, summarize_batches
from dronegates_jax.params import EnvParams
from dronegates_jax.runtime.distributed import gather_trees, processes

SWEEP_EPISODES_PER_CALL = 3072
"""Episodes per compiled call of the sweep by default (3 cells of 1,024): fewer
cells a call wait less on each other's long episodes, more use the batch
better."""


def speed_grid(params: EnvParams, drone_mults, gate_mults) -> EnvParams:
    """EnvParams with a leading axis over every (gate, drone) pair, row-major in
    gate multiplier: cell i is (gate_mults[i // len(drone_mults)], drone_mults[i % len(drone_mults)])."""
    d, g = np.meshgrid(np.asarray(drone_mults, np.float32), np.asarray(gate_mults, np.float32))
    d, g = d.ravel(), g.ravel()
    return jax.vmap(lambda dm, gm: params.replace(drone_speed_mult=dm, gate_speed_mult=gm))(
        jnp.asarray(d), jnp.asarray(g))


def make_sweep_fn(policy: Policy, num_episodes: int, horizon: int):
    """jitted (grid params with leading axis C, keys (C, 2)) -> per-episode results
    (C, num_episodes): one compile for any chunk of C cells; for a run's policy
    (a pytree of its parameters, as in ``evaluate``) one for every run of that
    network too."""
    if isinstance(policy, jax.tree_util.Partial):
        return lambda grid, keys: _sweep_of_policy_arg(policy, grid, keys, num_episodes, horizon)
    return jax.jit(lambda grid, keys: sweep_cells(policy, grid, keys, num_episodes, horizon))


def sweep_cells(policy: Policy, grid: EnvParams, keys: jax.Array, num_episodes: int, horizon: int):
    """Per-episode results (C, num_episodes) of ``rollout`` in each of C cells
    (grid: EnvParams with a leading axis C, keys (C, 2)); not jitted."""
    return jax.vmap(lambda p, k: rollout(policy, p, k, num_episodes, horizon, pred_error=False))(grid, keys)


_sweep_of_policy_arg = jax.jit(sweep_cells, static_argnums=(3, 4))


def _cell_sharding(devices):
    """Puts arrays with a leading cell axis across ``devices`` (no-op for one)."""
    if len(devices) == 1:
        return lambda tree: tree
    sharding = NamedSharding(Mesh(np.asarray(devices), ("cells",)), PartitionSpec("cells"))
    return lambda tree: jax.device_put(tree, sharding)


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """How ``sweep_speed`` evaluates a cell and lays the cells out.

    ``num_episodes`` fresh episodes per cell, the std of each metric over
    ``batches`` equal slices of them. ``chunk``: cells per compiled call
    (None: ``SWEEP_EPISODES_PER_CALL`` episodes' worth, at most half of each
    process's share of the cells), rounded up to a multiple of the devices.
    ``devices``: the local devices each chunk's cells are sharded across
    (None: all; the vmapped program is partitioned along cells).
    ``across_processes`` (jax.distributed; every process calls the sweep): the
    chunks are dealt out over the processes, chunk c to process c mod P, and
    their per-episode results gathered, so that every process returns every
    row, the same as one process gives."""

    num_episodes: int = 1024
    batches: int = 8
    chunk: int | None = None
    devices: Sequence | None = None
    across_processes: bool = False


def sweep_speed(policy: Policy, params: EnvParams, key: jax.Array, drone_mults, gate_mults,
                options: SweepOptions = SweepOptions(), *,
                progress: Callable[[int, int, float], None] | None = None,
                program: Callable | None = None) -> list[dict[str, float]]:
    """Figure 9: evaluation of ``policy`` at every drone x gate speed
    multiplier (the module's docstring; ``options`` as in ``SweepOptions``).

    ``progress(done, total, success)`` is called after each chunk: cells done
    of the grid's, and the mean success rate over the cells this process has
    computed so far. ``program(grid, keys)``, when given, computes a chunk
    instead of ``make_sweep_fn(policy, ...)``: the same results from a program
    compiled elsewhere (``programs.make_sweep_program``, which a later process
    loads instead of tracing). Returns one row per cell, row-major as
    ``speed_grid``, with drone_speed_mult, gate_speed_mult and the metrics of
    ``summarize_batches``."""
    params.validate()
    grid = speed_grid(params, drone_mults, gate_mults)
    cells = len(drone_mults) * len(gate_mults)
    devices = jax.local_devices() if options.devices is None else options.devices
    share = processes() if options.across_processes else None
    count, index = (share.count, share.index) if share else (1, 0)
    chunk = _chunk_size(options, cells, count, len(devices))
    fn = program or make_sweep_fn(policy, options.num_episodes, int(params.max_steps))
    keys = jax.random.split(key, cells)
    place = _cell_sharding(devices)
    padded = -(-cells // chunk) * chunk
    # column-major: cells of one drone multiplier together (row-major index i = gate * D + drone)
    order = np.argsort(np.arange(cells) % len(drone_mults), kind="stable")
    idx = order[np.minimum(np.arange(padded), cells - 1)]  # pad the last chunk by repeating a cell
    starts = list(range(0, padded, chunk))
    # every process runs as many chunks (a collective gathers them), the last ones repeated
    mine = range(index, -(-len(starts) // count) * count, count)
    results, successes = [], []
    for done, c in enumerate(mine, start=1):
        start = starts[min(c, len(starts) - 1)]
        sel = idx[start:][:chunk]
        res = fn(place(jax.tree.map(lambda a: a[sel], grid)), place(keys[sel]))
        results.append({k: np.asarray(v) for k, v in res.items()})
        if progress is not None:
            real = min(chunk, cells - start) if c < len(starts) else 0  # a repeated chunk adds no cells
            successes.extend(np.mean(results[-1]["success"][:real], axis=-1).tolist())
            progress(min(done * chunk * count, cells), cells, float(np.mean(successes)) if successes else 0.0)
    if count > 1:
        every = gather_trees(results)
        results = [every[c % count][c // count] for c in range(len(starts))]
    return _rows(grid, idx, starts, chunk, cells, results, options.batches)


def _chunk_size(options: SweepOptions, cells: int, count: int, devices: int) -> int:
    """Cells per call: ``options.chunk``, or by default two calls or more for
    each of ``count`` processes (so that the dealing spreads the work), at most
    ``SWEEP_EPISODES_PER_CALL`` episodes; whole cells per device."""
    chunk = options.chunk or min(-(-cells // (2 * count)),
                                 max(1, round(SWEEP_EPISODES_PER_CALL / options.num_episodes)))
    return -(-chunk // devices) * devices


def _rows(grid: EnvParams, idx: np.ndarray, starts: list[int], chunk: int, cells: int, results: list[dict],
          batches: int) -> list[dict[str, float]]:
    """One row per cell of the grid's ``cells`` from the chunks' per-episode
    ``results`` (chunk k holds the cells ``idx[starts[k]:][:chunk]``, the
    padding past the last cell dropped), row-major as ``speed_grid``."""
    rows = {}
    for start, res in zip(starts, results):
        for j, cell in enumerate(idx[start:start + chunk]):
            if start + j >= cells:
                break
            row = {"drone_speed_mult": float(np.asarray(grid.drone_speed_mult)[cell]),
                   "gate_speed_mult": float(np.asarray(grid.gate_speed_mult)[cell])}
            row.update(summarize_batches({k: v[j] for k, v in res.items()}, batches))
            rows[int(cell)] = row
    return [rows[c] for c in range(cells)]  # row-major, as speed_grid
