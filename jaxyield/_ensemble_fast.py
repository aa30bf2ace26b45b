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
``queue="native"`` (the models' default where it can run, DEFAULT_QUEUE) a thermal step's
queue runs instead in :mod:`jaxyield._native`: one yield at a time in exact time order from
a binary heap, the same physics, its own random streams, about 3x cheaper a yield.  An
athermal step runs there whole (phase 1 and the queue, one yield at a time in queue order:
the chunked loop's rule with chunks of one).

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
from ._fast_lists import (_append, _blocks, _compact, _compact_words, _earliest, _merge_heads,  # noqa: F401
                          _pack, _prefix_sum, _ranks, _row_counts, _sort_window, _window_sizes)
from ._fast_state import BIG, FastState, _block, _put, _rates, init, readout  # noqa: F401
from ._fast_step import step
from .results import Status

# (the stepper's pieces are importable from here: tests exercise them one by one)


def rebuild(p, st, m, w_target, m_floor, m_ceil=0.1, block=1024, fold_at=0.25, law=None, t_h=None, native=False):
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
    conditions them, are redrawn at write-back (the process is memoryless).

    native (athermal laws): the write-back, the fold and the passes over the elements, and
    the new list's gather, by :mod:`jaxyield._native` (the margins still chosen here): the
    same list to the bit, the fold's float64 sums within rounding (docs/design.md: cost)."""
    n = st.gamma.shape[0]
    s = n * m
    thermal = law is not None and law.thermal
    native = native and not thermal
    key, k_wb = _rng.split(st.key)
    if native:
        from . import _native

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

    if native:  # the write-back, then the fold (where due) in the pass that finds the list
        l_rel, clock, slot, thr = _native.write_back(st.l_rel, st.clock, st.slot, st.thr, st.wi, st.wl, st.wc,
                                                     st.wthr, st.wlen)
        need = jnp.max(jnp.abs(st.gamma)) > fold_at
        gf32 = jnp.where(need, st.gamma, 0.0).astype(jnp.float32)
        d = gf32.astype(jnp.float64)
        gamma = st.gamma - d
        g32 = gamma.astype(jnp.float32)
        l_rel, lsum_f, counts, cand, ncand = _native.near_scan(l_rel, thr, gf32, need, g32, m_ceil)
        margin = _margins(counts / m_ceil, jnp.broadcast_to(jnp.minimum(m_floor, m_ceil), (n,)), m_ceil, w_target)
        slot, wi, wl, wc, wthr, wlen = _native.near_fill(slot, st.wi, st.wl, st.wc, st.wthr, l_rel, clock, thr,
                                                         cand, ncand, g32, margin.astype(jnp.float32))
        return eqx.tree_at(
            lambda t: (t.l_rel, t.clock, t.slot, t.wi, t.wl, t.wc, t.wlen, t.margin, t.gamma, t.gref, t.lsum,
                       t.thr, t.wthr),
            st, (l_rel, clock, slot, wi, wl, wc, wlen, margin, gamma, gamma, jnp.where(need, lsum_f, st.lsum),
                 thr, wthr))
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
        margin = _margins(_row_counts(dist(l_rel) < m_ceil) / m_ceil, m_floor, m_ceil, w_target)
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


def _margins(rho, m_floor, m_ceil, w_target):
    """Each streamline's margin: m_floor widened towards m_ceil, in proportion, while the
    list stays below about w_target elements (rho: elements per unit distance to threshold
    within m_ceil, taken locally flat)."""
    grow = jnp.maximum(w_target / jnp.maximum(jnp.sum(rho * m_floor), 1.0), 1.0)
    return jnp.clip(m_floor * grow, m_floor, m_ceil)


QUEUES = ("auto", "native", "xla")
# the fast method's yield queue unless one is given: the native kernel where it can run
# (jaxyield._native: installed, on the CPU), else the XLA loop; one law, one set of step
# settings, other random streams
DEFAULT_QUEUE = "auto"


def queue_that_runs(queue):
    """The yield queue that runs here for the option ``queue`` (None: DEFAULT_QUEUE):
    "native" or "xla"."""
    return "native" if resolve_queue(DEFAULT_QUEUE if queue is None else queue) else "xla"


def resolve_queue(queue):
    """Whether a run uses the native queue, for the option ``queue`` (see solve)."""
    from . import _native

    if queue not in QUEUES:
        raise ValueError(f"queue must be one of {', '.join(QUEUES)}, got {queue!r}")
    if queue == "native" and not _native.available():
        raise ValueError(f"queue='native' is unavailable here: {_native.why_unavailable()}")
    return queue == "native" or (queue == "auto" and _native.available())


def solve(p, law, key, strain, n, m, homogeneous, *, h_max=10.0, dl_max=2.5e-3, lag_max=None,
          block=1024, chunk=256, w_target=None, margin_steps=8, max_steps=2_000_000, predict=0.0,
          queue="xla"):
    """One run of the fast method; (Sigma, B) saved at the strains ``strain`` (uniform
    from 0; repeats of the last value are padding and take no steps).
    predict (0 <= predict < 1; 0: off): the rates of a step include its stress jumps,
    predicted as h times a running average of the jump rate (weight ``predict`` for the
    last step); lag_max then bounds the prediction's error instead of the jumps.
    queue: "xla" (the chunked loop, this function's default), "native" (the C++ queue of
    :mod:`jaxyield._native`, on the CPU, for thermal laws and athermal ones with a
    ``native_rebirth`` rule; the models' default where it can run, DEFAULT_QUEUE) or
    "auto" (native where it is available).
    Returns (stress, banding, n_steps, n_rebuilds, status code)."""
    if law.thermal or law.native_rebirth is not None:
        native = resolve_queue(queue)
    elif queue == "native":
        raise ValueError(f"queue='native' does not apply to {type(law).__name__} (no native rebirth rule)")
    else:
        native = False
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
            lambda q: (rebuild(p, q[0], m, w_target, m_floor, block=block, law=law, t_h=margin_steps * h,
                               native=native), False),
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
