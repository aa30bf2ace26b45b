"""The streamline-ensemble core shared by the EPM and SGR (athermal, x = 0).

N streamlines x M elements, periodic in y.  Element strains l are advected by their
streamline's rate, l' = gdot_n; above its threshold |l| > l_th an element yields at rate
1/tau0 and restarts from l = 0.  After a yield of size l on streamline n, one randomly
chosen element on each of n-1, n, n+1 changes by w l (-1, +2, -1).  Force balance:
sigma_n = G <l>_n, gdot_n = gdot + (mean(sigma) - sigma_n)/eta, Sigma = mean(sigma) + eta gdot.

What the two models do differently is a :class:`YieldLaw`: how elements start (the EPM:
l ~ N(0, ltilde^2); SGR: l = 0 and trap depths E from the preparation protocol), their
thresholds (the EPM: one l_c = sqrt(2E/G) for all; SGR at x = 0: sqrt(2E/k) per element)
and what a reborn element draws (SGR: a fresh E from rho(E)).  Everything else is here, or
in :mod:`jaxyield._ensemble_fast` (our active-set stepper): the relative-strain layout, the
clocks, compaction, the yield queue, the kicks, the readout, and the paper's stepper.

State layout.  Elements store l relative to their streamline's accumulated strain,
l = l_rel + Gamma_n, so advection touches N numbers, not N*M; the streamline sums of l_rel
are kept in float64 and updated by each yield and kick, so sigma_n costs nothing to read.
l_rel and per-element thresholds are float32; Gamma_n and the sums are float64.

The paper's scheme: fixed Dt, explicit force balance, each element above threshold yields
in a step with probability p = Dt/tau0, independently each step.  Drawing those Bernoulli
trials in advance is the same process: every element carries a clock, the number of
above-threshold steps it will survive, K ~ Geometric(p), drawn at the start and at each
rebirth; a step decrements the clocks of the elements above threshold and yields those
that reach zero.  So random numbers are drawn per yield, and yields are processed in
compacted chunks: a step costs one pass over the elements plus work ~ the yields.
Stability: the explicit force balance multiplies the streamline stress differences by
(1 - G Dt/eta) each step, unstable for G Dt/eta >= 2 (refused by
:func:`check_paper_stability`).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp


from . import _ensemble_fast
from . import _validate as V
from . import observables as obs
from ._flow import force_balance, kick_rows, kick_sizes, total_stress
from .results import Status, make_curves


# --------------------------------------------------------------------------- yield laws

class YieldLaw(eqx.Module):
    """How elements start, where they yield and what a reborn element draws.

    ``start(key, n, m) -> (l0, thr)``: l0 (n*m,) float32 initial strains (flat, index
    n*M + j); thr: a float32 scalar (one threshold for all) or (n*m,) per element.
    ``reborn(key, rows) -> thr`` (only for per-element laws): thresholds (k,) float32 of
    elements reborn on streamlines ``rows`` (k,).

    A thermal law (``thermal = True``, SGR at x > 0) stores trap depths in place of the
    thresholds and gives every element a hazard, ``hazard(l, thr, dt)``: the integrated
    yield hazard of a step dt at strain l (-log(1 - r dt) for the paper's per-step yield
    probability r dt); the paper's stepper then runs float64 Exp(1) clocks on it."""

    thermal = False
    # the rebirth rule of an athermal law in the native queue's terms, (k, xg): a reborn
    # element's threshold is sqrt(2 xg Exp(1) / k) (per-element laws), or none is drawn
    # (uniform laws); None: a rule the native queue does not know (the XLA queue runs)
    native_rebirth = None

    def start(self, key, n, m):
        raise NotImplementedError(f"{type(self).__name__} must define start(key, n, m) (the interface)")

    def reborn(self, key, rows):
        raise NotImplementedError(f"{type(self).__name__} has uniform thresholds: no rebirth draw (the interface)")


class GaussianStart(YieldLaw):
    """The EPM's law: l ~ N(0, ltilde^2) at the start, one threshold lc for every element."""

    ltilde: jax.Array
    lc: jax.Array
    native_rebirth = (1.0, 0.0)

    def start(self, key, n, m):
        l0 = (self.ltilde * jax.random.normal(key, (n * m,), dtype=jnp.float64)).astype(jnp.float32)
        return l0, jnp.asarray(self.lc).astype(jnp.float32)


# --------------------------------------------------------------------------- paper scheme

class EnsembleState(eqx.Module):
    """l_rel (N, M) float32; clock (N, M) int32: above-threshold steps left before the
    element yields; gamma (N,) accumulated strain of each streamline; lsum (N,) float64 sum
    over the streamline of l_rel; key: the run's PRNG key; thr: thresholds, a scalar or
    (N, M) float32 (None: the parameters' uniform ``lc``)."""

    l_rel: jax.Array
    clock: jax.Array
    gamma: jax.Array
    lsum: jax.Array
    key: jax.Array
    thr: jax.Array = None


def geometric(key, shape, prob):
    """K ~ Geometric(prob) on {1, 2, ...}: the trial of the first success."""
    u = jax.random.uniform(key, shape, dtype=jnp.float64, minval=1e-300)
    k = jnp.floor(jnp.log(u) / jnp.log1p(-jnp.minimum(prob, 1.0 - 1e-16))) + 1.0
    return jnp.clip(k, 1, 2**30).astype(jnp.int32)


def paper_init(p, law, key, n, m, dt) -> EnsembleState:
    """Initial state of the paper scheme: the law's start, Gamma = 0, fresh clocks."""
    k_init, k_clock, k_run = jax.random.split(key, 3)
    l0, thr = law.start(k_init, n, m)
    l0 = l0.reshape(n, m)
    thr = thr if thr.ndim == 0 else thr.reshape(n, m)
    if law.thermal:
        clock = jax.random.exponential(k_clock, (n, m), dtype=jnp.float64)
    else:
        clock = geometric(k_clock, (n, m), dt / p.tau0)
    return EnsembleState(l0, clock, jnp.zeros((n,)), jnp.sum(l0, axis=1, dtype=jnp.float64), k_run, thr)


def _sigma(p, s: EnsembleState):
    m = s.l_rel.shape[1]
    return p.G * (s.lsum / m + s.gamma)


def _gdot_profile(p, s: EnsembleState, homogeneous):
    """Streamline shear rates from explicit force balance, gdot + (mean(sigma) - sigma_n)/eta."""
    sig = _sigma(p, s)
    if homogeneous:
        return jnp.full_like(sig, p.gdot)
    return force_balance(sig, p.gdot, p.eta)


def readout(p, s: EnsembleState, homogeneous=False):
    """(Sigma [G], B = var_n(gdot_n)/gdot^2) of a paper-scheme state, with the explicit
    rates the paper's scheme uses."""
    gd = _gdot_profile(p, s, homogeneous)
    return total_stress(_sigma(p, s), p.gdot, p.eta), obs.banding_variance(gd, p.gdot)


def resync(s: EnsembleState) -> EnsembleState:
    """The state with its float64 streamline sums recomputed from the float32 elements
    (removes the rounding drift of the running sums; the paper stepper does it per save)."""
    return eqx.tree_at(lambda t: t.lsum, s, jnp.sum(s.l_rel, axis=1, dtype=jnp.float64))


def _compact(mask, chunk, block=256, max_blocks=256):
    """Indices of up to ``chunk`` True entries of a flat boolean mask (fill: mask.size).

    Two levels, because a flat jnp.nonzero over 1.6M elements costs ~10 ms: find the
    blocks holding any True entry, gather at most ``max_blocks`` of them, compact inside."""
    size = mask.shape[0]
    nb = -(-size // block)
    padded = jnp.zeros((nb * block,), bool).at[:size].set(mask)
    blocks = padded.reshape(nb, block)
    bidx = jnp.nonzero(jnp.any(blocks, axis=1), size=max_blocks, fill_value=nb)[0]
    sub = blocks[jnp.minimum(bidx, nb - 1)] & (bidx < nb)[:, None]
    loc = jnp.nonzero(sub.ravel(), size=chunk, fill_value=max_blocks * block)[0]
    idx = bidx[jnp.minimum(loc // block, max_blocks - 1)] * block + loc % block
    return jnp.where(loc < max_blocks * block, idx, size)


def _yield_chunks(p, law, s: EnsembleState, yields, new_clock, chunk, max_chunks):
    """Apply every yield in the boolean mask: the element restarts from l = 0, draws a new
    clock (and, for a per-element law, a new threshold), and kicks one random element on
    each of n-1, n, n+1 by w*l*(-1, +2, -1), l the yield size."""
    n, m = s.l_rel.shape
    size = n * m
    per_element = s.thr is not None and s.thr.ndim > 0

    def cond(c):
        _, remaining, _, i = c
        return jnp.any(remaining) & (i < max_chunks)

    def body(c):
        st, remaining, key, i = c
        key, k_c, k_t = jax.random.split(key, 3)
        idx = _compact(remaining.ravel(), chunk)
        yes = idx < size
        safe = jnp.minimum(idx, size - 1)
        row = safe // m
        flat = st.l_rel.ravel()
        l_end = flat[safe].astype(jnp.float64) + st.gamma[row]
        l_y = jnp.where(yes, l_end, 0.0)  # strain released by the yield
        flat = flat.at[idx].set((-st.gamma[row]).astype(jnp.float32), mode="drop")
        clock = st.clock.ravel().at[idx].set(new_clock(k_c, (chunk,)), mode="drop")
        thr = st.thr
        if per_element:
            thr = thr.ravel().at[idx].set(law.reborn(jax.random.fold_in(k_c, 1), row), mode="drop").reshape(n, m)
        dsum = jnp.zeros((n,)).at[row].add(-l_y)
        # coupling kicks, one random element on each of n-1, n, n+1
        rows = kick_rows(row, n)
        cols = jax.random.randint(k_t, (chunk, 3), 0, m)
        kick = kick_sizes(p.w, l_y).astype(jnp.float32)
        tgt = jnp.where(yes[:, None], rows * m + cols, size)
        flat = flat.at[tgt.ravel()].add(kick.ravel(), mode="drop")
        dsum = dsum.at[rows.ravel()].add(kick.astype(jnp.float64).ravel())
        remaining = remaining.ravel().at[idx].set(False, mode="drop").reshape(n, m)
        st = EnsembleState(flat.reshape(n, m), clock.reshape(n, m), st.gamma, st.lsum + dsum, st.key, thr)
        return st, remaining, key, i + 1

    key, sub = jax.random.split(s.key)
    s, remaining, _, _ = jax.lax.while_loop(cond, body, (s, yields, sub, 0))
    return eqx.tree_at(lambda t: t.key, s, key), ~jnp.any(remaining)


def paper_step(p, s: EnsembleState, dt, homogeneous=False, chunk=512, max_chunks=4096, law=None):
    """One step of the published scheme: explicit force balance, advect, then each element
    above threshold spends one step of its clock and yields when it runs out.
    ``law`` is needed for per-element thresholds (what a reborn element draws); a state
    without thresholds uses the parameters' uniform ``p.lc``.
    Returns (state, ok); ok is False if the yields overflowed max_chunks * chunk."""
    if s.thr is None:
        s = EnsembleState(s.l_rel, s.clock, s.gamma, s.lsum, s.key, p.lc.astype(jnp.float32))
    gd = _gdot_profile(p, s, homogeneous)
    gamma = s.gamma + gd * dt
    l_abs = s.l_rel + gamma[:, None].astype(jnp.float32)
    if law is not None and law.thermal:
        clock = s.clock - law.hazard(l_abs, s.thr, dt)
        yields = clock <= 0
        new_clock = lambda k, shape: jax.random.exponential(k, shape, dtype=jnp.float64)
    else:
        above = jnp.abs(l_abs) > s.thr
        clock = s.clock - above.astype(jnp.int32)
        yields = above & (clock <= 0)
        new_clock = lambda k, shape: geometric(k, shape, dt / p.tau0)
    s = EnsembleState(s.l_rel, clock, gamma, s.lsum, s.key, s.thr)
    return _yield_chunks(p, law, s, yields, new_clock, chunk, max_chunks)


def check_paper_stability(p, dt):
    """ValueError if the paper scheme's explicit force balance is unstable at step ``dt``:
    it multiplies stress differences by 1 - G dt/eta a step, so it needs G dt/eta < 2
    (checked when the parameters are concrete)."""
    try:
        G, eta, dt = float(p.G), float(p.eta), float(dt)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return
    if G * dt / eta >= 2.0:
        raise ValueError(f"dt must be < 2 eta/G = {2 * eta / G:g} for the paper scheme's explicit force "
                         f"balance (got dt={dt:g}, eta={eta:g}: stress differences would grow by "
                         f"|1 - G dt/eta| = {abs(1 - G * dt / eta):g} a step); use method='fast' or a smaller dt")


def fast_options(**given):
    """The fast method's step options that are given (not None), validated: h_max > 0
    [tau0], 0 < dl_max, lag_max <= 0.1, 0 <= predict < 1 (ValueError naming the option)."""
    his = dict(h_max=None, dl_max=0.1, lag_max=0.1)
    out = {}
    for name, v in given.items():
        if v is None:
            continue
        if name == "predict":
            out[name] = V.number(name, v, lo=0, hi=1, hi_open=True)
        else:
            out[name] = V.number(name, v, lo=0, lo_open=True, hi=his[name])
    return out


def check_sizes(n, m, chunk=None):
    """Validated (streamlines, elements, chunk)."""
    n = V.integer("streamlines", n, lo=1, hi=10_000)
    m = V.integer("elements", m, lo=1, hi=10_000_000)
    if n * m > 2**31 - 2**20:
        raise ValueError(f"streamlines*elements must be < 2^31 - 2^20 (got {n * m})")
    if chunk is not None:
        chunk = V.integer("chunk", chunk, lo=1, hi=1 << 20)
    return n, m, chunk


def solve_paper(p, law, key, strain, n, m, homogeneous, dt, chunk, observe=None):
    """One run of the paper scheme, saved at ``strain`` (uniform from 0; repeats of the
    last value are padding and take no steps).  Returns (Curves, observations)."""
    dt_save = (strain[1] - strain[0]) / p.gdot
    n_inner = jnp.maximum(jnp.round(dt_save / dt), 1).astype(jnp.int32)
    h = dt_save / n_inner
    s0 = paper_init(p, law, key, n, m, h)

    def inner(i, c):
        st, ok = c
        st, ok_i = paper_step(p, st, h, homogeneous, chunk, law=law)
        return st, ok & ok_i

    def save(c, real):
        st, ok = jax.lax.fori_loop(0, jnp.where(real, n_inner, 0), inner, c)
        # the float64 sums against the float32 elements (rounding drift); a padding
        # interval took no step, so it skips this pass over all elements
        st = jax.lax.cond(real, resync, lambda s: s, st)
        extra = None if observe is None else observe(p, st)
        return (st, ok), (readout(p, st, homogeneous), extra)

    real = jnp.diff(strain) > 0
    (_, ok), ((stress, banding), extra) = jax.lax.scan(save, (s0, jnp.array(True)), real)
    st0, _ = readout(p, s0, homogeneous)
    # B at the start is not banding (the initial random stress differences relax within
    # one step): the first saved value is repeated there
    n_steps = n_inner.astype(jnp.int64) * jnp.sum(real, dtype=jnp.int64)
    status = jnp.where(ok, jnp.int32(Status.OK), jnp.int32(Status.QUEUE_OVERFLOW))
    curves = make_curves(strain, jnp.concatenate([st0[None], stress]),
                         jnp.concatenate([banding[:1], banding]), n_steps, status)
    return curves, extra


# --------------------------------------------------------------------------- fast scheme

# XLA's CPU copy insertion, left to itself, copies whole element arrays on every iteration
# of the fast method's inner loops (it cannot order a read of a loop-carried array before
# the in-place update of it); with region analysis it does not (measured 10x faster at
# 1.6M elements, results bit-identical).  Set per executable, not through XLA_FLAGS: as a
# process-wide flag it changed the results of a diffrax solve (the fluidity Euler test).
FAST_COMPILER_OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}


def epm_jit(fn, **kw):
    """jax.jit with the compiler options the fast method needs to be fast (use it instead of
    jax.jit around your own calls of ``solve_epm(..., method="fast")`` or SGR's)."""
    return jax.jit(fn, compiler_options=FAST_COMPILER_OPTIONS, **kw)


@functools.lru_cache(maxsize=None)
def fast_solver(n, m, homogeneous, cfg):
    """The fast method for one run as a function of (params, law, key, strain), with a
    batching rule: under jax.vmap the runs go one after another (lax.map) instead of in
    lockstep.  Lockstep would turn every data-dependent loop into masked selects over whole
    element arrays (measured 30x slower); the active-set step's cost is per run anyway.
    One level of vmap: for a grid, vmap once over the flattened points."""
    kw = dict(cfg)

    def run(args):
        p, law, key, strain = args
        stress, banding, count, _, status = _ensemble_fast.solve(p, law, key, strain, n, m, homogeneous, **kw)
        return make_curves(strain, stress, banding, count, status)

    @jax.custom_batching.custom_vmap
    def one(p, law, key, strain):
        # a map of length one, so that a lone run compiles to the same code as a batch
        # member and gives bit-identical results
        args = jax.tree_util.tree_map(lambda x: x[None], (p, law, key, strain))
        return jax.tree_util.tree_map(lambda x: x[0], jax.lax.map(run, args))

    @one.def_vmap
    def _rule(axis_size, in_batched, p, law, key, strain):
        def full(x, batched):
            return x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
        args = jax.tree_util.tree_map(full, (p, law, key, strain), tuple(in_batched))
        out = jax.lax.map(run, args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one


def member_bytes(method, streamlines, options, capacity, per_element_bytes=0):
    """Memory of one member of a vmapped batch [bytes], and the part paid once per device.
    Fast method: members run one after another, so their ~36 bytes an element of state
    (+ ``per_element_bytes`` for per-element thresholds) is paid once; each member keeps
    its saved curves.  Paper scheme: lockstep, 5 x the 8-byte-per-element state each (the
    measured temporaries of a vmapped step)."""
    elements = int(options.get("elements", 80_000))
    state = streamlines * elements
    if method == "fast":
        return 8 * 4 * capacity, (36 + per_element_bytes) * state
    return (40 + 5 * per_element_bytes) * state + 8 * 4 * capacity, 0
