"""The fast stepper's list primitives, all loops ``lax.while_loop``: the sort keys and
windowed sorts of the yield queues, their merge and compaction, appends, ranks and the
bit-packed compaction of the watch list."""

from __future__ import annotations


import jax
import jax.numpy as jnp



def _sort_key(t, pos):
    """One uint64 per queue entry ordering by instant t (float32 >= 0 or inf), ties by pos:
    XLA:CPU sorts one integer array about 7x faster than a float key with a payload
    (measured: 330 us against 2.4 ms for 16384 entries, one core)."""
    # the sign bit cleared: -0.0 sorts as 0.0 (XLA folds t + 0.0 to t)
    bits = jax.lax.bitcast_convert_type(t, jnp.uint32) & jnp.uint32(0x7FFFFFFF)
    return (bits.astype(jnp.uint64) << 32) | pos.astype(jnp.uint32).astype(jnp.uint64)


def _from_key(k):
    """(t, pos) of :func:`_sort_key`."""
    t = jax.lax.bitcast_convert_type((k >> 32).astype(jnp.uint32), jnp.float32)
    return t, (k & 0xFFFFFFFF).astype(jnp.uint32).astype(jnp.int32)


def _ladder(count, sizes, fn, carry):
    """carry = fn(size, carry) for the least size of ``sizes`` >= count (the largest if
    none does; nothing if count is 0): work on a static window that follows a dynamic
    count (each size is a while loop run at most once)."""
    for k, size in enumerate(sizes):
        lo = 0 if k == 0 else sizes[k - 1]
        want = (count > lo) & ((count <= size) | (k == len(sizes) - 1))
        carry = jax.lax.while_loop(lambda c: c[0], lambda c, size=size: (False, fn(size, c[1])), (want, carry))[1]
    return carry


def _sort_window(qpos, qty, lo, hi, sizes):
    """The queue entries [lo, hi) sorted by instant and written from position 0 (the rest of
    the window after them: instant inf), in a window [0, size) of the least ``sizes`` that
    holds hi; returns (qpos, qty, hi - lo).  Entries beyond the buffer (an overflow,
    caught by the caller) are not read."""
    def fn(size, c):
        qp, qt = c
        i = jnp.arange(size)
        t = jnp.where((i >= lo) & (i < hi), qt[:size], jnp.inf)
        t, pos = _from_key(jnp.sort(_sort_key(t, qp[:size])))
        return qp.at[:size].set(pos), qt.at[:size].set(t)

    qpos, qty = _ladder(jnp.where(hi > lo, hi, 0), sizes, fn, (qpos, qty))
    return qpos, qty, hi - lo


def _earliest(cty, clen, tau, chunk, sizes):
    """The live entries (finite instant) of the unsorted queue [0, clen) at instants <= tau:
    (their indices in index order, the first ``chunk`` of them, padded with the buffer's
    length; their count, which may exceed chunk).  One pass over [0, clen)."""
    cap = cty.shape[0]

    def fn(size, c):
        i = jnp.arange(size, dtype=jnp.int32)
        t = cty[:size]
        sel = (i < clen) & (t <= tau) & (t < jnp.inf)
        r = _ranks(sel) - 1
        idx = jnp.full((chunk,), cap, jnp.int32).at[jnp.where(sel, r, chunk)].set(i, mode="drop")
        return idx, r[-1] + 1

    return _ladder(clen, sizes, fn, (jnp.full((chunk,), cap, jnp.int32), jnp.zeros((), jnp.int32)))


def _compact(cpos, cty, clen, sizes):
    """The unsorted queue with its dead entries (instant inf) removed, order kept:
    (cpos, cty, live count)."""
    cap = cty.shape[0]

    def fn(size, c):
        cp, ct, _ = c
        i = jnp.arange(size, dtype=jnp.int32)
        sel = (i < clen) & (ct[:size] < jnp.inf)
        r = _ranks(sel)
        at = jnp.where(sel, r - 1, cap)
        return cp.at[at].set(cp[:size], mode="drop"), ct.at[at].set(ct[:size], mode="drop"), r[-1]

    return _ladder(clen, sizes, fn, (cpos, cty, jnp.zeros((), jnp.int32)))


def _window_sizes(chunk, cap):
    """The windows of :func:`_ladder`: chunk/8 x 4^j below the buffer's length, then it
    (a 2x ladder was no faster, within noise)."""
    sizes, size = [], max(chunk // 8, 8)
    while size < cap:
        sizes.append(size)
        size *= 4
    return sizes + [cap]


def _merge_heads(ta, pa, tb, pb):
    """The first len(ta) entries, in time order, of two sorted runs (instants ta, tb; inf
    past their ends): (t, pos, valid) of the merged run and each entry's rank in it (ties:
    run a first)."""
    c = ta.shape[0]
    ra = jnp.arange(c, dtype=jnp.int32) + jnp.searchsorted(tb, ta, side="left").astype(jnp.int32)
    rb = jnp.arange(c, dtype=jnp.int32) + jnp.searchsorted(ta, tb, side="right").astype(jnp.int32)
    at = jnp.concatenate([ra, rb])
    t = jnp.full((c,), jnp.inf, jnp.float32).at[at].set(jnp.concatenate([ta, tb]), mode="drop")
    pos = jnp.zeros((c,), jnp.int32).at[at].set(jnp.concatenate([pa, pb]), mode="drop")
    return t, pos, jnp.isfinite(t), ra, rb


def _prefix_sum(x):
    """Inclusive prefix sum of a float32 vector of small integers (exact while the total
    is below 2^24), by 32-wide triangular products, recursively over the block totals.
    On the CPU this is 2-4x faster than jnp.cumsum at the sizes of a block or a queue
    chunk, and several times faster over the 50k words of a rebuild (measured; docs/models/sgr.md,
    SGR per-step cost)."""
    b = x.shape[0]
    blocks = jnp.pad(x, (0, -b % 32)).reshape(-1, 32)
    inner = jnp.matmul(blocks, jnp.triu(jnp.ones((32, 32), jnp.float32)), precision=jax.lax.Precision.HIGHEST)
    if inner.shape[0] == 1:
        return inner.ravel()[:b]
    tot = inner[:, -1]
    return (inner + (_prefix_sum(tot) - tot)[:, None]).ravel()[:b]


def _ranks(y):
    """Inclusive running count of a boolean vector (int32); jnp.nonzero, two cumsums and
    a scatter, costs 4x more than a scatter by these ranks at a block's size."""
    return _prefix_sum(y.astype(jnp.float32)).astype(jnp.int32)


def _append(qlen, y, *pairs):
    """Each (q, values) of ``pairs`` with the entries of values where y written in order
    from qlen (beyond the buffer dropped: the queue's overflow check catches that); the
    ranks are computed once for all of them."""
    at = jnp.where(y, qlen + _ranks(y) - 1, pairs[0][0].shape[0])
    return tuple(q.at[at].set(v, mode="drop") for q, v in pairs)


def _pack(mask):
    """A boolean mask as 32 flags a uint32 word along its last axis (padded with False to
    a whole word; no copy when that axis is a multiple of 32)."""
    m = mask.shape[-1]
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, -m % 32)]
    bits = jnp.pad(mask, pad).reshape(mask.shape[:-1] + (-1, 32)).astype(jnp.uint32)
    return jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def _row_counts(mask):
    """True entries of each row of a boolean (n, m) mask, by popcounts of its packed rows
    (a bool reduction over m is 4x slower on the CPU, measured)."""
    return jnp.sum(jax.lax.population_count(_pack(mask)).astype(jnp.int32), axis=1)


def _compact_words(words, size, out, block):
    """Indices of the set flags of packed ``words`` (_pack of a flat mask of ``size``), in
    order, without a cumsum over all elements (slow here): prefix-sum the popcounts, then
    find each output's word by bisection and its bit by a 5-step popcount bisection.
    Work ~ one pass + (number found).  Returns (out with the indices written from 0 and
    ``size`` after them to the end of their last block (later entries are left as they
    were: readers mask by the count), count).  Writing into the old list instead of a
    fresh array saves a fill and a copy of the whole buffer per rebuild."""
    s = size
    nw = words.shape[0]
    pop = jax.lax.population_count(words).astype(jnp.int32)
    incl = _prefix_sum(pop.astype(jnp.float32)).astype(jnp.int32) if s < 2**24 else jnp.cumsum(pop)
    count = incl[-1]

    def body(c):
        b, out = c
        q = b * block + jnp.arange(block, dtype=jnp.int32)
        w = jnp.minimum(jnp.searchsorted(incl, q, side="right").astype(jnp.int32), nw - 1)
        word = words[w]
        r = q - (incl[w] - jax.lax.population_count(word).astype(jnp.int32))
        lo = jnp.zeros_like(q)
        for size in (16, 8, 4, 2, 1):
            mid = lo + size
            below = jax.lax.population_count(word & ((jnp.uint32(1) << mid.astype(jnp.uint32)) - 1))
            lo = jnp.where(below.astype(jnp.int32) <= r, mid, lo)
        idx = jnp.where(q < count, w * 32 + lo, s)
        return b + 1, jax.lax.dynamic_update_slice(out, idx, (b * block,))

    _, out = jax.lax.while_loop(lambda c: c[0] * block < count, body, (jnp.zeros((), jnp.int32), out))
    return out, count


def _blocks(count, block, fn, carry):
    """carry = fn(start, valid, carry) over blocks of ``block`` positions below count."""
    def body(c):
        b, carry = c
        start = b * block
        return b + 1, fn(start, (start + jnp.arange(block)) < count, carry)
    return jax.lax.while_loop(lambda c: c[0] * block < count, body, (jnp.zeros((), jnp.int32), carry))[1]
