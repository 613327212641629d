"""``masked_map``: an elementwise function evaluated only where a mask holds,
across the whole batch a ``vmap`` builds.

The env is written for one env and vmapped by its callers, so code inside it
cannot see the batch: ``jnp.where(mask, fn(x), old)`` evaluates ``fn`` on every
element of every env. For the gates' library calls (``sinf``, ``cosf``: XLA:CPU
calls them once per element) most of those values are thrown away: a
manoeuvre switch is due for ~2 % of gates a step, and only sinusoids and
circles need the sine of their phase. ``masked_map`` is a
``jax.custom_batching.custom_vmap``: under ``vmap`` (any depth) its rule
flattens every batch axis into one, gathers the masked elements into chunks,
evaluates ``fn`` on those chunks only (a while loop, as many chunks as the
batch needs) and scatters the values back. Each value is ``fn`` of the same
arguments, so the results are bitwise those of evaluating everywhere; the
elements outside the mask hold ``fn`` of some other element's arguments (the
caller must not read them). Unbatched, or on a small batch, it evaluates
``fn`` everywhere.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

MIN_CHUNK = 512
"""Elements per chunk at the least; a batch of at most this many is evaluated whole."""
CHUNKS = 16
"""A batch of M elements is split into chunks of max(MIN_CHUNK, ceil(M / CHUNKS))."""


def masked_map(fn: Callable, mask: jax.Array, *args: jax.Array):
    """``fn(*args)`` where ``mask`` holds.

    fn: a pure function of one element's arguments (no closed-over tracers),
    returning a pytree of arrays. mask: bool, shape S (often () inside the
    per-env code). args: arrays of shape S + (their item shape); an argument
    the same for every element (a setting) is broadcast to S + item by the
    caller (inside the per-env code S is (), so it passes as it is).
    Returns fn's outputs with S in front; entries outside the mask are
    unspecified."""
    return _kernel(fn)(mask, *args)


@functools.lru_cache(maxsize=None)
def _kernel(fn: Callable):
    """The custom_vmap'd map for ``fn``, built once per function."""

    @custom_vmap
    def kernel(mask, *args):
        size = mask.size
        if mask.ndim == 0 or size <= MIN_CHUNK:
            return _everywhere(fn, mask, args)
        flat = [x.reshape((size,) + x.shape[mask.ndim:]) for x in (mask, *args)]
        out = _chunked(fn, flat[0], flat[1:])
        return jax.tree.map(lambda o: o.reshape(mask.shape + o.shape[1:]), out)

    @kernel.def_vmap
    def rule(axis_size, in_batched, mask, *args):
        # Every input is (B,) + S + item where batched, S + item where not (S:
        # the element shape at this level): broadcast the unbatched ones, so that
        # the kernel sees one batch of B x |S| elements.
        xs = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip((mask, *args), in_batched)]
        out = kernel(*xs)
        return out, jax.tree.map(lambda _: True, out)

    return kernel


def _everywhere(fn, mask, args):
    """fn on every element (mask S, args S + item)."""
    f = fn
    for _ in range(mask.ndim):
        f = jax.vmap(f)
    return f(*args)


def _chunked(fn, mask, args):
    """fn on the masked elements of a flat batch (mask (M,), args (M, item)),
    in chunks of C: the masked indices in order (a cumulative count and a
    scatter), then one loop turn per chunk that holds any."""
    m = mask.shape[0]
    c = max(MIN_CHUNK, -(-m // CHUNKS))
    turns = -(-m // c)
    count = jnp.sum(mask, dtype=jnp.int32)
    slot = jnp.where(mask, jnp.cumsum(mask, dtype=jnp.int32) - 1, turns * c)
    # Unfilled slots keep index 0: their turn evaluates element 0 again and
    # writes its own value back, which is harmless.
    order = jnp.zeros(turns * c, jnp.int32).at[slot].set(jnp.arange(m, dtype=jnp.int32), mode="drop")
    item = jax.eval_shape(fn, *[jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in args])
    out0 = jax.tree.map(lambda s: jnp.ones((m,) + s.shape, s.dtype), item)
    vfn = jax.vmap(fn)

    def body(carry):
        i, out = carry
        idx = jax.lax.dynamic_slice(order, (i * c,), (c,))
        vals = vfn(*[a[idx] for a in args])
        return i + 1, jax.tree.map(lambda o, v: o.at[idx].set(v), out, vals)

    _, out = jax.lax.while_loop(lambda carry: carry[0] * c < count, body, (jnp.zeros((), jnp.int32), out0))
    return out
