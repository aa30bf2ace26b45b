"""The thermal yield queue of the fast stepper (jaxyield._ensemble_fast): the windowed sort
and the merge of the two queues' heads give exactly numpy's order by (instant, position),
at every window of the ladder, with ties, -0.0 and inf tails."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxyield import _ensemble_fast as F

CAP = 5000
SIZES = F._window_sizes(256, CAP)  # 32, 128, 512, 2048, then the buffer's length


def _reference(t, pos):
    order = np.lexsort((pos, t))
    return t[order], pos[order]


@pytest.fixture(scope="module")
def sort_fn():
    return jax.jit(lambda qp, qt, lo, hi: F._sort_window(qp, qt, lo, hi, SIZES))


def test_window_ladder():
    assert SIZES == [32, 128, 512, 2048, CAP]
    assert F._window_sizes(8, 40) == [8, 32, 40]


@pytest.mark.parametrize("lo,hi", [(0, 1), (3, 30), (0, 32), (10, 129), (200, 600), (0, 2048), (1, 4999), (7, 7)])
def test_sort_window_orders_by_instant_then_position(sort_fn, lo, hi):
    rng = np.random.default_rng(lo * 7919 + hi)
    # coarse instants (many ties), a -0.0 and an exact zero among them
    qt = np.round(rng.uniform(0, 2, CAP), 2).astype(np.float32)
    k = min(2, hi - lo)
    qt[lo:lo + k] = [-0.0, 0.0][:k]
    qp = rng.permutation(CAP).astype(np.int32)
    p2, t2, count = sort_fn(jnp.asarray(qp), jnp.asarray(qt), lo, hi)
    assert int(count) == hi - lo
    t_ref, p_ref = _reference(np.abs(qt[lo:hi]) * 1.0, qp[lo:hi])
    np.testing.assert_array_equal(np.asarray(t2)[: hi - lo], t_ref.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(p2)[: hi - lo], p_ref)
    assert not np.any(np.signbit(np.asarray(t2)[: hi - lo]))
    if hi == lo:  # nothing to sort: the buffer is left as it was
        np.testing.assert_array_equal(np.asarray(t2), qt)
        return
    window = next(s for s in SIZES if s >= hi)
    assert np.all(np.isinf(np.asarray(t2)[hi - lo:window]))  # the rest of the window: inf
    np.testing.assert_array_equal(np.asarray(t2)[window:], qt[window:])  # beyond it: untouched


@pytest.mark.parametrize("na,nb", [(0, 0), (256, 0), (0, 256), (100, 200), (256, 256), (3, 5)])
def test_merge_heads_is_the_first_entries_of_the_merged_runs(na, nb):
    c = 256
    rng = np.random.default_rng(na * 1000 + nb)

    def run(k, base):
        t = np.full(c, np.inf, np.float32)
        t[:k] = np.sort(np.round(rng.uniform(0, 1, k), 2)).astype(np.float32)
        return t, (base + np.arange(c)).astype(np.int32)

    ta, pa = run(na, 0)
    tb, pb = run(nb, 10_000)
    t, pos, valid, ra, rb = jax.jit(F._merge_heads)(*map(jnp.asarray, (ta, pa, tb, pb)))
    # reference: a stable merge, run a first among equal instants
    keys = [(ta[i], 0, i) for i in range(na)] + [(tb[j], 1, j) for j in range(nb)]
    keys.sort()
    want = keys[:c]
    k = len(want)
    np.testing.assert_array_equal(np.asarray(t)[:k], np.array([w[0] for w in want], np.float32))
    np.testing.assert_array_equal(np.asarray(pos)[:k], np.array([(pa if w[1] == 0 else pb)[w[2]] for w in want]))
    assert np.asarray(valid).sum() == k and np.all(np.asarray(valid)[:k])
    ranks = np.concatenate([np.asarray(ra), np.asarray(rb)])
    assert sorted(ranks.tolist()) == list(range(2 * c))  # one place for every entry
    taken_a = int(np.sum((np.arange(c) < na) & (np.asarray(ra) < c)))
    assert taken_a == sum(1 for w in want if w[1] == 0)


@pytest.mark.parametrize("clen,tau", [(0, 1.0), (20, 0.5), (300, 0.05), (300, 2.0), (3000, 0.1), (4999, np.inf)])
def test_earliest_and_compact_against_numpy(clen, tau):
    """The unsorted second queue: the live entries no later than tau (the first chunk of
    them in index order, and how many there are), and compaction keeping the order."""
    chunk = 256
    rng = np.random.default_rng(clen)
    ct = np.round(rng.uniform(0, 1, CAP), 3).astype(np.float32)
    ct[rng.uniform(size=CAP) < 0.3] = np.inf  # dead entries
    cp = rng.permutation(CAP).astype(np.int32)
    idx, count = jax.jit(F._earliest, static_argnums=(3, 4))(jnp.asarray(ct), clen, tau, chunk, tuple(SIZES))
    sel = np.flatnonzero(np.isfinite(ct[:clen]) & (ct[:clen] <= tau))
    assert int(count) == sel.size
    k = min(sel.size, chunk)
    np.testing.assert_array_equal(np.asarray(idx)[:k], sel[:k])
    assert np.all(np.asarray(idx)[k:] == CAP)
    p2, t2, live = jax.jit(F._compact, static_argnums=3)(jnp.asarray(cp), jnp.asarray(ct), clen, tuple(SIZES))
    keep = np.flatnonzero(np.isfinite(ct[:clen]))
    assert int(live) == keep.size
    np.testing.assert_array_equal(np.asarray(t2)[: keep.size], ct[keep])
    np.testing.assert_array_equal(np.asarray(p2)[: keep.size], cp[keep])
