"""Static-length lists under jit: pad-row gathers, exact compaction of a mask, row scatters.

A jitted step cannot make arrays of data-dependent length, so every list is a fixed
capacity plus a count: entries past the capacity are dropped *and counted*, and the caller
sets a sticky overflow bit (see :mod:`jaxbreak.core.errors`) so the runner can grow the
capacity and re-run.  The sentinel of a padded list is its length (an out-of-range index):
gather from arrays with one dummy row appended (:func:`pad_row`), scatter with
``mode="drop"``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["pad_row", "take_or_zero", "compact_mask", "scatter_rows", "inclusive_prefix_sum", "row_prefix_sum", "map_filled"]


def pad_row(x):
    """``x`` with one dummy row appended, so that the sentinel index (the length) is a
    valid gather for lists padded with it."""
    return jnp.concatenate([x, x[:1]], 0)


def take_or_zero(x, index):
    """``x[index]`` for a padded list ``index`` whose sentinel is ``len(x)``: zero there.
    For long per-pair arrays (the (L, 3) springs): :func:`pad_row` would copy all of ``x``
    every step to gather a few per cent of it."""
    n = x.shape[0]
    got = x[jnp.minimum(index, n - 1)]
    return jnp.where((index < n).reshape(index.shape + (1,) * (x.ndim - 1)), got, jnp.zeros((), x.dtype))


_PREFIX_BLOCK = 128
_FLAT_ROW = 16


def inclusive_prefix_sum(counts, max_total: int):
    """Inclusive prefix sum of non-negative int32 ``counts`` (n,) whose total is at most
    ``max_total``, by blocked triangular matrix products: XLA CPU lowers ``cumsum`` to a
    slow windowed reduction, while the products run as small GEMMs.  Exact: sums of
    integers below 2**24 are exact in float32 (else plain ``cumsum``)."""
    if max_total >= 2**24:
        return jnp.cumsum(counts, dtype=jnp.int32)
    n, b = counts.shape[0], _PREFIX_BLOCK
    nb = -(-n // b)
    x = jnp.pad(counts, (0, nb * b - n)).astype(jnp.float32).reshape(nb, b)
    hi = jax.lax.Precision.HIGHEST
    within = jnp.dot(x, jnp.triu(jnp.ones((b, b), jnp.float32)), precision=hi)    # prefix inside each block
    before = jnp.dot(jnp.tril(jnp.ones((nb, nb), jnp.float32), -1), within[:, -1], precision=hi)
    return (within + before[:, None]).reshape(-1)[:n].astype(jnp.int32)


def row_prefix_sum(counts):
    """Inclusive prefix sums along the rows of non-negative int32 ``counts`` (R, P), by
    blocked triangular products as :func:`inclusive_prefix_sum` (XLA CPU's ``cumsum`` along
    a long row is a windowed reduction, ~3x slower).  Exact while a row sums below 2**24."""
    R, P = counts.shape
    if P >= 2**24:
        return jnp.cumsum(counts, axis=1, dtype=jnp.int32)
    # a row costs ~b + P/b products per entry: small blocks while the block table stays
    # small (a neighbour-list row of a few thousand candidates: 16, ~15 % faster than 128)
    b = 16
    while b < _PREFIX_BLOCK and -(-P // b) > 256:
        b *= 2
    b = min(b, P)
    nb = -(-P // b)
    x = jnp.pad(counts, ((0, 0), (0, nb * b - P))).astype(jnp.float32).reshape(R, nb, b)
    hi = jax.lax.Precision.HIGHEST
    within = jnp.einsum("rnb,bc->rnc", x, jnp.triu(jnp.ones((b, b), jnp.float32)), precision=hi)
    before = jnp.einsum("rn,nm->rm", within[..., -1], jnp.triu(jnp.ones((nb, nb), jnp.float32), 1), precision=hi)
    return (within + before[..., None]).reshape(R, nb * b)[:, :P].astype(jnp.int32)


def compact_mask(mask, capacity: int):
    """Flat (row-major) indices of the True entries of a 2-D ``mask`` (R, K), packed into
    a static length.

    Returns ``(slots, count)``: ``slots`` int32 ``(capacity,)`` holds the indices
    ``r * K + k`` in increasing order, padded with ``R * K`` (an out-of-range sentinel: pad
    gathered arrays with one row, scatter with ``mode="drop"``); ``count`` is the number of
    True entries, so ``count > capacity`` means entries were dropped (the caller must raise
    an overflow bit).  The prefix sum runs over the R row counts (XLA CPU's cumsum is slow
    on long arrays); positions within a row are summed column by column.  Jittable and
    vmappable; ``capacity`` is static.
    """
    R, K = mask.shape
    n = R * K
    if K < _FLAT_ROW and n > _FLAT_ROW:
        # a long flag list (K = 1: a list of pairs) as rows of 16: the flat indices are the
        # same, and the prefix sum runs over 16x fewer rows (2x faster on 10^5 flags)
        flat = jnp.pad(mask.reshape(-1), (0, (-n) % _FLAT_ROW)).reshape(-1, _FLAT_ROW)
        slots, count = compact_mask(flat, capacity)
        return jnp.minimum(slots, n), count
    # materialise the mask once: fused into the column sums below, it is recomputed per column
    mask = jax.lax.optimization_barrier(mask)
    m = mask.astype(jnp.int32)
    if K <= 32:
        cols = [jnp.zeros((R,), jnp.int32)]
        for k in range(1, K):
            cols.append(cols[-1] + m[:, k - 1])
        within = jnp.stack(cols, 1)                               # exclusive prefix in the row
        row_count = cols[-1] + m[:, K - 1]
    else:
        inclusive = jnp.cumsum(m, axis=1, dtype=jnp.int32)
        within, row_count = inclusive - m, inclusive[:, -1]
    row_start = inclusive_prefix_sum(row_count, R * K) - row_count
    slot = row_start[:, None] + within
    dest = jnp.where(mask & (slot < capacity), slot, capacity).reshape(-1)
    slots = jnp.full((capacity,), R * K, jnp.int32).at[dest].set(
        jnp.arange(R * K, dtype=jnp.int32), mode="drop", wrap_negative_indices=False)
    return slots, jnp.sum(row_count, dtype=jnp.int32)


def scatter_rows(index, values, n: int):
    """(n, D) sums of the rows of ``values`` (E, D) by ``index`` (E,); index n is dropped."""
    return jnp.zeros((n, values.shape[1]), values.dtype).at[index].add(values, mode="drop")


def map_filled(fn, entries, count, chunk: int):
    """``fn`` over the first ``count`` entries of a compacted list, in chunks: the cost of
    what is in the list, not of its capacity.

    ``entries`` (M,) int32 a list from :func:`compact_mask` (its first ``count`` entries
    real, the rest sentinels); ``fn`` maps a chunk of entries (chunk,) to a pytree of
    (chunk, ...) arrays and must give, for a sentinel entry, what the caller treats as
    nothing (the sentinel's output is used for every entry past ``count``).  Returns the
    pytree for all M entries.  Only ceil(count / chunk) chunks are evaluated (a
    ``fori_loop`` with a traced trip count), so a list sized for the busiest step of a run
    (a breaking charge's burst of new fragment pairs) costs each step only its own pairs.
    With M <= ``chunk``: one call, no loop.
    """
    M = entries.shape[0]
    if M <= chunk:
        return fn(entries)
    n = -(-M // chunk)
    padded = jnp.concatenate([entries, jnp.broadcast_to(entries[-1:], (n * chunk - M,))])
    empty = fn(padded[-1:])   # a sentinel's output (the list is padded with sentinels)
    init = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n * chunk,) + x.shape[1:]), empty)

    def body(k, acc):
        rows = jax.lax.dynamic_slice_in_dim(padded, k * chunk, chunk)
        return jax.tree_util.tree_map(lambda a, o: jax.lax.dynamic_update_slice_in_dim(a, o, k * chunk, 0),
                                      acc, fn(rows))

    out = jax.lax.fori_loop(0, (jnp.minimum(count, M) + chunk - 1) // chunk, body, init)
    return jax.tree_util.tree_map(lambda a: a[:M], out)
