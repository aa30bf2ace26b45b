"""One step of the fast stepper (see :mod:`jaxyield._ensemble_fast`): phase 1 (every
watch-list element along its unkicked path), then phase 2, the yield queue in chunks, each
chunk in named phases (take, rebirth, kick, cascade) over one carry, or the native queue."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _rng
from ._flow import kick_rows, kick_sizes
from ._fast_hazards import _above_time, _entry_time, _thermal_hazard, _thermal_hit
from ._fast_lists import (_append, _blocks, _compact, _earliest, _from_key, _ladder, _merge_heads, _ranks,
                          _sort_key, _sort_window, _window_sizes)
from ._fast_state import BIG, _at, _block, _put, _rates


# The carry of a step's phase 2: the queue head and length, the element arrays and watch
# list it updates (as in FastState), the main queue, the stress jumps it accumulates (n, 2),
# its key, the second queue (thermal: its length and live entries), an overflow flag and
# the chunk count.
_Queue = NamedTuple("_Queue", [(name, jax.Array) for name in (
    "head", "qlen", "l_rel", "clock", "slot", "owner", "wi", "wl", "wc", "wlen", "qpos", "qty", "jumps", "key",
    "wthr", "wq", "cpos", "cty", "clen", "clive", "over", "it")])


class _Chunk(NamedTuple):
    """One chunk of yields: W positions, instants in the step, which are real, the kicked
    columns (chunk, 3) and the key of its fresh draws."""

    wp: jax.Array
    ty: jax.Array
    yes: jax.Array
    cols: jax.Array
    k_c: jax.Array


class _Kicked(NamedTuple):
    """A chunk's kicked elements (3 a yield): the one winner per element, its W slot (-1
    outside), whether it joined W, its streamline, the kick's instant and size."""

    win: jax.Array
    tslot: jax.Array
    new: jax.Array
    trow: jax.Array
    tyt: jax.Array
    kick: jax.Array


def step(p, law, st, h, m, homogeneous, *, block, chunk, predict=0.0, native=False):
    """Advance the state by h [tau0] (see the module docstring).  Returns (state, ok).
    native: phase 2 by the C++ queue of :mod:`jaxyield._native` (thermal laws, and
    athermal laws whose rebirth it knows: ``law.native_rebirth``)."""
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

    if native and not thermal:  # both phases in the kernel
        return _native_athermal(p, law, st, h, m, predict, g_end, ge32, gd32, gref32, decay_rate)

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

    def q_cond(q):
        return ((q.head < q.qlen) | (q.clive > 0)) & (q.it < max_chunks)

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

    def take(q):
        """The chunk's yields: the next ``chunk`` queue entries (thermal: merged in time
        order with the second queue's earliest, and cut before the first entry kicked by
        an earlier one).  Returns (q, the chunk, the new queue head)."""
        key, k_c, k_t = _rng.split(q.key, 3)
        k_c, k_t = _rng.key(k_c), _rng.key(k_t)
        qpos, qty, head, qlen, cpos, cty, clen, clive, over = (
            q.qpos, q.qty, q.head, q.qlen, q.cpos, q.cty, q.clen, q.clive, q.over)
        owner = q.owner
        if thermal:
            # the second queue's entries no later than the main queue's chunk-th (all of
            # them once it has fewer); more than a chunk of them: merged into it first
            last = head + chunk - 1
            tau = jnp.where(last < qlen, qty[jnp.minimum(last, cap - 1)], jnp.inf)
            idx, many = _earliest(cty, clen, tau, chunk, sizes)
            qpos, qty, head, qlen, cpos, cty, clen, clive, over, _ = jax.lax.while_loop(
                lambda c: c[-1], to_main, (qpos, qty, head, qlen, cpos, cty, clen, clive, over, many > chunk))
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
            yes = yes & (q.wc[wp] >= 0.5 * BIG) & (q.wq[wp] == ty)
            wp, ty = jnp.where(yes, wp, 0), jnp.where(yes, ty, 0.0)
            # process only the prefix of the chunk in which no entry is kicked by an earlier
            # one: a kick must reach a member before its own (later) yield, which the kick
            # then cancels and decides afresh (a W member's clock is conditioned by the
            # list's bound, so only the clock drawn fresh at the kick is unbiased)
            row0 = jnp.minimum(q.wi[wp], s - 1) // m
            tgt0 = jnp.where(yes[:, None], kick_rows(row0, n) * m + cols, s).astype(jnp.int32).ravel()
            own = jnp.where(yes, q.wi[wp], s)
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
        q = q._replace(key=key, qpos=qpos, qty=qty, head=head, qlen=qlen, cpos=cpos, cty=cty, clen=clen,
                       clive=clive, over=over, owner=owner)
        return q, _Chunk(wp, ty, yes, cols, k_c), done

    def rebirth(q, y):
        """The chunk's yielding elements release their strain and are reborn at their
        instant (a fresh clock, a fresh threshold; thermal: queued again if they yield
        before the step ends).  Returns (q, their streamlines, the strain released)."""
        wl, wc, wq, wthr, cpos, cty, clen, clive = q.wl, q.wc, q.wq, q.wthr, q.cpos, q.cty, q.clen, q.clive
        row = jnp.minimum(q.wi[y.wp], s - 1) // m
        after = gd32[row] * (h32 - y.ty)          # reborn at t_y, advected to the step end
        l_y = jnp.where(y.yes, wl[y.wp] + ge32[row] - after, 0.0)  # strain released
        l_y = jax.lax.optimization_barrier(l_y)   # read before wl is written (see phase 1)
        drop = jnp.where(y.yes, y.wp, wl.shape[0])
        wl = wl.at[drop].set(after - ge32[row], mode="drop")
        fresh = jax.random.exponential(y.k_c, (chunk,), jnp.float32)
        if wthr.ndim:  # a fresh threshold for each reborn element
            e_new = law.reborn(jax.random.fold_in(y.k_c, 1), row)
            wthr = wthr.at[drop].set(e_new, mode="drop")
        if thermal:
            # a reborn element (l = 0 at t_y) may yield again before the step ends
            rest_r = h32 - y.ty
            left_r = fresh - hazard(jnp.zeros_like(after), after, rest_r, e_new) / tau0
            ry = y.yes & (left_r <= 0)
            t_r = jnp.minimum(y.ty + hit(jnp.zeros_like(after), after, rest_r, e_new, fresh * tau0), h32)
            wc = wc.at[drop].set(jnp.where(ry, BIG, left_r), mode="drop")
            wq = wq.at[drop].set(jnp.where(ry, t_r, y.ty), mode="drop")
            cpos, cty = _append(clen, ry, (cpos, y.wp), (cty, t_r))
            clen, clive = clen + jnp.sum(ry, dtype=jnp.int32), clive + jnp.sum(ry, dtype=jnp.int32)
        else:
            wc = wc.at[drop].set(fresh, mode="drop")
        q = q._replace(wl=wl, wc=wc, wq=wq, wthr=wthr, cpos=cpos, cty=cty, clen=clen, clive=clive)
        return q, row, l_y

    def kick(q, y, row, l_y):
        """The yields' kicks to three random elements of the neighbouring streamlines: W
        members' strains and every streamline's stress jumps updated, kicked outsiders near
        enough to yield joined to W.  Returns (q, the kicked elements)."""
        l_rel, clock, slot, owner, wi, wl, wc, wlen, wthr, wq = (
            q.l_rel, q.clock, q.slot, q.owner, q.wi, q.wl, q.wc, q.wlen, q.wthr, q.wq)
        decay = jnp.exp(-decay_rate * (h32 - y.ty))
        rows = kick_rows(row, n)
        kick = kick_sizes(p.w.astype(jnp.float32), l_y).ravel()
        tgt = jnp.where(y.yes[:, None], rows * m + y.cols, s).astype(jnp.int32).ravel()
        tsafe = jnp.minimum(tgt, s - 1)
        tslot = jax.lax.optimization_barrier(jnp.where(tgt < s, slot[tsafe], -1))
        member = tslot >= 0
        wl = wl.at[jnp.where(member, tslot, wl.shape[0])].add(kick, mode="drop")
        l_rel = l_rel.at[jnp.where(member, s, tgt)].add(kick, mode="drop")
        dl_rows = jnp.concatenate([-l_y[:, None], kick.reshape(chunk, 3)], axis=1).astype(jnp.float64)
        all_rows = jnp.concatenate([row[:, None], rows], axis=1).ravel()
        # each streamline's stress jumps, plain and decayed to the step end, in one scatter
        jumps = q.jumps.at[all_rows].add(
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
        tyt = jnp.repeat(y.ty, 3)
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
        q = q._replace(l_rel=l_rel, clock=clock, slot=slot, owner=owner, wi=wi, wl=wl, wc=wc, wlen=wlen,
                       wthr=wthr, wq=wq, jumps=jumps)
        return q, _Kicked(win, tslot, new, trow, tyt, kick)

    def cascade(q, y, kd):
        """Each kicked W element's clock re-accounted over [t_y, h] from just after its
        kick; those that now yield in the step are queued."""
        wc, wq, cpos, cty, clen, clive, over, qpos, qty, qlen = (
            q.wc, q.wq, q.cpos, q.cty, q.clen, q.clive, q.over, q.qpos, q.qty, q.qlen)
        ev = kd.win & (kd.tslot >= 0)
        tp = jnp.where(ev, kd.tslot, 0)
        rest = h32 - kd.tyt
        xe = q.wl[tp] + ge32[kd.trow]
        xn = xe - gd32[kd.trow] * rest            # just after the kick
        xo = xn - kd.kick                         # where it would have been unkicked
        lc = _at(q.wthr, tp)
        if thermal:
            # a kicked element's clock restarts at the kick: fresh for W members (their
            # old clocks, conditioned by the bound of the unkicked path, would not do);
            # a joining outsider's was decided against the new bound just above.  A
            # member already queued to yield in this step keeps its yield.
            # A member queued to yield after the kick has that yield cancelled (its queue
            # entry no longer matches wq) and is decided afresh.  Left as they are: one
            # queued to yield before the kick, and one reborn after it (wq: its birth).
            fresh_k = jax.random.exponential(jax.random.fold_in(y.k_c, 2), (k3,), jnp.float32)
            ck = jax.lax.optimization_barrier(wc[tp])
            stay = ~kd.new & (((ck >= 0.5 * BIG) & (wq[tp] <= kd.tyt)) | ((ck < 0.5 * BIG) & (wq[tp] > kd.tyt)))
            ev = ev & ~stay
            ck = jnp.where(kd.new, ck, fresh_k)
        else:
            ck = jax.lax.optimization_barrier(wc[tp]) + hazard(xo, xo + gd32[kd.trow] * rest, rest, lc) / tau0
        left = ck - hazard(xn, xe, rest, lc) / tau0
        cy = ev & (left <= 0)
        if thermal:
            t_new = jnp.minimum(kd.tyt + hit(xn, xe, rest, lc, ck * tau0), h32)
        else:
            t_new = jnp.minimum(kd.tyt + _entry_time(xn, xe, rest, lc) + ck * tau0, h32)
        wc = wc.at[jnp.where(ev, tp, q.wl.shape[0])].set(jnp.where(cy, BIG, left), mode="drop")
        if thermal:
            # decided not to yield: wq becomes the kick's instant, not the cancelled yield's
            # (keeping the cancelled instant would make a later kick in the step skip the element)
            wq = wq.at[jnp.where(ev, tp, q.wl.shape[0])].set(jnp.where(cy, t_new, kd.tyt), mode="drop")
        if thermal:  # the second queue, its dead entries removed when they are the most
            cpos, cty = _append(clen, cy, (cpos, tp), (cty, t_new))
            clen, clive = clen + jnp.sum(cy, dtype=jnp.int32), clive + jnp.sum(cy, dtype=jnp.int32)
            over = over | (clen > cap)
            cpos, cty, clen, _ = jax.lax.while_loop(
                lambda c: c[-1], lambda c: (*_compact(c[0], c[1], c[2], sizes), False),
                (cpos, cty, clen, clen > 2 * clive + 4 * chunk))
        else:
            qpos, qty = _append(qlen, cy, (qpos, tp), (qty, t_new))
            qlen = qlen + jnp.sum(cy, dtype=jnp.int32)
        return q._replace(wc=wc, wq=wq, cpos=cpos, cty=cty, clen=clen, clive=clive, over=over, qpos=qpos,
                          qty=qty, qlen=qlen)

    def q_body(q):
        q, y, done = take(q)
        q, row, l_y = rebirth(q, y)
        q, kicked = kick(q, y, row, l_y)
        q = cascade(q, y, kicked)
        return q._replace(head=done, it=q.it + 1)

    key, sub = _rng.split(st.key)
    z = jnp.zeros((), jnp.int32)
    q = jax.lax.while_loop(q_cond, q_body, _Queue(
        head=z, qlen=qlen, l_rel=st.l_rel, clock=st.clock, slot=st.slot, owner=st.owner, wi=st.wi, wl=st.wl,
        wc=wc, wlen=st.wlen, qpos=qpos, qty=qty, jumps=jnp.zeros((n, 2)), key=sub, wthr=st.wthr, wq=wq,
        cpos=st.cpos, cty=st.cty, clen=z, clive=z, over=jnp.array(False), it=z))
    st = _finish(p, st, h, m, predict, g_end, q.jumps, key, l_rel=q.l_rel, clock=q.clock, slot=q.slot,
                 owner=q.owner, wi=q.wi, wl=q.wl, wc=q.wc, wlen=q.wlen, qpos=q.qpos, qty=q.qty, wthr=q.wthr,
                 wq=q.wq, cpos=q.cpos, cty=q.cty)
    return st, (q.head >= q.qlen) & (q.clive == 0) & ~q.over


def _finish(p, st, h, m, predict, g_end, jumps, key, **arrays):
    """The state after a step's phase 2: the element arrays, watch list and queues it
    updated (``arrays``, by field name), and from jumps (n, 2), each streamline's
    stress-jump strain plain and decayed to the step end, the strains, stress jumps and
    predicted jump rates."""
    jump, jump_w = jumps[:, 0], jumps[:, 1]
    scale = p.G / m
    jrate, jpred = st.jrate, st.jpred
    if predict > 0:  # the jump rate predicted for the next step: an average over steps
        jpred = h * jrate
        jrate = (1.0 - predict) * jrate + predict * (scale * jump) / h
    return dataclasses.replace(st, **arrays, gamma=g_end, lsum=st.lsum + jump, h_prev=h, jump=scale * jump,
                               jump_w=scale * jump_w, key=key, t_left=st.t_left - h, jrate=jrate, jpred=jpred)


def _native_phase2(p, law, st, h, m, predict, g_end, ge32, gd32, gref32, decay_rate, wc, wq, qpos, qty, qlen):
    """Phase 2 of a thermal step by the native queue (one yield at a time in exact time
    order, so no chunk cut and no second queue): the same physics as the chunked loop."""
    from . import _native

    key, sub = _rng.split(st.key)
    l_rel, clock, slot, wi, wl, wc, wq, wthr, wlen, jumps, stats = _native.thermal_queue(
        st.l_rel, st.clock, st.slot, st.wi, st.wl, wc, wq, st.wthr, st.wlen, st.thr, qpos, qty, qlen,
        ge32, gd32, gref32, st.margin, h, p.tau0, law.x, law.k, law.xg, p.w, decay_rate,
        st.t_left, sub)
    st = _finish(p, st, h, m, predict, g_end, jumps, key, l_rel=l_rel, clock=clock, slot=slot, wi=wi, wl=wl,
                 wc=wc, wlen=wlen, qpos=qpos, qty=qty, wthr=wthr, wq=wq)
    return st, stats[0] == 0


def _native_athermal(p, law, st, h, m, predict, g_end, ge32, gd32, gref32, decay_rate):
    """Phases 1 and 2 of an athermal step by the native queue (one yield at a time in
    queue order: the chunked loop's rule with chunks of one)."""
    from . import _native

    k, xg = law.native_rebirth
    key, sub = _rng.split(st.key)
    l_rel, slot, wi, wl, wc, wthr, wlen, jumps, stats = _native.athermal_queue(
        st.l_rel, st.clock, st.slot, st.wi, st.wl, st.wc, st.wthr, st.wlen, st.thr,
        ge32, gd32, gref32, st.margin, h, p.tau0, p.w, decay_rate, k, xg, sub)
    st = _finish(p, st, h, m, predict, g_end, jumps, key, l_rel=l_rel, slot=slot, wi=wi, wl=wl, wc=wc,
                 wlen=wlen, wthr=wthr)
    return st, stats[0] == 0
