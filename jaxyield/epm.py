"""Athermal elastoplastic ensemble (EPM) under imposed mean shear rate.

N streamlines x M elements.  Element strains l are advected by their streamline's rate,
l' = gdot_n; above threshold |l| > l_c = sqrt(2E/G) an element yields at rate 1/tau0 and
resets to l = 0.  After a yield of size l on streamline n, one randomly chosen element on
each of streamlines n-1, n, n+1 (periodic in y) changes by w*l*(-1, +2, -1).  Force
balance: sigma_n = G <l>_n, gdot_n = gdot + (mean(sigma) - sigma_n)/eta,
Sigma = mean(sigma) + eta*gdot.  Start: l ~ N(0, ltilde^2).  Units G = tau0 = E = 1.

The stepping code (state layout, clocks, yield queue, kicks, readout, the paper scheme and
our fast active-set scheme) is the streamline-ensemble core shared with SGR,
:mod:`jaxyield._ensemble` and :mod:`jaxyield._ensemble_fast`; what is the EPM's own is its
yield law (:func:`epm_law`: l ~ N(0, ltilde^2), one threshold l_c), its parameters, the
master equation and the high-level :func:`run_epm`.

``method="paper"``: the published scheme, Dt = 0.05 (see :mod:`jaxyield._ensemble`).
``homogeneous=True`` in the ensemble: gdot_n = gdot on every streamline (coupling kept).
The deterministic homogeneous limit (master equation) is in :mod:`jaxyield._epm_master`.

Stability of the paper scheme: its explicit force balance multiplies the streamline
stress differences by (1 - G Dt/eta) each step.  At the paper's Dt = eta = 0.05 the factor
is exactly 0 (every step erases all stress differences); for G Dt/eta >= 2 (eta <= 0.025 at
Dt = 0.05) it is unstable, and such runs are refused with a ValueError naming the limit.
"""

from __future__ import annotations

import math


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _ensemble, _ensemble_fast
from . import _validate as V
from ._ensemble import (FAST_COMPILER_OPTIONS, EnsembleState, GaussianStart, check_paper_stability,
                        epm_jit, paper_init, paper_step)  # noqa: F401  (epm_jit, paper_step: re-exported)
from ._ensemble import check_sizes as _check_sizes
from ._ensemble import geometric as _geometric  # noqa: F401  (the clock, tested through this module)
from ._epm_master import master_equation_curve, steady_stress_renewal
from ._runtime import as_f64 as _f64
from ._runtime import check_strain, compiled, require_x64, save_grid
from .results import Curves, Status, make_curves, trim

EPMState = EnsembleState  # the paper scheme's state (shared with SGR)

DSTRAIN = 0.005     # default save spacing in strain
CAPACITY = 2049     # default save-grid length: holds every default window (ltilde <= 1)
PAPER_DT = 0.05     # the paper's time step [tau0]
MASTER_CAP = 12.0   # master equation: solved to a multiple of this strain (one compile)
MASTER_MAX_POINTS = 2_000_000  # its strain grid (l_c/1000 a point): about 3000 strains at most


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
    """Validated :class:`EPMParams` (ValueError naming any bad argument; traced values
    pass through, checked when they run)."""
    return EPMParams(
        gdot=V.param("gdot", gdot, lo=0, lo_open=True),
        ltilde=V.param("ltilde", ltilde, lo=0, lo_open=True),
        eta=V.param("eta", eta, lo=0, lo_open=True),
        w=V.param("w", w, lo=0, hi=0.5),
        tau0=V.param("tau0", tau0, lo=0, lo_open=True),
        G=V.param("G", G, lo=0, lo_open=True),
        E=V.param("E", E, lo=0, lo_open=True),
    )


def epm_law(p: EPMParams) -> GaussianStart:
    """The EPM's yield law for the shared ensemble core: l ~ N(0, ltilde^2), threshold l_c."""
    return GaussianStart(p.ltilde, p.lc)


def epm_init(p: EPMParams, key, n, m, dt) -> EPMState:
    """Initial paper-scheme state: l ~ N(0, ltilde^2) on every element, Gamma = 0, fresh clocks."""
    return paper_init(p, epm_law(p), key, n, m, dt)



# The fast method's EPM defaults: steps of up to 0.01 strain on any streamline, with the
# step's stress jumps predicted in its force balance (a running average, weight 0.3) and
# the prediction's miss bounded by 0.0025 strain.  Against a fine run (dl_max 5e-4,
# h_max 1) they are as close as the earlier default (dl_max 0.0025 without prediction),
# in 2.6-3.5x fewer steps (docs/models/epm.md, speed against error).
FAST_DEFAULTS = dict(dl_max=0.01, lag_max=0.0025, predict=0.3)


def solve_epm(p: EPMParams, key, strain, *, method="fast", streamlines=20, elements=80_000,
              homogeneous=False, dt=PAPER_DT, chunk=512, observe=None, **fast):
    """One ensemble run; :class:`jaxyield.Curves` saved at the strains in ``strain``
    (uniform grid from 0, possibly padded by repeats of its last value).

    method="fast" (default, as in :func:`run_epm`): our continuous-time active-set scheme
    (:mod:`jaxyield._ensemble_fast`); keyword options there (h_max [tau0], dl_max: most strain
    of any streamline per step, lag_max, predict, max_steps, queue ("auto", the default:
    the native queue where it can run, "native" or "xla"), ...; defaults FAST_DEFAULTS).  method="paper": fixed Dt = ``dt``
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
        cfg = tuple(sorted({**FAST_DEFAULTS, **fast, "queue": _ensemble_fast.queue_that_runs(fast.get("queue"))}.items()))
        return _ensemble.fast_solver(n, m, homogeneous, cfg)(p, epm_law(p), key, strain)
    if fast:
        raise ValueError(f"options {sorted(fast)} apply to method='fast' only")
    V.choice("method", method, ("fast", "paper"))
    check_paper_stability(p, dt)
    curves, extra = _ensemble.solve_paper(p, epm_law(p), key, strain, n, m, homogeneous, dt, chunk, observe)
    return curves if observe is None else (curves, extra)



def member_bytes(method, streamlines, options, capacity):
    """Memory of one member of a vmapped batch [bytes], and the part paid once per device
    (see :func:`jaxyield._ensemble.member_bytes`)."""
    return _ensemble.member_bytes(method, streamlines, options, capacity)


def check_sweep(p, method, streamlines, options):
    """ValueError where a sweep's settings cannot run (checked once, before tracing)."""
    _check_sizes(streamlines, options.get("elements", 80_000), options.get("chunk"))
    if method == "paper":
        check_paper_stability(p, V.number("dt", options.get("dt", PAPER_DT), lo=0, lo_open=True))
    else:  # options of the other scheme are refused by models.check_applies
        _ensemble.fast_options(**{k: options.get(k) for k in ("h_max", "dl_max", "lag_max", "predict")})
        if options.get("queue") is not None:
            _ensemble_fast.resolve_queue(options["queue"])


def resolve_sweep_options(p, method, options):
    """A sweep's options with the fast method's yield queue made explicit (recorded per
    run, not part of a store's physics)."""
    if method != "fast":
        return options
    return dict(options, queue=_ensemble_fast.queue_that_runs(options.get("queue")))


def run_cost(p, strain_max):
    """Relative cost of one banded run (for ordering a sweep): the strain window.  Over
    Fig. 5's plane (window 3, M = 80000) the fast method's cost is nearly uniform, with no
    trend in gdot strong enough to order by."""
    return float(strain_max)


def master_options(strain_max):
    """master_curves' options for windows up to ``strain_max``: the solve's static cap."""
    return dict(strain_cap=_master_cap(strain_max))


def _master_cap(strain_max, n_per_lc=1000, lc=math.sqrt(2.0)):
    """The master equation's static strain: a multiple of MASTER_CAP past ``strain_max``
    (ValueError where its grid would exceed MASTER_MAX_POINTS, before anything is allocated)."""
    cap = MASTER_CAP * max(1, int(-(-float(strain_max) // MASTER_CAP)))
    points = cap * n_per_lc / lc
    if points > MASTER_MAX_POINTS:
        limit = MASTER_MAX_POINTS * lc / n_per_lc
        raise ValueError(f"strain_max must be <= {limit:.4g} for the master equation (got {float(strain_max):.4g}: "
                         f"{points:.3g} grid points); the default window is 3 l_c + 4 ltilde + 2 (slow shear), so ltilde must be "
                         f"<= {(limit - 3 * lc - 2) / 4:.4g} without a shorter strain_max")
    return cap


# --------------------------------------------------------------------------- high level

def batch_size(seeds, per_run_bytes, budget_bytes):
    """Largest equal batch (at most ``seeds``) whose memory fits the budget, balanced so
    the batches are of equal size (one compiled function serves them all)."""
    fit = max(1, int(budget_bytes // per_run_bytes))
    n_batches = -(-seeds // fit)
    return -(-seeds // n_batches)


def default_epm_strain_max(p: EPMParams):
    """Window: past the first yield wave (l_c + 4 ltilde) and several oscillation periods,
    3 l_c + 4 ltilde + max(2, 8 gdot tau0): at fast shear an element strains gdot tau0 past
    its threshold before it yields, and the stress takes several of those to settle."""
    return float(3.0 * float(p.lc) + 4.0 * float(p.ltilde) + max(2.0, 8.0 * float(p.gdot) * float(p.tau0)))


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


def steady_value(p: EPMParams):
    """The master equation's exact long-time stress [G] at p's gdot and eta (renewal theory,
    :func:`jaxyield.steady_stress_renewal`): its curve oscillates for many strains, so no
    window's tail gives it."""
    return steady_stress_renewal(float(p.gdot), eta=float(p.eta), tau0=float(p.tau0), G=float(p.G))


def meanfield_steady(strain, stress):
    """(steady stress [G], settled) of a mean-field curve, read off the curve itself: the
    Hann-weighted mean over the second half of its window (its oscillation decays, so the
    curve tends to its own long-time state, which kicks lower below the renewal value);
    settled where the Hann means over the window's third and fourth quarters agree to
    SETTLE_ABS_RTOL of the stress (else the window is too short to tell)."""
    from . import observables as obs

    strain, stress = np.asarray(strain), np.asarray(stress)
    W = float(strain[-1])
    ss = float(obs.hann_mean(strain, stress, 0.5 * W))
    third = strain <= 0.75 * W
    a = float(obs.hann_mean(strain[third], stress[third], 0.5 * W))
    b = float(obs.hann_mean(strain, stress, 0.75 * W))
    return ss, abs(a - b) <= obs.SETTLE_ABS_RTOL * abs(ss)


REPORTED = ("gdot", "ltilde", "eta", "w")
HOMOGENEOUS_METHODS = ("master", "meanfield", "fast", "ensemble", "paper")


def run_epm(gdot, ltilde, **kw):
    """Run the EPM at one (gdot, ltilde); returns a :class:`jaxyield.Run` (float64 inside,
    whatever the global JAX setting).

    Banded runs: method "fast" (default; our continuous-time active-set scheme, steps of
    at most ``h_max`` tau0 and ``dl_max`` strain on any streamline (default 0.01), the stress
    jumps predicted in the force balance (``predict``, default 0.3; 0: off) with the
    prediction's miss at most ``lag_max`` (default 0.0025) strain, at most ``max_steps``
    steps, see :mod:`jaxyield._ensemble_fast`) or "paper" (the published scheme, Dt = ``dt`` = 0.05).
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
    from .models import run

    return run("epm", gdot, ltilde, **kw)


def runner(model, p, *, homogeneous, method, seeds, seed, strain_max, dstrain, streamlines, elements=80_000,
           chunk=512, h_max=10.0, dl_max=None, lag_max=None, predict=None, max_steps=2_000_000, dt=PAPER_DT,
           memory_budget=4e9, queue=None):
    """The EPM's methods for :func:`jaxyield._runner.run_point`."""
    from ._runner import Solved, keys_for, run_seeds

    if queue is not None and method != "fast":
        raise ValueError("queue applies to method='fast' only")

    n, m, chunk = _check_sizes(20 if streamlines is None else streamlines, elements, chunk)
    if method == "meanfield":
        from ._epm_meanfield import meanfield_curve

        strain, stress = (np.asarray(a) for a in meanfield_curve(
            float(p.gdot), p.ltilde, strain_max, w=float(p.w), eta=p.eta, tau0=float(p.tau0),
            dstrain=DSTRAIN if dstrain is None else dstrain))
        status = Status.OK if np.all(np.isfinite(stress)) else Status.NONFINITE
        curves = Curves(strain, stress[None], np.zeros((1, strain.shape[0])),
                        np.array([strain.shape[0] - 1], np.int64), np.array([status], np.int32))
        steady, settled = meanfield_steady(strain, stress)
        return Solved(curves, dict(homogeneous=True, method="meanfield", streamlines=1, elements=0), 0.0,
                      steady=steady, steady_settled=settled,
                      steady_source="Hann mean over the second half of the window")
    if method == "master":
        n_per_lc = 1000
        cap = _master_cap(strain_max, n_per_lc, float(p.lc))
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
        return Solved(curves, dict(homogeneous=True, method="master", streamlines=1, elements=0), comp,
                      steady=steady_value(p))
    strain, t_real = save_grid(strain_max, DSTRAIN if dstrain is None else dstrain, CAPACITY)
    keys = keys_for(seed, seeds)
    core = "fast" if method == "fast" else "paper"
    if core == "fast":
        opts = dict(FAST_DEFAULTS, **_ensemble.fast_options(h_max=h_max, dl_max=dl_max, lag_max=lag_max,
                                                            predict=predict),
                    max_steps=V.integer("max_steps", max_steps, lo=1, hi=2**31 - 2), queue=_ensemble_fast.queue_that_runs(queue))
    else:
        opts = dict(chunk=chunk, dt=V.number("dt", dt, lo=0, lo_open=True))
        check_paper_stability(p, opts["dt"])
    one = lambda q, k, s: solve_epm(q, k, s, streamlines=n, elements=m, method=core,
                                    homogeneous=homogeneous, **opts)
    state = (36 if core == "fast" else 40) * n * m
    budget = V.number("memory_budget", memory_budget, lo=state)
    batch = seeds if core == "fast" else batch_size(seeds, state, budget)
    curves, comp = run_seeds("epm-" + core, (n, m, homogeneous) + tuple(sorted(opts.items())), one, p, keys,
                             strain, batch, _ensemble.FAST_COMPILER_OPTIONS if core == "fast" else None,
                             sequential=core == "fast")
    cfg = dict(homogeneous=homogeneous, method=method, streamlines=n, elements=m)
    if core == "fast":
        cfg.update(queue=opts["queue"])
    return Solved(trim(curves, t_real), cfg, comp, steady=None)


