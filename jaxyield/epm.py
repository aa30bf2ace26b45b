"""Athermal elastoplastic ensemble (EPM) under imposed mean shear rate.

N streamlines x M elements.  Element strains l are advected by their streamline's rate,
l' = gdot_n; above threshold |l| > l_c = sqrt(2E/G) an element yields at rate 1/tau0 and
resets to l = 0.  After a yield of size l on streamline n, one randomly chosen element on
each of streamlines n-1, n, n+1 (periodic in y) changes by w*l*(-1, +2, -1).  Force
balance: sigma_n = G <l>_n, gdot_n = gdot + (mean(sigma) - sigma_n)/eta,
Sigma = mean(sigma) + eta*gdot.  Start: l ~ N(0, ltilde^2).  Units G = tau0 = E = 1.

State layout.  Elements store l relative to their streamline's accumulated strain,
l = l_rel + Gamma_n, so advection touches N numbers, not N*M; the streamline sums of l_rel
are kept in float64 and updated by each yield and kick, so sigma_n costs nothing to read.
l_rel is float32 (4 bytes an element); Gamma_n and the sums are float64.

``method="paper"``: the published scheme, Dt = 0.05, explicit force balance, each element
above threshold yields in a step with probability p = Dt/tau0, independently each step.
Drawing those Bernoulli trials in advance is the same process: every element carries a
clock, the number of above-threshold steps it will survive, K ~ Geometric(p), drawn at
the start and at each rebirth; a step decrements the clocks of the elements above
threshold and yields those that reach zero.  So random numbers are drawn per yield, not
per element and step, and yields are processed in compacted chunks: a step costs one
pass over the elements plus work proportional to the number of yields.

``homogeneous=True`` in the ensemble: gdot_n = gdot on every streamline (coupling kept).
The deterministic homogeneous limit (master equation) is in :mod:`jaxyield._epm_master`.

Stability of the paper scheme: its explicit force balance multiplies the streamline
stress differences by (1 - G Dt/eta) each step.  At the paper's Dt = eta = 0.05 the factor
is exactly 0 (every step erases all stress differences); for G Dt/eta >= 2 (eta <= 0.025 at
Dt = 0.05) it is unstable, and such runs are refused with a ValueError naming the limit.
"""

from __future__ import annotations

import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _validate as V
from . import _epm_fast
from . import observables as obs
from ._epm_master import master_equation_curve
from ._flow import force_balance, kick_rows, kick_sizes, total_stress
from ._runtime import as_f64 as _f64
from ._runtime import check_strain, compiled, require_x64, save_grid, x64
from .results import Curves, Run, Status, make_curves, trim

DSTRAIN = 0.005     # default save spacing in strain
CAPACITY = 2049     # default save-grid length: holds every default window (ltilde <= 1)
PAPER_DT = 0.05     # the paper's time step [tau0]
MASTER_CAP = 12.0   # master equation: solved to a multiple of this strain (one compile)


class EPMParams(eqx.Module):
    """Parameters of one EPM run (array leaves).

    gdot: mean shear rate [1/tau0]; ltilde: width of the initial strain distribution
    (annealing is 1/ltilde); eta: solvent viscosity [G tau0]; w: coupling strength;
    tau0: yield time; G: modulus and E: yield energy, static Python floats (l_c = sqrt(2E/G)
    sets the master equation's strain grid).
    """

    gdot: jax.Array = eqx.field(converter=_f64)
    ltilde: jax.Array = eqx.field(converter=_f64)
    eta: jax.Array = eqx.field(converter=_f64, default=0.05)
    w: jax.Array = eqx.field(converter=_f64, default=0.05)
    tau0: jax.Array = eqx.field(converter=_f64, default=1.0)
    # static: they set l_c = sqrt(2E/G), and with it the master equation's strain grid
    G: float = eqx.field(static=True, converter=float, default=1.0)
    E: float = eqx.field(static=True, converter=float, default=1.0)

    @property
    def lc(self):
        return jnp.sqrt(2.0 * self.E / self.G)


def epm_params(gdot, ltilde, eta=0.05, w=0.05, tau0=1.0, G=1.0, E=1.0):
    """Validated :class:`EPMParams` (ValueError naming any bad argument)."""
    return EPMParams(
        gdot=V.number("gdot", gdot, lo=0, lo_open=True),
        ltilde=V.number("ltilde", ltilde, lo=0, lo_open=True),
        eta=V.number("eta", eta, lo=0, lo_open=True),
        w=V.number("w", w, lo=0, hi=0.5),
        tau0=V.number("tau0", tau0, lo=0, lo_open=True),
        G=V.number("G", G, lo=0, lo_open=True),
        E=V.number("E", E, lo=0, lo_open=True),
    )


class EPMState(eqx.Module):
    """l_rel (N, M) float32; clock (N, M) int32: above-threshold steps left before the
    element yields; gamma (N,) accumulated strain of each streamline; lsum (N,) float64 sum
    over the streamline of l_rel; key: the run's PRNG key."""

    l_rel: jax.Array
    clock: jax.Array
    gamma: jax.Array
    lsum: jax.Array
    key: jax.Array


def _geometric(key, shape, prob):
    """K ~ Geometric(prob) on {1, 2, ...}: the trial of the first success."""
    u = jax.random.uniform(key, shape, dtype=jnp.float64, minval=1e-300)
    k = jnp.floor(jnp.log(u) / jnp.log1p(-jnp.minimum(prob, 1.0 - 1e-16))) + 1.0
    return jnp.clip(k, 1, 2**30).astype(jnp.int32)


def epm_init(p: EPMParams, key, n, m, dt) -> EPMState:
    """Initial state: l ~ N(0, ltilde^2) on every element, Gamma = 0, fresh clocks."""
    k_init, k_clock, k_run = jax.random.split(key, 3)
    l0 = (p.ltilde * jax.random.normal(k_init, (n, m), dtype=jnp.float64)).astype(jnp.float32)
    clock = _geometric(k_clock, (n, m), dt / p.tau0)
    return EPMState(l0, clock, jnp.zeros((n,)), jnp.sum(l0, axis=1, dtype=jnp.float64), k_run)


def _sigma(p, s: EPMState):
    m = s.l_rel.shape[1]
    return p.G * (s.lsum / m + s.gamma)


def _gdot_profile(p, s: EPMState, homogeneous):
    """Streamline shear rates from explicit force balance, gdot + (mean(sigma) - sigma_n)/eta."""
    sig = _sigma(p, s)
    if homogeneous:
        return jnp.full_like(sig, p.gdot)
    return force_balance(sig, p.gdot, p.eta)


def readout(p, s: EPMState, homogeneous=False):
    """(Sigma [G], B = var_n(gdot_n)/gdot^2) of a paper-scheme state, with the explicit
    rates the paper's scheme uses."""
    gd = _gdot_profile(p, s, homogeneous)
    return total_stress(_sigma(p, s), p.gdot, p.eta), obs.banding_variance(gd, p.gdot)


def resync(s: EPMState) -> EPMState:
    """The state with its float64 streamline sums recomputed from the float32 elements
    (removes the rounding drift of the running sums; the paper stepper does it per save)."""
    return EPMState(s.l_rel, s.clock, s.gamma, jnp.sum(s.l_rel, axis=1, dtype=jnp.float64), s.key)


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


def _yield_chunks(p, s: EPMState, yields, new_clock, chunk, max_chunks):
    """Apply every yield in the boolean mask: the element restarts from l = 0, draws a new
    clock, and kicks one random element on each of n-1, n, n+1 by w*l*(-1, +2, -1), l the
    yield size."""
    n, m = s.l_rel.shape
    size = n * m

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
        dsum = jnp.zeros((n,)).at[row].add(-l_y)
        # coupling kicks, one random element on each of n-1, n, n+1
        rows = kick_rows(row, n)
        cols = jax.random.randint(k_t, (chunk, 3), 0, m)
        kick = kick_sizes(p.w, l_y).astype(jnp.float32)
        tgt = jnp.where(yes[:, None], rows * m + cols, size)
        flat = flat.at[tgt.ravel()].add(kick.ravel(), mode="drop")
        dsum = dsum.at[rows.ravel()].add(kick.astype(jnp.float64).ravel())
        remaining = remaining.ravel().at[idx].set(False, mode="drop").reshape(n, m)
        st = EPMState(flat.reshape(n, m), clock.reshape(n, m), st.gamma, st.lsum + dsum, st.key)
        return st, remaining, key, i + 1

    key, sub = jax.random.split(s.key)
    s, remaining, _, _ = jax.lax.while_loop(cond, body, (s, yields, sub, 0))
    return EPMState(s.l_rel, s.clock, s.gamma, s.lsum, key), ~jnp.any(remaining)


def paper_step(p: EPMParams, s: EPMState, dt, homogeneous=False, chunk=512, max_chunks=4096):
    """One step of the published scheme: explicit force balance, advect, then each element
    above threshold spends one step of its clock and yields when it runs out.
    Returns (state, ok); ok is False if the yields overflowed max_chunks * chunk."""
    gd = _gdot_profile(p, s, homogeneous)
    gamma = s.gamma + gd * dt
    l_abs = s.l_rel + gamma[:, None].astype(jnp.float32)
    above = jnp.abs(l_abs) > p.lc.astype(jnp.float32)
    clock = s.clock - above.astype(jnp.int32)
    s = EPMState(s.l_rel, clock, gamma, s.lsum, s.key)
    new_clock = lambda k, shape: _geometric(k, shape, dt / p.tau0)
    return _yield_chunks(p, s, above & (clock <= 0), new_clock, chunk, max_chunks)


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


def _check_sizes(n, m, chunk=None):
    n = V.integer("streamlines", n, lo=1, hi=10_000)
    m = V.integer("elements", m, lo=1, hi=10_000_000)
    if n * m > 2**31 - 2**20:
        raise ValueError(f"streamlines*elements must be < 2^31 - 2^20 (got {n * m})")
    if chunk is not None:
        chunk = V.integer("chunk", chunk, lo=1, hi=1 << 20)
    return n, m, chunk


def solve_epm(p: EPMParams, key, strain, *, method="fast", streamlines=20, elements=80_000,
              homogeneous=False, dt=PAPER_DT, chunk=512, observe=None, **fast):
    """One ensemble run; :class:`jaxyield.Curves` saved at the strains in ``strain``
    (uniform grid from 0, possibly padded by repeats of its last value).

    method="fast" (default, as in :func:`run_epm`): our continuous-time active-set scheme
    (:mod:`jaxyield._epm_fast`); keyword options there (h_max [tau0], dl_max: most strain
    of any streamline per step, lag_max, max_steps, ...).  method="paper": fixed Dt = ``dt``
    (refused where unstable, see :func:`check_paper_stability`); ``chunk``: yields
    processed per inner iteration.  observe (paper method only): a function
    ``observe(p, state) -> pytree`` evaluated on the :class:`EPMState` at every save after
    the first; then the return value is ``(curves, stacked observations)``.
    Not jitted itself: wrap in jax.jit / jax.vmap (``run_epm`` does; use
    :func:`epm_jit` for the fast method)."""
    require_x64("solve_epm")
    n, m, chunk = _check_sizes(streamlines, elements, chunk)
    check_strain(strain)
    strain = jnp.asarray(strain, jnp.float64)
    if method == "fast":
        if observe is not None:
            raise ValueError("observe applies to method='paper' only")
        cfg = tuple(sorted(fast.items()))
        return _fast_solver(n, m, homogeneous, cfg)(p, key, strain)
    if fast:
        raise ValueError(f"options {sorted(fast)} apply to method='fast' only")
    V.choice("method", method, ("fast", "paper"))
    check_paper_stability(p, dt)
    curves, extra = _solve_paper(p, key, strain, n, m, homogeneous, dt, chunk, observe)
    return curves if observe is None else (curves, extra)


def _solve_paper(p, key, strain, n, m, homogeneous, dt, chunk, observe):
    dt_save = (strain[1] - strain[0]) / p.gdot
    n_inner = jnp.maximum(jnp.round(dt_save / dt), 1).astype(jnp.int32)
    h = dt_save / n_inner
    s0 = epm_init(p, key, n, m, h)

    def inner(i, c):
        st, ok = c
        st, ok_i = paper_step(p, st, h, homogeneous, chunk)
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


# XLA's CPU copy insertion, left to itself, copies whole element arrays on every iteration
# of the fast method's inner loops (it cannot order a read of a loop-carried array before
# the in-place update of it); with region analysis it does not (measured 10x faster at
# 1.6M elements, results bit-identical).  Set per executable, not through XLA_FLAGS: as a
# process-wide flag it changed the results of a diffrax solve (the fluidity Euler test).
FAST_COMPILER_OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}


def epm_jit(fn, **kw):
    """jax.jit with the compiler options the fast method needs to be fast (use it instead of
    jax.jit around your own calls of ``solve_epm(..., method="fast")``)."""
    return jax.jit(fn, compiler_options=FAST_COMPILER_OPTIONS, **kw)


@functools.lru_cache(maxsize=None)
def _fast_solver(n, m, homogeneous, cfg):
    """The fast method for one run as a function of (params, key, strain), with a batching
    rule: under jax.vmap the runs go one after another (lax.map) instead of in lockstep.
    Lockstep would turn every data-dependent loop into masked selects over whole element
    arrays (measured 30x slower); the active-set step's cost is per run anyway.  One level
    of vmap: for a grid, vmap once over the flattened (gdot, ltilde, key) points."""
    kw = dict(cfg)

    def run(args):
        p, key, strain = args
        stress, banding, count, _, status = _epm_fast.solve(p, key, strain, n, m, homogeneous, **kw)
        return make_curves(strain, stress, banding, count, status)

    @jax.custom_batching.custom_vmap
    def one(p, key, strain):
        # a map of length one, so that a lone run compiles to the same code as a batch
        # member and gives bit-identical results
        args = jax.tree_util.tree_map(lambda x: x[None], (p, key, strain))
        return jax.tree_util.tree_map(lambda x: x[0], jax.lax.map(run, args))

    @one.def_vmap
    def _rule(axis_size, in_batched, p, key, strain):
        def full(x, batched):
            return x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
        args = jax.tree_util.tree_map(full, (p, key, strain), tuple(in_batched))
        out = jax.lax.map(run, args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one


# --------------------------------------------------------------------------- sweeps

def member_bytes(method, streamlines, options, capacity):
    """Memory of one member of a vmapped batch [bytes], and the part paid once per device.
    Fast method: members run one after another, so their ~36 bytes an element of state is
    paid once; each member keeps its saved curves.  Paper scheme: lockstep, 5 x the
    8-byte-per-element state each (the measured temporaries of a vmapped step)."""
    elements = int(options.get("elements", 80_000))
    state = streamlines * elements
    if method == "fast":
        return 8 * 4 * capacity, 36 * state
    return 40 * state + 8 * 4 * capacity, 0


def check_sweep(p, method, streamlines, options):
    """ValueError where a sweep's settings cannot run (checked once, before tracing)."""
    _check_sizes(streamlines, options.get("elements", 80_000), options.get("chunk"))
    if method == "paper":
        check_paper_stability(p, V.number("dt", options.get("dt", PAPER_DT), lo=0, lo_open=True))
    else:
        bad = sorted(set(options) & {"dt", "chunk"})
        if bad:
            raise ValueError(f"options {', '.join(bad)} apply to method='paper' only")
        for name, hi in (("h_max", None), ("dl_max", 0.1)):
            if name in options:
                V.number(name, options[name], lo=0, lo_open=True, hi=hi)


def run_cost(p, strain_max):
    """Relative cost of one banded run (for ordering a sweep): the strain window.  Over
    Fig. 5's plane (window 3, M = 80000) the fast method's cost is nearly uniform: 4.6 to
    15 s a run, median 7.4 s, with no trend in gdot strong enough to order by."""
    return float(strain_max)


def master_options(strain_max):
    """master_curves' options for windows up to ``strain_max``: the solve's static cap."""
    return dict(strain_cap=MASTER_CAP * max(1, int(-(-float(strain_max) // MASTER_CAP))))


# --------------------------------------------------------------------------- high level

def batch_size(seeds, per_run_bytes, budget_bytes):
    """Largest equal batch (at most ``seeds``) whose memory fits the budget, balanced so
    the batches are of equal size (one compiled function serves them all)."""
    fit = max(1, int(budget_bytes // per_run_bytes))
    n_batches = -(-seeds // fit)
    return -(-seeds // n_batches)


def default_epm_strain_max(p: EPMParams):
    """Window: past the first yield wave (l_c + 4 ltilde) and several oscillation periods."""
    return float(3.0 * float(p.lc) + 4.0 * float(p.ltilde) + 2.0)


def master_curves(p: EPMParams, strain, *, strain_cap=MASTER_CAP, n_per_lc=1000):
    """The registry's deterministic homogeneous kernel: the master equation (no coupling)
    solved to the static strain ``strain_cap`` and interpolated onto ``strain``
    (differentiable in gdot, ltilde, eta, tau0)."""
    if p.E != 1.0:
        raise ValueError(f"the master equation is written for E = 1 (got E={p.E:g}); rescale strain instead")
    g, sig = master_equation_curve(p.gdot, p.ltilde, strain_cap, eta=p.eta, tau0=p.tau0,
                                   G=p.G, n_per_lc=n_per_lc)
    stress = jnp.interp(strain, g, sig)
    return make_curves(strain, stress, jnp.zeros_like(stress), jnp.asarray(g.shape[0] - 1))


REPORTED = ("gdot", "ltilde", "eta", "w")
HOMOGENEOUS_METHODS = ("master", "meanfield", "fast", "ensemble", "paper")


def run_epm(gdot, ltilde, *, homogeneous=False, streamlines=20, elements=80_000, w=0.05,
            eta=0.05, seeds=1, seed=0, strain_max=None, method=None, dstrain=None,
            chunk=512, h_max=10.0, dl_max=0.0025, max_steps=2_000_000, dt=PAPER_DT,
            memory_budget=4e9):
    """Run the EPM at one (gdot, ltilde); returns a :class:`jaxyield.Run` (float64 inside,
    whatever the global JAX setting).

    Banded runs: method "fast" (default; our continuous-time active-set scheme, steps of
    at most ``h_max`` tau0 and ``dl_max`` strain on any streamline, at most ``max_steps``
    steps, see :mod:`jaxyield._epm_fast`) or "paper" (the published scheme, Dt = ``dt`` = 0.05).
    homogeneous=True has two variants:
      method "master" (default): the deterministic master equation -- homogeneous flow and
        no coupling between elements (one curve, on its own grid of l_c/1000 in strain
        unless ``dstrain`` is given, then interpolated to that grid);
      method "fast", or "ensemble"/"paper" (the paper's scheme): the N x M ensemble with
        gdot_n = gdot on every streamline and the coupling kicks kept;
      method "meanfield": the deterministic (M -> infinity) limit of that ensemble, the
        master equation with the kicks as a jump term (:mod:`jaxyield._epm_meanfield`;
        its l-grid is set by gdot and w, so each new gdot or w compiles).
    Curves are saved every ``dstrain`` (default 0.005).  Paper-scheme seeds run as vmapped
    batches of at most ``memory_budget`` bytes (estimated 5 x the 8-byte-per-element
    state: the measured temporaries of a vmapped step), one after another, so a batch
    larger than memory is split rather than crashing; fast-method seeds run one after
    another inside one call (their state is ~36 bytes an element, one run at a time)."""
    with x64():
        p = epm_params(gdot, ltilde, eta=eta, w=w)
        seeds = V.integer("seeds", seeds, lo=1, hi=100_000)
        seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
        n, m, chunk = _check_sizes(streamlines, elements, chunk)
        allowed = HOMOGENEOUS_METHODS if homogeneous else ("fast", "paper")
        method = ("master" if homogeneous else "fast") if method is None else V.choice("method", method, allowed)
        strain_max = default_epm_strain_max(p) if strain_max is None else V.number("strain_max", strain_max, lo=0, lo_open=True)
        if dstrain is not None:
            dstrain = V.number("dstrain", dstrain, lo=0, lo_open=True)
        t0 = time.perf_counter()
        if method == "meanfield":
            from ._epm_meanfield import meanfield_curve

            comp = 0.0
            strain, stress = (np.asarray(a) for a in meanfield_curve(
                float(p.gdot), p.ltilde, strain_max, w=float(p.w), eta=p.eta, tau0=float(p.tau0),
                dstrain=DSTRAIN if dstrain is None else dstrain))
            status = Status.OK if np.all(np.isfinite(stress)) else Status.NONFINITE
            curves = Curves(strain, stress[None], np.zeros((1, strain.shape[0])),
                            np.array([strain.shape[0] - 1], np.int64), np.array([status], np.int32))
            cfg = dict(homogeneous=True, method="meanfield", streamlines=1, elements=0)
        elif method == "master":
            n_per_lc = 1000
            cap = MASTER_CAP * max(1, int(-(-strain_max // MASTER_CAP)))
            fn = lambda q: master_equation_curve(q.gdot, q.ltilde, cap, eta=q.eta, n_per_lc=n_per_lc)
            exe, comp = compiled("epm-master", (cap, n_per_lc), fn, p, out=tuple)
            strain, stress = (np.asarray(a) for a in exe(p))
            t_real = int(np.searchsorted(strain, strain_max - 1e-12)) + 1  # first point >= strain_max
            strain, stress = strain[:t_real], stress[:t_real]
            if dstrain is not None:  # the banded runs' grid, for observables on equal terms
                grid = np.arange(0.0, float(strain[-1]) + 1e-12, dstrain)
                stress, strain = np.interp(grid, strain, stress), grid
            status = Status.OK if np.all(np.isfinite(stress)) else Status.NONFINITE
            curves = Curves(strain, stress[None], np.zeros((1, strain.shape[0])),
                            np.array([strain.shape[0] - 1], np.int64), np.array([status], np.int32))
            cfg = dict(homogeneous=True, method="master", streamlines=1, elements=0)
        else:
            strain, t_real = save_grid(strain_max, DSTRAIN if dstrain is None else dstrain, CAPACITY)
            keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
            core = "fast" if method == "fast" else "paper"
            if core == "fast":
                opts = dict(h_max=V.number("h_max", h_max, lo=0, lo_open=True),
                            dl_max=V.number("dl_max", dl_max, lo=0, lo_open=True, hi=0.1),
                            max_steps=V.integer("max_steps", max_steps, lo=1, hi=2**31 - 2))
            else:
                opts = dict(chunk=chunk, dt=V.number("dt", dt, lo=0, lo_open=True))
                check_paper_stability(p, opts["dt"])
            one = lambda q, k, s: solve_epm(q, k, s, streamlines=n, elements=m, method=core,
                                            homogeneous=homogeneous, **opts)
            fn = jax.vmap(one, in_axes=(None, 0, None))
            state = (36 if core == "fast" else 40) * n * m
            budget = V.number("memory_budget", memory_budget, lo=state)
            batch = seeds if core == "fast" else batch_size(seeds, state, budget)
            n_batches = -(-seeds // batch)
            padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], n_batches * batch - seeds, 0)])
            exe, comp = compiled("epm-" + core, (n, m, homogeneous) + tuple(sorted(opts.items())), fn, p,
                                 padded[:batch], strain, out=lambda leaves: Curves(*leaves),
                                 compiler_options=FAST_COMPILER_OPTIONS if core == "fast" else None)
            runs = [jax.tree_util.tree_map(np.asarray, exe(p, padded[i * batch:(i + 1) * batch], strain))
                    for i in range(n_batches)]
            curves = jax.tree_util.tree_map(lambda *a: np.concatenate(a)[:seeds], *runs)
            curves = trim(curves, t_real)
            cfg = dict(homogeneous=homogeneous, method=method, streamlines=n, elements=m)
        wall = time.perf_counter() - t0
        return Run("epm", p, curves, config=cfg, wall_s=wall, compile_s=comp, tail=0.3,
                   reported=REPORTED, banding_measure="banding_variance")


EPMResult = Run  # the result class of earlier versions (one class for every model now)
