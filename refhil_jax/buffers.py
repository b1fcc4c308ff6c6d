"""Fixed-capacity ring buffers in device memory (SPEC 1), as pure jittable functions.

    buf = init(Transition.zeros(obs_dim, act_dim), capacity)
    buf = add(buf, transition)                      # one row
    buf = add_batch(buf, transitions, mask)         # rows with mask == 1, in order
    batch = sample(buf, key, n)                     # Batch(data, mask); mask == 0 if empty

`BufferState` holds only arrays (data with a leading capacity dim, the write index and the
number of valid rows), so a buffer crosses `jit`, `vmap` and `lax.scan` and is saved as part
of a run's pytree. The capacity is static: it is the leading dim of the data.
Sampling an empty buffer returns index-0 rows (initialised to zeros, never garbage) with an
all-zero mask, so every masked loss on it is exactly zero.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from refhil_jax.types import Batch, Transition


class BufferState(NamedTuple):
    data: Transition   # every leaf has a leading `capacity` dim
    index: jax.Array   # int32: next row to write
    size: jax.Array    # int32: number of valid rows, <= capacity


def capacity(state: BufferState) -> int:
    """The static capacity (leading dim of the data)."""
    return jax.tree.leaves(state.data)[0].shape[0]


def init(example: Transition, capacity: int) -> BufferState:
    """An empty buffer of `capacity` rows shaped like the unbatched `example` (zeros)."""
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity={capacity!r} must be an integer >= 1")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return BufferState(data=data, index=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(state: BufferState, item: Transition) -> BufferState:
    """Append one row, overwriting the oldest when full."""
    cap = capacity(state)
    data = jax.tree.map(lambda buf, x: buf.at[state.index].set(jnp.asarray(x, buf.dtype)),
                        state.data, item)
    return BufferState(data=data, index=(state.index + 1) % cap,
                       size=jnp.minimum(state.size + 1, cap))


def add_batch(state: BufferState, items: Transition, mask: jax.Array) -> BufferState:
    """Append the rows of `items` (leading dim n) whose `mask` is true, in their order.

    Equivalent to calling `add` on each valid row in turn: if more than `capacity` rows are
    valid, only the last `capacity` of them survive. Static shapes: invalid rows are scattered
    out of bounds and dropped.
    """
    cap = capacity(state)
    mask = jnp.asarray(mask, bool)
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1          # position among the valid rows
    total = jnp.sum(mask.astype(jnp.int32))
    keep = mask & (rank >= total - cap)                     # unique target rows
    pos = jnp.where(keep, (state.index + rank) % cap, cap)  # cap = out of bounds -> dropped
    data = jax.tree.map(
        lambda buf, x: buf.at[pos].set(jnp.asarray(x, buf.dtype), mode="drop"), state.data, items)
    return BufferState(data=data, index=(state.index + total) % cap,
                       size=jnp.minimum(state.size + total, cap))


def _gather(state: BufferState, idx: jax.Array) -> Transition:
    return jax.tree.map(lambda buf: buf[idx], state.data)


def _uniform_index(key, size, n):
    """`n` indices uniform on [0, size); zeros when size == 0."""
    return jax.random.randint(key, (n,), 0, jnp.maximum(size, 1))


def sample(state: BufferState, key: jax.Array, n: int) -> Batch:
    """`n` rows uniformly with replacement; an empty buffer gives mask == 0 everywhere."""
    idx = _uniform_index(key, state.size, n)
    mask = jnp.broadcast_to((state.size > 0).astype(jnp.float32), (n,))
    return Batch(data=_gather(state, idx), mask=mask)


def _select(use_a, a: Transition, b: Transition) -> Transition:
    def pick(x, y):
        cond = use_a.reshape(use_a.shape + (1,) * (x.ndim - 1))
        return jnp.where(cond, x, y)
    return jax.tree.map(pick, a, b)


def sample_mixed(a: BufferState, b: BufferState, key: jax.Array, n: int) -> Batch:
    """RLPD symmetric sampling (SPEC 6): the first `n // 2` rows from `a`, the rest from `b`.

    If one buffer is empty all `n` rows come from the other; both empty -> mask == 0.
    """
    k_a, k_b = jax.random.split(key)
    rows_a = _gather(a, _uniform_index(k_a, a.size, n))
    rows_b = _gather(b, _uniform_index(k_b, b.size, n))
    first = jnp.arange(n) < n // 2
    use_a = jnp.where(b.size == 0, True, jnp.where(a.size == 0, False, first))
    mask = jnp.broadcast_to(((a.size > 0) | (b.size > 0)).astype(jnp.float32), (n,))
    return Batch(data=_select(use_a, rows_a, rows_b), mask=mask)


def split_mixed(batch: Batch, parts: int) -> Batch:
    """`sample_mixed`'s batch of `n` rows as `parts` minibatches of `n // parts` rows (leaves get
    a leading `parts` dim), each keeping the 50/50 split: minibatch `i` is rows
    `[i h, (i+1) h)` of the first half (from `a`) then the same rows of the second half (from `b`),
    `h = n // (2 parts)`. RLPD and SERL slice their sampled batch this way for their `utd` critic
    steps (RLPD interleaves the two sources so that every slice is half and half).

    `n` must be divisible by `2 * parts` (a ValueError at trace time otherwise). `parts == 1`
    returns the batch with a leading dim of 1 and rows in their order.
    """
    n = batch.mask.shape[0]
    if parts < 1 or (parts > 1 and n % (2 * parts)):
        raise ValueError(f"split_mixed: a batch of {n} rows cannot be split into {parts} "
                         f"half-and-half minibatches (needs n divisible by 2 * parts = {2 * parts})")
    if parts == 1:
        return jax.tree.map(lambda x: x[None], batch)

    def split(x):
        halves = x.reshape((2, parts, n // (2 * parts)) + x.shape[1:])
        return jnp.swapaxes(halves, 0, 1).reshape((parts, n // parts) + x.shape[1:])

    return jax.tree.map(split, batch)


def sample_union(a: BufferState, b: BufferState, key: jax.Array, n: int) -> Batch:
    """Uniform over the union of both buffers' rows (each buffer in proportion to its size).

    Used for `D_IQL = D_succ u D_fail` (SPEC 3). Both empty -> mask == 0.
    """
    total = a.size + b.size
    j = _uniform_index(key, total, n)
    use_a = j < a.size
    idx_a = jnp.clip(j, 0, jnp.maximum(a.size - 1, 0))
    idx_b = jnp.clip(j - a.size, 0, jnp.maximum(b.size - 1, 0))
    mask = jnp.broadcast_to((total > 0).astype(jnp.float32), (n,))
    return Batch(data=_select(use_a, _gather(a, idx_a), _gather(b, idx_b)), mask=mask)


__all__ = ["BufferState", "capacity", "init", "add", "add_batch", "sample", "sample_mixed", "split_mixed",
           "sample_union"]
