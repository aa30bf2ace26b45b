"""The fast stepper of the streamline ensembles (``method="fast"``): the continuous-time
model on an active set, shared by the EPM and SGR (athermal, and thermal at x > 0).

The model is the paper's with its time step taken to zero: an element above its threshold
yields at rate 1/tau0.  Thresholds are uniform (EPM: l_c) or per element (SGR at x = 0:
sqrt(2E/k), a new E at each rebirth); the :class:`~jaxyield._ensemble.YieldLaw` passed in
says which, how elements start and what a reborn element draws.  Each element carries an Exp(1) clock of above-threshold time
(units tau0), drawn at the start and at every rebirth; it yields when the clock runs out.
That is the same law as Bernoulli trials of probability Dt/tau0 per step as Dt -> 0, and
it means random numbers are drawn per yield only.

Thermal laws (SGR at x > 0: every element has a rate r(l, E)): the clock runs on the
integrated hazard along each step's linear path (:func:`_thermal_hazard`); the active set
holds the elements whose clock is within a hazard bound over a time horizon (see
:func:`rebuild`); a kicked element's clock restarts at the kick.  That restart is unbiased
only if every kick reaches a W member before the member's own later yield, so the thermal
queue is processed in time order: the step's first yields are sorted by instant once
(:func:`_sort_window`); the yields a chunk adds (cascades, re-yields of reborn elements)
go to a second, unsorted queue; each chunk takes from it the entries no later than the
main queue's chunk-th (:func:`_earliest`, one pass; should they be more than a chunk, the
second queue is sorted into the main one), sorts those few and takes the earliest chunk
of the two (:func:`_merge_heads`); and the chunk is cut before its first entry kicked by
an earlier entry of the same chunk.  Measured bias and cost: docs/models/sgr.md.  With
``queue="native"`` (SGR ageing's default where it builds, see jaxyield.sgr.fast_config) a
thermal step's queue runs instead in :mod:`jaxyield._native`: one yield at a time in exact
time order from a binary heap, the same physics, its own random streams, about 3x cheaper
a yield.

What makes it fast:

* Active set.  Elements store l relative to their streamline's strain since the last
  fold (``l = l_rel + gamma_n``), so advection touches N numbers.  A watch list W holds
  every element within its streamline's margin of threshold at the last rebuild; W is
  rebuilt (one pass over all elements) only when some streamline has moved its margin
  since, and a kicked element that lands within the margin is appended.  So an element
  outside W is provably below threshold, and a step touches only W and the yields (W is
  ~0.5% of the elements).  Margins are a few steps of each streamline's own advection,
  so the fast streamlines of a band get wide ones and the rest narrow ones.  W lives in
  contiguous arrays (element index, l_rel, clock); a rebuild writes it back.
* Long steps with exact event times.  Streamline rates come from force balance treated
  implicitly over the step, gdot_n = gdot + (mean(sigma) - sigma_n)/(eta + G h), stable for
  h >> eta.  Within a step every element moves linearly; the time it spends above threshold
  and the instant t_y its clock runs out are exact.  A yield at t_y kicks its three
  neighbours at t_y: a kicked element's clock is re-accounted over [t_y, h] along its new
  path, and if it runs out it yields inside the same step (a cascade, processed as a
  queue).  So avalanche timing does not depend on h; h is limited by accuracy only: at most
  ``dl_max`` strain of advection on any streamline, and ``lag_max`` of stress-drop strain
  (the yields' stress jumps / G, which reach the rates only at the next step) on any
  streamline relative to the mean, per step, and ``h_max`` tau0.
* Predicted jumps (``predict`` > 0; the EPM's default).  Without them a step's rates see
  its own stress jumps only at the next step, so in a steady band (jumps balancing the
  loading) the implicit force balance needs a stress deficit (eta + G h)/eta times the
  true one to carry the band's rate: of order G dl on the band, and dl_max must stay
  small.  With them the step's jumps are taken as h times a running average of the jump
  rate, inside the implicit solve, which makes that deficit exact in a steady band; what
  lag_max then bounds is the prediction's miss, large only while the rates change (the
  stress drop), so the steps stay short there and grow in the band.
* Readout of B uses the continuous-time rates: the implicit rates for the slow part plus
  each recent stress jump with its exact decay exp(-G (h - t_y)/eta)/eta (the jumps of the
  last step would otherwise count with the implicit weight 1/(eta + G h)).

All loops are ``lax.while_loop``, never ``lax.cond``.  Batches do not run in lockstep:
:func:`jaxyield.epm.solve_epm` gives this solver a vmap rule that maps over the members
(lockstep would mask every data-dependent loop with selects over whole arrays).  Compile
with ``jaxyield.epm_jit`` (an XLA copy-insertion option, see jaxyield._ensemble).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _rng
from . import observables as obs
from ._flow import force_balance, kick_rows, kick_sizes, total_stress
from .results import Status

BIG = 3.0e38  # clock of an element already queued to yield in this step


class FastState(eqx.Module):
    """Element arrays (flat, index n*M + j), authoritative for elements outside W:
    l_rel f32 (l minus the streamline's strain gamma), clock f32 [tau0]; slot int32 (W
    position, -1 outside); owner int32 (scratch for de-duplicating kick targets).  The
    watch list, stored contiguously (first wlen entries): wi (element index), wl, wc (its
    l_rel and clock, authoritative while it is in W).  Per streamline (float64): gamma
    (strain since the last fold), gref (gamma at the last rebuild), lsum (sum of l_rel).
    margin of the list; the yield queue qpos (W positions) / qty (instants in the step);
    h_prev and the last step's stress jumps per streamline, plain and decayed.  thr / wthr:
    the yield thresholds of the elements / of the W entries (float32), or one scalar for
    all (a uniform law: then nothing per element is stored); a thermal law stores trap
    depths E there.  t_left: time to the thermal horizon [tau0] (inf for athermal laws);
    wq: for a thermal law, the instant in the step a W entry is queued to yield at (a
    queue entry whose instant no longer matches was cancelled by a kick).  jrate (N,):
    the predicted stress-jump rate of each streamline [G/tau0] (an average of the last
    steps' jumps, see ``predict`` in :func:`solve`); jpred (N,): the jumps the last step
    predicted [G].  cpos / cty: a thermal law's second queue (yields added by a step's
    chunks, unsorted, instant inf where taken; length 1 for athermal laws)."""

    l_rel: jax.Array
    clock: jax.Array
    slot: jax.Array
    owner: jax.Array
    wi: jax.Array
    wl: jax.Array
    wc: jax.Array
    wlen: jax.Array
    margin: jax.Array
    gamma: jax.Array
    gref: jax.Array
    lsum: jax.Array
    qpos: jax.Array
    qty: jax.Array
    h_prev: jax.Array
    jump: jax.Array
    jump_w: jax.Array
    key: jax.Array
    thr: jax.Array
    wthr: jax.Array
    t_left: jax.Array
    wq: jax.Array
    jrate: jax.Array
    jpred: jax.Array
    cpos: jax.Array
    cty: jax.Array


def _at(a, i):
    """Threshold(s) at flat positions i (a uniform threshold is a scalar)."""
    return a if a.ndim == 0 else a[i]


def _block(a, start, size):
    return a if a.ndim == 0 else jax.lax.dynamic_slice(a, (start,), (size,))


def _put(a, i, v):
    """a with entries i set to v (out-of-range i dropped); a scalar stays as it is."""
    return a if a.ndim == 0 else a.at[i].set(v, mode="drop")


def _above_time(x0, x1, dur, lc):
    """Time a linear path from x0 to x1 (taking ``dur``) spends at |x| > lc."""
    ad = jnp.maximum(jnp.abs(x1 - x0), 1e-30)
    up = jnp.clip((jnp.maximum(x0, x1) - lc) / ad, 0.0, 1.0)
    lo = jnp.clip((-lc - jnp.minimum(x0, x1)) / ad, 0.0, 1.0)
    return dur * (up + lo)


def _entry_time(x0, x1, dur, lc):
    """First time the linear path is at |x| > lc (dur if never)."""
    d = x1 - x0
    sd = jnp.where(d == 0, 1.0, d)
    f = jnp.where(d > 0, (lc - x0) / sd, jnp.where(d < 0, (x0 + lc) / (-sd), 1.0))
    return dur * jnp.where(jnp.abs(x0) > lc, 0.0, jnp.clip(f, 0.0, 1.0))


def _mean_exp(a, b):
    """(e^b - e^a)/(b - a): the mean of exp over an exponent linear from a to b."""
    d = jnp.abs(b - a)
    return jnp.exp(jnp.maximum(a, b)) * jnp.where(d > 1e-4, -jnp.expm1(-d) / jnp.maximum(d, 1e-4), 1.0 - 0.5 * d)


def _thermal_hazard(law, x0, x1, dur, E):
    """tau0 x the integrated hazard of a thermal law along the linear path x0 -> x1 (taking
    ``dur``): time at |l| >= threshold counts fully, the rest with its log rate taken linear
    in time between the ends (exact to k dl^2/(8x) in the exponent, dl the path's length)."""
    up = _above_time(x0, x1, dur, law.threshold(E))
    return up + (dur - up) * _mean_exp(law.log_rate(x0, E), law.log_rate(x1, E))


def _grow_time(c, dur, a, b):
    """First t in [0, dur] with int_0^t exp(a + (b - a) s/dur) ds = c (dur if never)."""
    z = c * jnp.exp(-a)
    sl = (b - a) / jnp.maximum(dur, 1e-30)
    q = sl * z
    t = jnp.where(jnp.abs(q) < 1e-4, z * (1.0 - 0.5 * q),
                  jnp.log1p(jnp.maximum(q, -1.0)) / jnp.where(sl == 0, 1.0, sl))
    return jnp.where(jnp.isfinite(t) & (q > -1.0), jnp.clip(t, 0.0, dur), dur)


def _thermal_hit(law, x0, x1, dur, E, c):
    """The instant in [0, dur] at which the hazard along the path (see _thermal_hazard)
    reaches c [time] (about dur or later if it does not): the path's pieces at and below
    the threshold taken in time order."""
    a, b = law.log_rate(x0, E), law.log_rate(x1, E)
    up = _above_time(x0, x1, dur, law.threshold(E))
    low = dur - up
    low_hazard = low * _mean_exp(a, b)
    from_up = jnp.where(c <= up, c, up + _grow_time(c - up, low, 0.0, b))
    from_low = jnp.where(c <= low_hazard, _grow_time(c, low, a, b), low + (c - low_hazard))
    return jnp.where(a >= 0, from_up, from_low)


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


def _rates(p, st, m, homogeneous, h, predict=False):
    """Streamline rates of an implicit step of length h (h = 0: explicit); with
    ``predict``, the step's stress jumps are taken as h * jrate, implicitly with the rest."""
    sig = p.G * (st.lsum / m + st.gamma)
    if homogeneous:
        return jnp.full_like(sig, p.gdot)
    if predict:
        sig = sig + h * st.jrate
    return force_balance(sig, p.gdot, p.eta, p.G * h)


def readout(p, st, m, homogeneous, predict=False):
    """(Sigma, B): B = var_n(gdot_n)/gdot^2 with the continuous-time rates (see module):
    the implicit rates of the last step, with each of its stress jumps counted at its
    exact decay instead of the implicit weight (and, with ``predict``, the predicted
    jumps of the next step of the same length in the implicit part)."""
    sig = p.G * (st.lsum / m + st.gamma)
    total = total_stress(sig, p.gdot, p.eta)
    if homogeneous:
        return total, jnp.zeros(())
    h = st.h_prev
    jw = st.jump_w - jnp.mean(st.jump_w)
    j = st.jump - jnp.mean(st.jump)
    if predict:
        sig = sig + h * st.jrate
    gd = force_balance(sig, p.gdot, p.eta, p.G * h) - (jw / p.eta - j / (p.eta + p.G * h))
    return total, obs.banding_variance(gd, p.gdot)


def init(p, law, key, n, m, *, pad):
    """The law's start (l and thresholds), fresh Exp(1) clocks, an empty watch list
    (margin 0 forces a rebuild before the first step)."""
    k_l, k_c, k_run = jax.random.split(key, 3)
    s = n * m
    c = s + pad
    l0, thr = law.start(k_l, n, m)
    wthr = thr if thr.ndim == 0 else jnp.zeros((c,), jnp.float32)
    clock = jax.random.exponential(k_c, (s,), dtype=jnp.float32)
    zc = lambda: jnp.zeros((c,), jnp.float32)
    return FastState(
        l_rel=l0, clock=clock, slot=jnp.full((s,), -1, jnp.int32),
        owner=jnp.zeros((s,), jnp.int32), wi=jnp.full((c,), s, jnp.int32), wl=zc(), wc=zc(),
        wlen=jnp.zeros((), jnp.int32), margin=jnp.zeros((n,)), gamma=jnp.zeros((n,)),
        gref=jnp.zeros((n,)), lsum=jnp.sum(l0.reshape(n, m), axis=1, dtype=jnp.float64),
        qpos=jnp.zeros((c,), jnp.int32), qty=zc(), h_prev=jnp.zeros(()),
        jump=jnp.zeros((n,)), jump_w=jnp.zeros((n,)), key=k_run, thr=thr, wthr=wthr,
        t_left=jnp.full((), jnp.inf), wq=zc(), jrate=jnp.zeros((n,)), jpred=jnp.zeros((n,)),
        cpos=jnp.zeros((c if law.thermal else 1,), jnp.int32),
        cty=zc() if law.thermal else jnp.zeros((1,), jnp.float32))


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


def rebuild(p, st, m, w_target, m_floor, m_ceil=0.1, block=1024, fold_at=0.25, law=None, t_h=None):
    """Rebuild the watch list: write W back to the element arrays, fold gamma into l_rel
    when it has grown past ``fold_at`` (float32 resolution), pick each streamline's margin,
    then gather the new list.  m_floor (N,): the least margin of each streamline (a few
    steps of its own advection, so that a band's fast streamlines get a wide margin and
    the others a narrow one); margins are widened towards m_ceil, in proportion, while the
    list stays below about w_target elements (densities from the counts within m_ceil,
    taken locally flat).  One or two passes over all elements plus work ~ the list.

    A thermal law (every element has a rate) keeps off the list the elements whose hazard
    cannot reach their clock within the horizon ``t_h`` [tau0]: the hazard bound there is
    t_h r(|l| + margin, E), and an element with a clock above it provably does not yield
    before the next rebuild (one is forced when t_h has passed, by the solver).  Its clock
    minus the bound is again Exp(1) and independent of everything else, so it is stored as
    the element's fresh clock for the next rebuild; the clocks of the list, whose history
    conditions them, are redrawn at write-back (the process is memoryless)."""
    n = st.gamma.shape[0]
    s = n * m
    thermal = law is not None and law.thermal
    key, k_wb = _rng.split(st.key)

    def write_back(start, valid, c):
        l_rel, clock, slot, thr = c
        i = jnp.where(valid, jax.lax.dynamic_slice(st.wi, (start,), (block,)), s)
        l_rel = l_rel.at[i].set(jax.lax.dynamic_slice(st.wl, (start,), (block,)), mode="drop")
        if thermal:
            fresh = jax.random.exponential(jax.random.fold_in(_rng.key(k_wb), start), (block,), jnp.float32)
            clock = clock.at[i].set(fresh, mode="drop")
        else:
            clock = clock.at[i].set(jax.lax.dynamic_slice(st.wc, (start,), (block,)), mode="drop")
        thr = _put(thr, i, _block(st.wthr, start, block))
        return l_rel, clock, slot.at[i].set(-1, mode="drop"), thr

    l_rel, clock, slot, thr = _blocks(st.wlen, block, write_back, (st.l_rel, st.clock, st.slot, st.thr))

    def fold(c):
        l_rel, gamma, gref, lsum, _ = c
        g32 = gamma.astype(jnp.float32)
        l2 = l_rel.reshape(n, m) + g32[:, None]
        d = g32.astype(jnp.float64)
        return l2.ravel(), gamma - d, gref - d, jnp.sum(l2, axis=1, dtype=jnp.float64), False

    need = jnp.max(jnp.abs(st.gamma)) > fold_at
    l_rel, gamma, gref, lsum, _ = jax.lax.while_loop(
        lambda c: c[-1], fold, (l_rel, st.gamma, st.gref, st.lsum, need))
    g32 = gamma.astype(jnp.float32)
    thr_nm = thr if thr.ndim == 0 else thr.reshape(n, m)
    m_floor = jnp.broadcast_to(jnp.minimum(m_floor, m_ceil), (n,))
    if thermal:
        margin = m_floor
        l_far = jnp.abs(l_rel.reshape(n, m) + g32[:, None]) + margin.astype(jnp.float32)[:, None]
        bound = ((t_h / p.tau0).astype(jnp.float32) * jnp.exp(law.log_rate(l_far, thr_nm))).ravel()
        near = clock <= bound
        clock = jnp.where(near, clock, clock - bound)
        t_left = jnp.asarray(t_h, jnp.float64)
        words = _pack(near.ravel())
    else:
        dist = lambda l: thr_nm - jnp.abs(l.reshape(n, m) + g32[:, None])
        rho = _row_counts(dist(l_rel) < m_ceil) / m_ceil
        grow = jnp.maximum(w_target / jnp.maximum(jnp.sum(rho * m_floor), 1.0), 1.0)
        margin = jnp.clip(m_floor * grow, m_floor, m_ceil)
        # the barrier makes XLA compute the distances again instead of storing them
        # (a pass over 1.6M elements costs less than writing and reading them back)
        words = _pack((dist(jax.lax.optimization_barrier(l_rel)) < margin.astype(jnp.float32)[:, None]).ravel())
        t_left = st.t_left
    wi, wlen = _compact_words(words, s, st.wi, block)

    def gather(start, valid, c):
        wl, wc, slot, wthr = c
        i = jax.lax.dynamic_slice(wi, (start,), (block,))
        safe = jnp.minimum(i, s - 1)
        wl = jax.lax.dynamic_update_slice(wl, l_rel[safe], (start,))
        wc = jax.lax.dynamic_update_slice(wc, clock[safe], (start,))
        if thr.ndim:
            wthr = jax.lax.dynamic_update_slice(wthr, thr[safe], (start,))
        return wl, wc, slot.at[jnp.where(valid, i, s)].set(start + jnp.arange(block, dtype=jnp.int32), mode="drop"), wthr

    wl, wc, slot, wthr = _blocks(wlen, block, gather, (st.wl, st.wc, slot, st.wthr))
    return eqx.tree_at(
        lambda t: (t.l_rel, t.clock, t.slot, t.wi, t.wl, t.wc, t.wlen, t.margin, t.gamma, t.gref, t.lsum,
                   t.thr, t.wthr, t.t_left, t.key),
        st, (l_rel, clock, slot, wi, wl, wc, wlen, margin, gamma, gamma, lsum, thr, wthr, t_left,
             key if thermal else st.key))


def step(p, law, st, h, m, homogeneous, *, block, chunk, predict=0.0, native=False):
    """Advance the state by h [tau0] (see the module docstring).  Returns (state, ok).
    native (thermal laws only): phase 2 by the C++ queue of :mod:`jaxyield._native`."""
    n = st.gamma.shape[0]
    s = n * m
    tau0 = p.tau0.astype(jnp.float32)
    h32 = h.astype(jnp.float32)
    gd = _rates(p, st, m, homogeneous, h, predict > 0)
    g_end = st.gamma + gd * h
    ge32, gd32 = g_end.astype(jnp.float32), gd.astype(jnp.float32)
    gref32 = st.gref.astype(jnp.float32)
    decay_rate = (p.G / p.eta).astype(jnp.float32)
    thermal = law.thermal
    if thermal:  # hazards along linear paths, and the instant a clock runs out
        hazard = lambda x0, x1, dur, e: _thermal_hazard(law, x0, x1, dur, e)
        hit = lambda x0, x1, dur, e, c: _thermal_hit(law, x0, x1, dur, e, c)
    else:
        hazard = _above_time

    # ---- phase 1: every W element along its unkicked path over [0, h]
    def phase1(start, valid, c):
        wc, qpos, qty, qlen, wq = c
        i = jax.lax.dynamic_slice(st.wi, (start,), (block,))
        row = jnp.minimum(i, s - 1) // m
        x1 = jax.lax.dynamic_slice(st.wl, (start,), (block,)) + ge32[row]
        x0 = x1 - gd32[row] * h32
        # the barrier materialises the read, so that XLA updates wc in place instead of
        # copying the whole array to let fused consumers read the old version (measured)
        ck = jax.lax.optimization_barrier(jax.lax.dynamic_slice(wc, (start,), (block,)))
        lc = _block(st.wthr, start, block)
        left = ck - hazard(x0, x1, h32, lc) / tau0
        y = valid & (left <= 0)
        if thermal:
            t_y = jnp.minimum(hit(x0, x1, h32, lc, ck * tau0), h32)
        else:
            t_y = jnp.minimum(_entry_time(x0, x1, h32, lc) + ck * tau0, h32)
        wc = jax.lax.dynamic_update_slice(wc, jnp.where(y, BIG, jnp.where(valid, left, ck)), (start,))
        if thermal:
            wq = jax.lax.dynamic_update_slice(wq, jnp.where(y, t_y, 0.0), (start,))
        qpos, qty = _append(qlen, y, (qpos, start + jnp.arange(block, dtype=jnp.int32)), (qty, t_y))
        return wc, qpos, qty, qlen + jnp.sum(y, dtype=jnp.int32), wq

    wc, qpos, qty, qlen, wq = _blocks(st.wlen, block, phase1,
                                      (st.wc, st.qpos, st.qty, jnp.zeros((), jnp.int32), st.wq))
    if thermal and native:  # the kernel sorts the first yields itself
        return _native_phase2(p, law, st, h, m, predict, g_end, ge32, gd32, gref32, decay_rate,
                              wc, wq, qpos, qty, qlen)
    if thermal:  # the first yields in time order, once; a chunk's own go to the second queue
        cap = qpos.shape[0]
        sizes = _window_sizes(chunk, cap)
        qpos, qty, _ = _sort_window(qpos, qty, 0, qlen, sizes)

    # ---- phase 2: the yield queue, in chunks; kicks may queue more yields (cascade)
    max_chunks = 4 * (s // chunk) + 16
    k3 = 3 * chunk
    ids = jnp.arange(k3, dtype=jnp.int32)

    def q_cond(c):
        return ((c[0] < c[1]) | (c[-3] > 0)) & (c[-1] < max_chunks)

    def to_main(c):
        # the second queue joins the main one's pending entries, in one sort (its dead
        # entries, instant inf, sort to the end)
        qpos, qty, head, qlen, cpos, cty, clen, clive, over, _ = c
        def put(size, q):
            qp, qt = q
            i = jnp.arange(size, dtype=jnp.int32)
            at = jnp.where(i < clen, qlen + i, cap)
            return qp.at[at].set(cpos[:size], mode="drop"), qt.at[at].set(cty[:size], mode="drop")
        qpos, qty = _ladder(clen, sizes, put, (qpos, qty))
        over = over | (qlen + clen > cap)
        qpos, qty, _ = _sort_window(qpos, qty, head, qlen + clen, sizes)
        z = jnp.zeros((), jnp.int32)
        return qpos, qty, z, qlen - head + clive, cpos, cty, z, z, over, False

    def q_body(c):
        (head, qlen, l_rel, clock, slot, owner, wi, wl, wc, wlen, qpos, qty,
         jumps, key, wthr, wq, cpos, cty, clen, clive, over, it) = c
        key, k_c, k_t = _rng.split(key, 3)
        k_c, k_t = _rng.key(k_c), _rng.key(k_t)
        if thermal:
            # the second queue's entries no later than the main queue's chunk-th (all of
            # them once it has fewer); more than a chunk of them: merged into it first
            last = head + chunk - 1
            tau = jnp.where(last < qlen, qty[jnp.minimum(last, cap - 1)], jnp.inf)
            idx, many = _earliest(cty, clen, tau, chunk, sizes)
            qpos, qty, head, qlen, cpos, cty, clen, clive, over, _ = jax.lax.while_loop(
                lambda q: q[-1], to_main, (qpos, qty, head, qlen, cpos, cty, clen, clive, over, many > chunk))
            idx = jnp.where(many > chunk, cap, idx)
        live_a = (head + jnp.arange(chunk)) < qlen
        wp = jax.lax.dynamic_slice(qpos, (head,), (chunk,))
        ty = jax.lax.dynamic_slice(qty, (head,), (chunk,))
        if thermal:  # the earliest entries of the two queues, in time order
            tb, ib = _from_key(jnp.sort(_sort_key(
                jnp.where(idx < cap, cty[jnp.minimum(idx, cap - 1)], jnp.inf), idx)))
            live_b = ib < cap
            ty, wp, yes, rank_a, rank_b = _merge_heads(
                jnp.where(live_a, ty, jnp.inf), wp, tb, cpos[jnp.minimum(ib, cap - 1)])
        else:
            done = jnp.minimum(head + chunk, qlen)  # cascade entries go after qlen: not skipped
            yes = live_a
        # entries past qlen are stale (earlier steps', possibly later than this h: their
        # decay factor would overflow to inf, and 0 * inf is NaN)
        wp, ty = jnp.where(yes, wp, 0), jnp.where(yes, ty, 0.0)
        cols = _rng.randint(k_t, (chunk, 3), m)
        if thermal:
            # skip entries cancelled by a kick (see below)
            yes = yes & (wc[wp] >= 0.5 * BIG) & (wq[wp] == ty)
            wp, ty = jnp.where(yes, wp, 0), jnp.where(yes, ty, 0.0)
            # process only the prefix of the chunk in which no entry is kicked by an earlier
            # one: a kick must reach a member before its own (later) yield, which the kick
            # then cancels and decides afresh (a W member's clock is conditioned by the
            # list's bound, so only the clock drawn fresh at the kick is unbiased)
            row0 = jnp.minimum(wi[wp], s - 1) // m
            tgt0 = jnp.where(yes[:, None], kick_rows(row0, n) * m + cols, s).astype(jnp.int32).ravel()
            own = jnp.where(yes, wi[wp], s)
            owner = owner.at[own].set(k3, mode="drop").at[tgt0].set(k3, mode="drop")
            owner = owner.at[tgt0].min(ids, mode="drop")
            hit_by_earlier = yes & (owner[jnp.minimum(own, s - 1)] < 3 * jnp.arange(chunk, dtype=jnp.int32))
            cut = jnp.min(jnp.where(hit_by_earlier, jnp.arange(chunk, dtype=jnp.int32), chunk))
            yes = yes & (jnp.arange(chunk) < cut)
            wp = jnp.where(yes, wp, 0)
            done = head + jnp.sum(live_a & (rank_a < cut), dtype=jnp.int32)
            taken_b = live_b & (rank_b < cut)
            cty = cty.at[jnp.where(taken_b, ib, cap)].set(jnp.inf, mode="drop")
            clive = clive - jnp.sum(taken_b, dtype=jnp.int32)
        row = jnp.minimum(wi[wp], s - 1) // m
        after = gd32[row] * (h32 - ty)            # reborn at t_y, advected to the step end
        l_y = jnp.where(yes, wl[wp] + ge32[row] - after, 0.0)  # strain released
        l_y = jax.lax.optimization_barrier(l_y)   # read before wl is written (see phase 1)
        drop = jnp.where(yes, wp, wl.shape[0])
        wl = wl.at[drop].set(after - ge32[row], mode="drop")
        fresh = jax.random.exponential(k_c, (chunk,), jnp.float32)
        if wthr.ndim:  # a fresh threshold for each reborn element
            e_new = law.reborn(jax.random.fold_in(k_c, 1), row)
            wthr = wthr.at[drop].set(e_new, mode="drop")
        if thermal:
            # a reborn element (l = 0 at t_y) may yield again before the step ends
            rest_r = h32 - ty
            left_r = fresh - hazard(jnp.zeros_like(after), after, rest_r, e_new) / tau0
            ry = yes & (left_r <= 0)
            t_r = jnp.minimum(ty + hit(jnp.zeros_like(after), after, rest_r, e_new, fresh * tau0), h32)
            wc = wc.at[drop].set(jnp.where(ry, BIG, left_r), mode="drop")
            wq = wq.at[drop].set(jnp.where(ry, t_r, ty), mode="drop")
            cpos, cty = _append(clen, ry, (cpos, wp), (cty, t_r))
            clen, clive = clen + jnp.sum(ry, dtype=jnp.int32), clive + jnp.sum(ry, dtype=jnp.int32)
        else:
            wc = wc.at[drop].set(fresh, mode="drop")
        decay = jnp.exp(-decay_rate * (h32 - ty))
        rows = kick_rows(row, n)
        kick = kick_sizes(p.w.astype(jnp.float32), l_y).ravel()
        tgt = jnp.where(yes[:, None], rows * m + cols, s).astype(jnp.int32).ravel()
        tsafe = jnp.minimum(tgt, s - 1)
        tslot = jax.lax.optimization_barrier(jnp.where(tgt < s, slot[tsafe], -1))
        member = tslot >= 0
        wl = wl.at[jnp.where(member, tslot, wl.shape[0])].add(kick, mode="drop")
        l_rel = l_rel.at[jnp.where(member, s, tgt)].add(kick, mode="drop")
        dl_rows = jnp.concatenate([-l_y[:, None], kick.reshape(chunk, 3)], axis=1).astype(jnp.float64)
        all_rows = jnp.concatenate([row[:, None], rows], axis=1).ravel()
        # each streamline's stress jumps, plain and decayed to the step end, in one scatter
        jumps = jumps.at[all_rows].add(
            jnp.stack([dl_rows, dl_rows * decay[:, None].astype(jnp.float64)], axis=-1).reshape(-1, 2))

        # distinct kicked elements (one winner per element in this chunk; thermal: the
        # earliest kick, from which the element is decided afresh)
        if thermal:
            owner = owner.at[tgt].set(k3, mode="drop").at[tgt].min(ids, mode="drop")
        else:
            owner = owner.at[tgt].set(ids, mode="drop")
        win = (tgt < s) & (owner[tsafe] == ids)
        trow = tsafe // m
        lt = l_rel[tsafe]
        thr_t = _at(st.thr, tsafe)                # outsiders' thresholds: untouched in a step
        tyt = jnp.repeat(ty, 3)
        if thermal:
            # a kicked outsider joins W if its clock is within the hazard bound over the
            # rest of the horizon at its new strain; else that bound is spent from its clock
            l_far = jnp.abs(lt + gref32[trow]) + st.margin.astype(jnp.float32)[trow]
            rest_h = jnp.maximum(st.t_left.astype(jnp.float32) - tyt, 0.0)
            bound = rest_h / tau0 * jnp.exp(law.log_rate(l_far, thr_t))
            near = clock[tsafe] <= bound
            clock = clock.at[jnp.where(win & ~member & ~near, tgt, s)].add(-bound, mode="drop")
        else:
            # outsiders kicked to within the margin of threshold join W
            near = (thr_t - jnp.abs(lt + gref32[trow])) < st.margin.astype(jnp.float32)[trow] + 1e-6
        new = win & ~member & near
        rank = _ranks(new) - 1
        npos = jnp.where(new, wlen + rank, wl.shape[0])
        wi = wi.at[npos].set(tgt, mode="drop")
        wl = wl.at[npos].set(lt, mode="drop")
        wc = wc.at[npos].set(clock[tsafe], mode="drop")  # athermal: outsiders' clocks untouched in a step
        if thermal:
            wq = wq.at[npos].set(0.0, mode="drop")
        wthr = _put(wthr, npos, thr_t)
        slot = slot.at[jnp.where(new, tgt, s)].set(npos, mode="drop")
        wlen = wlen + jnp.sum(new, dtype=jnp.int32)
        tslot = jnp.where(new, npos, tslot)

        # cascade: each kicked W element's clock re-accounted over [t_y, h]
        ev = win & (tslot >= 0)
        tp = jnp.where(ev, tslot, 0)
        rest = h32 - tyt
        xe = wl[tp] + ge32[trow]
        xn = xe - gd32[trow] * rest               # just after the kick
        xo = xn - kick                            # where it would have been unkicked
        lc = _at(wthr, tp)
        if thermal:
            # a kicked element's clock restarts at the kick: fresh for W members (their
            # old clocks, conditioned by the bound of the unkicked path, would not do);
            # a joining outsider's was decided against the new bound just above.  A
            # member already queued to yield in this step keeps its yield.
            # A member queued to yield after the kick has that yield cancelled (its queue
            # entry no longer matches wq) and is decided afresh.  Left as they are: one
            # queued to yield before the kick, and one reborn after it (wq: its birth).
            fresh_k = jax.random.exponential(jax.random.fold_in(k_c, 2), (k3,), jnp.float32)
            ck = jax.lax.optimization_barrier(wc[tp])
            stay = ~new & (((ck >= 0.5 * BIG) & (wq[tp] <= tyt)) | ((ck < 0.5 * BIG) & (wq[tp] > tyt)))
            ev = ev & ~stay
            ck = jnp.where(new, ck, fresh_k)
        else:
            ck = jax.lax.optimization_barrier(wc[tp]) + hazard(xo, xo + gd32[trow] * rest, rest, lc) / tau0
        left = ck - hazard(xn, xe, rest, lc) / tau0
        cy = ev & (left <= 0)
        if thermal:
            t_new = jnp.minimum(tyt + hit(xn, xe, rest, lc, ck * tau0), h32)
        else:
            t_new = jnp.minimum(tyt + _entry_time(xn, xe, rest, lc) + ck * tau0, h32)
        wc = wc.at[jnp.where(ev, tp, wl.shape[0])].set(jnp.where(cy, BIG, left), mode="drop")
        if thermal:
            # decided not to yield: wq becomes the kick's instant, not the cancelled yield's
            # (keeping the cancelled instant would make a later kick in the step skip the element)
            wq = wq.at[jnp.where(ev, tp, wl.shape[0])].set(jnp.where(cy, t_new, tyt), mode="drop")
        if thermal:  # the second queue, its dead entries removed when they are the most
            cpos, cty = _append(clen, cy, (cpos, tp), (cty, t_new))
            clen, clive = clen + jnp.sum(cy, dtype=jnp.int32), clive + jnp.sum(cy, dtype=jnp.int32)
            over = over | (clen > cap)
            cpos, cty, clen, _ = jax.lax.while_loop(
                lambda q: q[-1], lambda q: (*_compact(q[0], q[1], q[2], sizes), False),
                (cpos, cty, clen, clen > 2 * clive + 4 * chunk))
        else:
            qpos, qty = _append(qlen, cy, (qpos, tp), (qty, t_new))
            qlen = qlen + jnp.sum(cy, dtype=jnp.int32)
        return (done, qlen, l_rel, clock, slot, owner, wi, wl, wc, wlen, qpos, qty,
                jumps, key, wthr, wq, cpos, cty, clen, clive, over, it + 1)

    key, sub = _rng.split(st.key)
    c = jax.lax.while_loop(q_cond, q_body, (
        jnp.zeros((), jnp.int32), qlen, st.l_rel, st.clock, st.slot, st.owner, st.wi, st.wl, wc,
        st.wlen, qpos, qty, jnp.zeros((n, 2)), sub, st.wthr, wq, st.cpos, st.cty,
        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.array(False), jnp.zeros((), jnp.int32)))
    (head, qlen, l_rel, clock, slot, owner, wi, wl, wc, wlen, qpos, qty, jumps, _, wthr, wq,
     cpos, cty, _, clive, over, _) = c
    st = _finish(p, st, h, m, predict, g_end, l_rel, clock, slot, owner, wi, wl, wc, wlen, qpos, qty,
                 jumps, key, wthr, wq, cpos, cty)
    return st, (head >= qlen) & (clive == 0) & ~over


QUEUES = ("auto", "native", "xla")


def resolve_queue(queue):
    """Whether a thermal run uses the native queue, for the option ``queue`` (see solve)."""
    from . import _native

    if queue not in QUEUES:
        raise ValueError(f"queue must be one of {', '.join(QUEUES)}, got {queue!r}")
    if queue == "native" and not _native.available():
        raise ValueError(f"queue='native' is unavailable here: {_native.why_unavailable()}")
    return queue == "native" or (queue == "auto" and _native.available())


def _finish(p, st, h, m, predict, g_end, l_rel, clock, slot, owner, wi, wl, wc, wlen, qpos, qty,
            jumps, key, wthr, wq, cpos, cty):
    """The state after a step's phase 2 (jumps (n, 2): each streamline's stress-jump strain,
    plain and decayed to the step end)."""
    jump, jump_w = jumps[:, 0], jumps[:, 1]
    scale = p.G / m
    jrate, jpred = st.jrate, st.jpred
    if predict > 0:  # the jump rate predicted for the next step: an average over steps
        jpred = h * jrate
        jrate = (1.0 - predict) * jrate + predict * (scale * jump) / h
    return FastState(l_rel, clock, slot, owner, wi, wl, wc, wlen, st.margin, g_end, st.gref,
                     st.lsum + jump, qpos, qty, h, scale * jump, scale * jump_w, key, st.thr, wthr,
                     st.t_left - h, wq, jrate, jpred, cpos, cty)


def _native_phase2(p, law, st, h, m, predict, g_end, ge32, gd32, gref32, decay_rate, wc, wq, qpos, qty, qlen):
    """Phase 2 of a thermal step by the native queue (one yield at a time in exact time
    order, so no chunk cut and no second queue): the same physics as the chunked loop."""
    from . import _native

    key, sub = _rng.split(st.key)
    l_rel, clock, slot, wi, wl, wc, wq, wthr, wlen, jumps, stats = _native.thermal_queue(
        st.l_rel, st.clock, st.slot, st.wi, st.wl, wc, wq, st.wthr, st.wlen, st.thr, qpos, qty, qlen,
        ge32, gd32, gref32, st.margin, h, p.tau0, law.x, law.k, law.xg, p.w, decay_rate,
        st.t_left, sub)
    st = _finish(p, st, h, m, predict, g_end, l_rel, clock, slot, st.owner, wi, wl, wc, wlen, qpos, qty,
                 jumps, key, wthr, wq, st.cpos, st.cty)
    return st, stats[0] == 0


def solve(p, law, key, strain, n, m, homogeneous, *, h_max=10.0, dl_max=2.5e-3, lag_max=None,
          block=1024, chunk=256, w_target=None, margin_steps=8, max_steps=2_000_000, predict=0.0,
          queue="xla"):
    """One run of the fast method; (Sigma, B) saved at the strains ``strain`` (uniform
    from 0; repeats of the last value are padding and take no steps).
    predict (0 <= predict < 1; 0: off): the rates of a step include its stress jumps,
    predicted as h times a running average of the jump rate (weight ``predict`` for the
    last step); lag_max then bounds the prediction's error instead of the jumps.
    queue (thermal laws): "xla" (the chunked loop, this function's default), "native"
    (the C++ queue, :mod:`jaxyield._native`; SGR ageing's default where it builds, with a
    smaller lag_max: jaxyield.sgr.fast_config) or "auto" (native where it is available).
    Returns (stress, banding, n_steps, n_rebuilds, status code)."""
    native = resolve_queue(queue) if law.thermal else False
    s = n * m
    pad = max(block, 3 * chunk)
    w_target = min(s, max(2 * block, s // 256)) if w_target is None else w_target
    lag_max = dl_max if lag_max is None else lag_max
    # margins: margin_steps steps of each streamline's own advection (a rebuild lasts at
    # least that long), and never below a tenth of the fastest one's
    dt_save = (strain[1] - strain[0]) / p.gdot
    st0 = init(p, law, key, n, m, pad=pad)

    def natural(st):
        # largest h whose implicit rates move no streamline more than dl_max:
        # |h (gdot + d_n/(eta + G h))| <= dl_max, d_n = mean(sigma) - sigma_n, solved
        # exactly per streamline (quadratics in h), plus the stress-jump (lag) limit
        sig = p.G * (st.lsum / m + st.gamma)
        if predict > 0:
            sig = sig + st.h_prev * st.jrate
        d = jnp.zeros_like(sig) if homogeneous else jnp.mean(sig) - sig
        a = p.G * p.gdot
        c = dl_max * p.eta
        b = p.gdot * p.eta + d - p.G * dl_max
        h_fwd = 2.0 * c / (b + jnp.sqrt(b * b + 4.0 * a * c))
        bb = p.gdot * p.eta + d + p.G * dl_max
        disc = bb * bb - 4.0 * a * c
        h_bwd = jnp.where((bb < 0) & (disc > 0), 2.0 * c / (-bb + jnp.sqrt(jnp.maximum(disc, 0.0))), jnp.inf)
        h = jnp.minimum(h_max * p.tau0, jnp.min(jnp.minimum(h_fwd, h_bwd)))
        miss = st.jump - st.jpred if predict > 0 else st.jump
        lag = jnp.max(jnp.abs(miss - jnp.mean(miss))) / p.G
        h_act = jnp.where(lag > 0, st.h_prev * lag_max / jnp.maximum(lag, 1e-300), jnp.inf)
        return jnp.minimum(h, jnp.where(st.h_prev > 0, jnp.minimum(2.0 * st.h_prev, h_act), h))

    def one_step(c):
        st, t, ok, count, nreb, t_end = c
        h_nat = natural(st)
        k = jnp.ceil((t_end - t) / h_nat * (1 - 1e-9))
        h = (t_end - t) / jnp.maximum(k, 1.0)     # equal steps that land on the save time
        gd = _rates(p, st, m, homogeneous, h, predict > 0)
        need = jnp.any(jnp.abs(st.gamma + gd * h - st.gref) >= st.margin) | (h > st.t_left)
        adv = jnp.abs(gd) * h
        m_floor = margin_steps * jnp.maximum(adv, 0.1 * jnp.max(adv))
        st, _ = jax.lax.while_loop(
            lambda q: q[1],
            lambda q: (rebuild(p, q[0], m, w_target, m_floor, block=block, law=law, t_h=margin_steps * h), False),
            (st, need))
        st, ok_i = step(p, law, st, h, m, homogeneous, block=block, chunk=chunk, predict=predict, native=native)
        return st, t + h, ok & ok_i, count + 1, nreb + need, t_end

    def save(c, k):
        st, t, ok, count, nreb = c
        t_end = jnp.where(strain[k + 1] > strain[k], (k + 1) * dt_save, t)
        st, t, ok, count, nreb, _ = jax.lax.while_loop(
            lambda c: (c[1] < c[5] * (1 - 1e-12)) & (c[3] < max_steps), one_step,
            (st, t, ok, count, nreb, t_end))
        return (st, t, ok, count, nreb), readout(p, st, m, homogeneous, predict > 0)

    z = jnp.zeros((), jnp.int32)
    init_c = (st0, jnp.zeros(()), jnp.array(True), z, z)
    (st, _, ok, count, nreb), (stress, banding) = jax.lax.scan(save, init_c, jnp.arange(strain.shape[0] - 1))
    s0, _ = readout(p, st0, m, homogeneous)
    # B at the start is not banding: the random stress differences of the initial state
    # relax within eta/G; the first saved value is repeated there
    status = jnp.where(count >= max_steps, jnp.int32(Status.MAX_STEPS),
                       jnp.where(ok, jnp.int32(Status.OK), jnp.int32(Status.QUEUE_OVERFLOW)))
    return (jnp.concatenate([s0[None], stress]), jnp.concatenate([banding[:1], banding]),
            count, nreb, status)
