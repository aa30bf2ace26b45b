"""SGR as a model: its kernel :func:`solve_sgr` (the fast stepper's settings, the yield
queue), default windows, costs, the sweep hooks and the runner of its methods."""

from __future__ import annotations


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _ensemble, _ensemble_fast
from .. import _validate as V
from .._ensemble import FAST_COMPILER_OPTIONS
from .._runtime import check_strain, require_x64, save_grid, x64
from ..results import trim
from .laws import sgr_law, trap_law
from .params import CAPACITY, DSTRAIN, PAPER_DT, PROTOCOL_PARAMS, SGRParams
from .renewal import homogeneous_curves, renewal_moments, steady_value


# The fast method's SGR defaults, as the EPM's (jaxyield.epm.FAST_DEFAULTS): steps of up to
# h_max = 10 tau0 and 0.01 strain on any streamline, with the step's stress jumps predicted
# in its force balance.  Against a fine run (dl_max 1e-3, h_max 1) as close as the earlier
# default (dl_max 0.0025 without prediction) in 3-4x fewer steps (docs/models/sgr.md, speed
# against error).
FAST_DEFAULTS = dict(h_max=10.0, dl_max=0.01, lag_max=0.0025, predict=0.3)

# Ageing (thermal) takes smaller steps of stress-drop strain, the same whichever yield
# queue runs: at lag_max 1e-3 both queues are within noise of the paper's scheme in S_max
# and the peak's strain (at 0.0025 too, closer to its edge; docs/models/sgr.md, design
# choices), and the brittle drop of an old sample is resolved more finely.  At slow shear
# lag_max never binds.
AGE_FAST_DEFAULTS = dict(FAST_DEFAULTS, lag_max=1e-3)

# The yield queue of every protocol: "auto" runs the native kernel where it can run
# (jaxyield._native: installed, on the CPU), else the XLA queue.  Both follow one law with
# one set of step settings; only the random streams differ.
AGE_QUEUE = _ensemble_fast.DEFAULT_QUEUE


def _check_queue(p, method, queue):
    """ValueError for a yield queue given where none applies (the fast method has one)."""
    if queue is not None and method != "fast":
        raise ValueError("queue applies to method='fast' only")


def fast_config(p, fast):
    """The fast method's resolved settings for a run of ``p`` with the given options (dict;
    None or absent: the default): h_max, dl_max, lag_max, predict from FAST_DEFAULTS
    (ageing: AGE_FAST_DEFAULTS, whichever queue), and the queue that runs ("native" or
    "xla", from ``queue``, default AGE_QUEUE).  ValueError for an unknown queue or native
    where it cannot run."""
    fast = {k: v for k, v in fast.items() if v is not None}
    queue = fast.pop("queue", None)
    defaults = AGE_FAST_DEFAULTS if p.protocol == "age" else FAST_DEFAULTS
    return {**defaults, **fast, "queue": _ensemble_fast.queue_that_runs(AGE_QUEUE if queue is None else queue)}


def solve_sgr(p: SGRParams, key, strain, *, method="fast", streamlines=20, elements=80_000,
              homogeneous=False, dt=PAPER_DT, chunk=512, **fast):
    """One banded (or homogeneous-ensemble) SGR run; :class:`jaxyield.Curves` saved at
    ``strain`` with B = std_y(gdot_n)/gdot.  method "fast" (ours, the ensemble core's
    active-set stepper, at any x; options as for the EPM) or
    "paper" (fixed Dt = ``dt``; every protocol, any x).  Fast options default to
    FAST_DEFAULTS.  Not jitted itself (use :func:`jaxyield.epm_jit` for the fast method)."""
    require_x64("solve_sgr")
    n, m, chunk = _ensemble.check_sizes(streamlines, elements, chunk)
    check_strain(strain)
    strain = jnp.asarray(strain, jnp.float64)
    law = sgr_law(p)
    if method == "fast":
        cfg = tuple(sorted(fast_config(p, fast).items()))
        curves = _ensemble.fast_solver(n, m, homogeneous, cfg)(p, law, key, strain)
    else:
        V.choice("method", method, ("fast", "paper"))
        if fast:
            raise ValueError(f"options {sorted(fast)} apply to method='fast' only")
        _ensemble.check_paper_stability(p, dt)
        curves, _ = _ensemble.solve_paper(p, law, key, strain, n, m, homogeneous, dt, chunk)
    return eqx.tree_at(lambda c: c.banding, curves, jnp.sqrt(curves.banding))


PAST_PEAK = 3.0  # athermal windows end max(PAST_PEAK, peak) past the renewal curve's first peak
PAST_PEAK_AGE = 2.0  # ageing windows end PAST_PEAK_AGE past it (docs/models/sgr.md: where S_max and B_max fall)


def default_strain_max(p: SGRParams):
    """Window past the peak and the drop: max(3, 8 gdot tau0) + 2 sqrt(2 <E>/k), <E> the mean trap depth at
    the start of shear (thresholds sqrt(2E) set where the first yield wave comes), and at
    most peak + max(3, peak) (athermal protocols) or peak + 2 (ageing), peak the strain of
    the renewal curve's first peak at this gdot.  In banded runs S_max and B_max come
    within 1.4 of the banded peak for the athermal protocols (x0 = 1.1 ... 1.5, gdot =
    1e-3 ... 0.1), whose deep quenches and slow cooling peak late.  In ageing (x = 0.3,
    t_w = 1e1 ... 1e10, gdot = 1e-4 ... 0.1, M = 8000) every S_max comes within 0.8 of the
    renewal peak and, where S_max > 2, B_max within 0.5 (docs/models/sgr.md).  A young (ductile)
    sample's B_max is the largest fluctuation of its steady flow, so any window sets it."""
    with x64():
        mean = float(_law_mean(p))
        # at fast shear an element strains gdot tau0 past its threshold before it yields
        wide = float(max(3.0, 8.0 * float(p.gdot) * float(p.tau0)) + 2.0 * np.sqrt(2.0 * mean / p.G))
        pk, found = (float(v) for v in _renewal_peak(p, jnp.float64(wide / (_PEAK_POINTS - 1))))
    past = PAST_PEAK_AGE if p.protocol == "age" else max(PAST_PEAK, pk)
    return min(wide, pk + past) if found else wide


def run_cost(p: SGRParams, strain_max):
    """Relative cost of one banded run of the fast method (for ordering a sweep: the dear
    runs start first, so the devices' last runs are short ones): the strain window times
    (gdot tau0)^(-x).  At x > 0 the cost follows the thermal hops, and an element in
    steady flow hops about (gdot tau0)^(-x) times a unit of strain (trap times ~ tau^(-1-x),
    cut off at the strain-driven 1/gdot); at x = 0 it is the window (yields ~ strain).
    Measured at M = 80000: gdot = 1e-4 70 s, 1e-2 13 s a run at like windows (ratio 5.4;
    this predicts 4.0)."""
    x = float(p.x) if p.protocol == "age" else 0.0
    return float(strain_max) * max(float(p.gdot) * float(p.tau0), 1e-12) ** (-x)


_law_mean = jax.jit(lambda p: trap_law(p).mean())  # compiled once per protocol
_PEAK_POINTS = 1025


@jax.jit
def _renewal_peak(p, du):
    """(strain of the first peak, found) of the renewal curve on _PEAK_POINTS points of du."""
    from ..observables import first_peak

    m1 = renewal_moments(p, _PEAK_POINTS, du, second=False)[0]
    _, at, found = first_peak(du * jnp.arange(_PEAK_POINTS, dtype=jnp.float64), m1)
    return at, found


def reported(protocol):
    """The parameters a run's summary reports (each protocol its own)."""
    return ("gdot",) + PROTOCOL_PARAMS[protocol] + ("eta", "w", "delta")


def member_bytes(method, streamlines, options, capacity):
    """Memory of a sweep member [bytes] and the part paid once per device: the ensemble
    core's, plus 4 bytes an element of per-element thresholds."""
    return _ensemble.member_bytes(method, streamlines, options, capacity, per_element_bytes=4)


def resolve_sweep_options(p, method, options):
    """A sweep's options with the fast method's step settings resolved (:func:`fast_config`),
    so that a store records them and is not resumed with other ones, and the yield queue
    made explicit ("native" or "xla"; recorded, not part of the store's physics)."""
    if method != "fast":
        return options
    step = {k: options.get(k) for k in (*FAST_DEFAULTS, "queue")}
    return dict(options, **fast_config(p, step))


def check_sweep(p, method, streamlines, options):
    """ValueError where a sweep's settings cannot run (checked once, before tracing)."""
    _ensemble.check_sizes(streamlines, options.get("elements", 80_000), options.get("chunk"))
    if method == "paper":
        _ensemble.check_paper_stability(p, V.number("dt", options.get("dt", PAPER_DT), lo=0, lo_open=True))
    else:  # options of the other scheme are refused by models.check_applies
        _ensemble.fast_options(**{k: options.get(k) for k in ("h_max", "dl_max", "lag_max", "predict")})
    _check_queue(p, method, options.get("queue"))
    if options.get("queue") is not None:
        _ensemble_fast.resolve_queue(options["queue"])


HOMOGENEOUS_METHODS = ("renewal", "fast", "paper")


def run_sgr(gdot, annealing=None, *, protocol=None, **kw):
    """Run SGR at one state point over ``seeds`` ensembles; returns a :class:`jaxyield.Run`.
    protocol age (tw, x), cool (alpha, x0) or quench (x0); ``annealing`` is the protocol's
    own parameter.  Banded: method "fast" (ours, the default) or "paper" (Dt = ``dt``).
    homogeneous=True: method "renewal" (default; the deterministic curve, any x, see
    :func:`homogeneous_curves`), or the ensemble with gdot_n = gdot ("fast", "paper").
    queue (fast method): None or "auto" (the default: the C++ yield queue of
    :mod:`jaxyield._native` where it can run, else the XLA one), "native" or "xla" (the
    chunked loop); the step settings are the same for both.
    ``config`` records the queue that ran and the resolved step settings."""
    from ..models import get_model, run

    model = get_model("sgr").variant(protocol)
    if annealing is None:
        annealing = kw.pop(model.annealing, None)
    elif kw.get(model.annealing) is not None:
        raise ValueError(f"give {model.annealing} once (as annealing or by name)")
    return run(model, gdot, annealing, **kw)


def runner(model, p, *, homogeneous, method, seeds, seed, strain_max, dstrain, streamlines, elements=80_000,
           dt=PAPER_DT, chunk=512, h_max=None, dl_max=None, lag_max=None, predict=None, max_steps=2_000_000,
           memory_budget=4e9, queue=None):
    """SGR's methods for :func:`jaxyield._runner.run_point`."""
    from .._runner import Solved, deterministic_curve, keys_for, run_seeds

    n, m, chunk = _ensemble.check_sizes(20 if streamlines is None else streamlines, elements, chunk)
    _check_queue(p, method, queue)
    ds = DSTRAIN if dstrain is None else dstrain
    strain, t_real = save_grid(strain_max, ds, CAPACITY)
    cfg = dict(protocol=p.protocol, homogeneous=homogeneous, method=method, streamlines=n, elements=m)
    if method == "renewal":
        curves, comp = deterministic_curve("sgr-renewal", (), homogeneous_curves, p, strain, t_real)
        cfg.update(streamlines=1, elements=0)
        return Solved(curves, cfg, comp, steady=steady_value(p))
    keys = keys_for(seed, seeds)
    if method == "fast":
        opts = fast_config(p, dict(_ensemble.fast_options(h_max=h_max, dl_max=dl_max, lag_max=lag_max,
                                                          predict=predict), queue=queue))
        opts["max_steps"] = V.integer("max_steps", max_steps, lo=1, hi=2**31 - 2)
        cfg.update(opts)
        batch = seeds
    else:
        opts = dict(chunk=chunk, dt=V.number("dt", dt, lo=0, lo_open=True))
        _ensemble.check_paper_stability(p, opts["dt"])
        state = 56 * n * m
        batch = max(1, min(seeds, int(V.number("memory_budget", memory_budget, lo=state) // state)))
    one = lambda q, k, s: solve_sgr(q, k, s, streamlines=n, elements=m, method=method,
                                    homogeneous=homogeneous, **opts)
    curves, comp = run_seeds("sgr-" + method, (n, m, homogeneous) + tuple(sorted(opts.items())), one, p, keys,
                             strain, batch, FAST_COMPILER_OPTIONS if method == "fast" else None,
                             sequential=method == "fast")
    return Solved(trim(curves, t_real), cfg, comp)
