"""Gradient-based fits (optax): the annealing that gives a target stress overshoot.

The overshoot is differentiable: the homogeneous peak is located precisely (the root of
d_t Sigma, found by diffrax's event handling with a Newton root finder on the dense
solution, not the max over save points).  Its derivative is forward mode through that
one solve (diffrax ForwardMode): at the peak d_t Sigma = 0, so the event time's own
derivative drops out (envelope theorem).  :func:`forward_grad` hands that forward-mode
gradient to reverse mode (jax.grad, optax) through a custom VJP: a gradient costs one solve
with a tangent per parameter, about 1.6-1.9x the value alone (make bench-fit).

(a) :func:`fit_overshoot`: the annealing parameter (fluidity: tw, fitted in log tw) giving
a target ``peak`` or ``overshoot`` (peak - steady stress) at each of a row of gdot values:
a coarse scan of the parameter range for a bracket and the starting point, then optax
L-BFGS (backtracking line search) on 0.5 (log q - log target)^2, every member in one vmapped,
compiled step, until |achieved - target| <= rtol * target.
"""

from __future__ import annotations

import dataclasses
import math
import time

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from . import _validate as V
from . import fluidity as fl
from . import sgr as _sgr
from ._epm_master import master_equation_curve, steady_stress_renewal
from .observables import first_peak
from ._runtime import _key as _runtime_key
from ._runtime import compiled, compiled_together, x64

__all__ = ["FitResult", "fit_overshoot", "fluidity_peak", "forward_grad", "PEAK_QUANTITIES"]

PEAK_QUANTITIES = ("peak", "overshoot")
RTOL_ODE = 1e-12  # the peak to ~1e-9 relative (against the closed form)
STRAIN_CAP = 400.0  # the peak is searched up to this strain (it lies at ~1.5 log(gdot tw) + O(1))


# --------------------------------------------------------------------------- fluidity

def _fl_vf(t, y, p):
    sigma, u = y
    f, g = fl.local_rates(p.gdot, sigma, jnp.exp(u), p)
    return (f, g * jnp.exp(-u))


def _fl_y0(p):
    return (jnp.zeros((), jnp.float64), jnp.log(p.tw))


# The homogeneous system is not stiff (see jaxyield.fluidity.solve_homogeneous): Tsit5
# against Kvaerno5 (Chord root finder) gave peaks 1e-11 instead of 1e-9 from the closed
# form, 10x faster solves, half the compile time of a curve fit (docs/fitting.md), with the
# same step cap as the model's solve (fl.DSTRAIN_MAX strain).
_SOLVER = dfx.Tsit5()
DSTRAIN_MAX = fl.DSTRAIN_MAX


def _controller(p):
    return fl.homogeneous_controller(p, RTOL_ODE, RTOL_ODE)


def fluidity_peak(p: fl.FluidityParams):
    """(peak Sigma [G], strain at peak, found) of the homogeneous run: the first
    downcrossing of d_t Sigma = f(sigma, tau), located by diffrax's event handling (Newton
    on the dense solution).  Forward-mode differentiable (jax.jvp / jax.jacfwd: the solve
    uses diffrax's ForwardMode) in every leaf of p; the peak's derivative is exact by the
    envelope theorem (d_t Sigma = 0 there, so the event time's own derivative drops out).
    found False: no overshoot (the stress never falls before STRAIN_CAP, or its peak is
    within 1e-9 of the steady stress, round-off)."""
    cond = lambda t, y, args, **kw: _fl_vf(t, y, args)[0]
    ev = dfx.Event(cond, root_finder=optx.Newton(rtol=1e-13, atol=1e-13), direction=False)
    t_cap = STRAIN_CAP / p.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_fl_vf), _SOLVER, 0.0, t_cap, None, _fl_y0(p), args=p,
        saveat=dfx.SaveAt(t1=True), stepsize_controller=_controller(p),
        max_steps=20_000, event=ev, throw=False, adjoint=dfx.ForwardMode())
    t = jax.lax.stop_gradient(sol.ts[-1])
    peak = sol.ys[0][-1] + p.eta * p.gdot
    # near the steady state d_t Sigma is round-off and can cross zero: an overshoot is one
    # that stands above the steady stress by more than that
    ss = fl.steady_stress_exact(p)
    found = (sol.result == dfx.RESULTS.event_occurred) & (t < t_cap) & (peak - ss > 1e-9 * ss)
    return peak, p.gdot * t, jax.lax.stop_gradient(found)


def _fl_quantity(gdot, theta, over, fixed):
    """(peak - over * steady stress, found): over = 0 the peak, 1 the overshoot [G]."""
    p = fl.FluidityParams(gdot=gdot, tw=jnp.exp(theta), **fixed)
    peak, _, found = fluidity_peak(p)
    return peak - over * fl.steady_stress_exact(p), found | (over == 0)


def forward_grad(fn):
    """fn(theta, *args) -> scalar, forward-mode differentiable in theta (a scalar or 1-D
    array), as a function that reverse mode (jax.grad, optax) differentiates through its
    forward-mode gradient: one solve with len(theta) tangents, instead of a reverse pass
    through the adaptive solver.  No gradient flows to args."""

    @jax.custom_vjp
    def f(theta, *args):
        return fn(theta, *args)

    def fwd(theta, *args):
        flat = jnp.reshape(theta, (-1,))
        basis = jnp.eye(flat.shape[0], dtype=flat.dtype)
        g = lambda x: fn(jnp.reshape(x, jnp.shape(theta)), *args)
        value, jac = jax.vmap(lambda e: jax.jvp(g, (flat,), (e,)), out_axes=(None, 0))(basis)
        return value, (jnp.reshape(jac, jnp.shape(theta)), args)

    def bwd(res, ct):
        jac, args = res
        return (ct * jac,) + tuple(jax.tree_util.tree_map(jnp.zeros_like, args))

    f.defvjp(fwd, bwd)
    return f


# --------------------------------------------------------------------------- EPM and SGR

# The EPM's and SGR's deterministic homogeneous curves come on strain grids (the master
# equation's h = l_c/1000; the renewal curve's SGR_DSTRAIN below); their
# overshoot is the curve's first local maximum refined by a parabola (first_peak), a
# smooth function of the parameters (gradients by forward mode through the solve).
EPM_STRAIN = 3.0     # the EPM's first peak lies before l_c + a few 1/k (l_c = sqrt 2)
# the renewal curve's grid in fits: the athermal curves are smooth (peaks the same to 1e-4
# relative at 0.01 and 0.0025); ageing's thermal survival at slow shear needs the finer one
SGR_DSTRAIN = {"age": 0.005, "cool": 0.01, "quench": 0.01}
SGR_STRAIN = {"age": 8.0, "cool": 8.0, "quench": 16.0}  # windows past the first peak over the fit ranges


def _grid_quantity(strain, sig, ss, over):
    """(first peak - over * ss, found) of a curve on a grid: found when it has a first
    peak standing above the steady stress ss by more than round-off (always, for over = 0)."""
    peak, _, found = first_peak(strain, sig)
    found = found & (peak - ss > 1e-9 * ss)
    return peak - over * ss, found | (over == 0)


def _epm_quantity(gdot, theta, over, fixed):
    """EPM: (peak - over * steady stress, found) of the master-equation curve at
    ltilde = exp(-theta) (theta grows with annealing)."""
    strain, sig = master_equation_curve(gdot, jnp.exp(-theta), EPM_STRAIN, eta=fixed["eta"], tau0=fixed["tau0"])
    return _grid_quantity(strain, sig, steady_stress_renewal(gdot, eta=fixed["eta"], tau0=fixed["tau0"]), over)


def _sgr_quantity(protocol):
    """SGR (one protocol): (peak - over * steady stress, found) of the renewal curve."""
    to_params = {
        "age": lambda th, f: dict(tw=jnp.exp(th), x=f["x"]),
        "cool": lambda th, f: dict(alpha=jnp.exp(-th), x0=f["x0"]),
        "quench": lambda th, f: dict(x0=1.0 + jnp.exp(-th)),
    }[protocol]
    du = SGR_DSTRAIN[protocol]
    n = int(round(SGR_STRAIN[protocol] / du)) + 1

    def q(gdot, theta, over, fixed):
        p = _sgr.SGRParams(gdot=gdot, eta=fixed["eta"], tau0=fixed["tau0"], protocol=protocol,
                           **to_params(theta, fixed))
        strain = du * jnp.arange(n, dtype=jnp.float64)
        sig = _sgr.homogeneous_curves(p, strain).stress
        # the steady stress converged to 1e-5 at 2001 points (exponential integration)
        return _grid_quantity(strain, sig, _sgr.steady_stress(p, n_points=2001), over)

    return q


# --------------------------------------------------------------------------- registry of fits

@dataclasses.dataclass(frozen=True)
class _Target:
    """How one model's annealing parameter is fitted: its name, the fitted variable
    theta = to(value) and back (theta grows with annealing, so the peak grows with it),
    theta's search range, q(gdot, theta, over, fixed) -> (peak - over * steady stress,
    found) (every argument may be traced), and the fixed parameters with their defaults
    and allowed ranges."""

    model: str
    parameter: str
    to: object
    back: object
    lo: float
    hi: float
    quantity: object
    fixed: dict  # name -> (default, lo, hi, lo_open)

    @property
    def fixed_names(self):
        return tuple(self.fixed)

    def value_range(self):
        a, b = float(self.back(self.lo)), float(self.back(self.hi))
        return min(a, b), max(a, b)

    def check_fixed(self, given):
        """The fixed parameters (defaults completed), validated: ValueError naming any
        unknown or out-of-range one."""
        bad = sorted(set(given) - set(self.fixed))
        if bad:
            raise ValueError(f"unknown parameter(s) {', '.join(bad)} for {self.model} "
                             f"(allowed: {', '.join(self.fixed)})")
        out = {}
        for k, (default, lo, hi, lo_open) in self.fixed.items():
            v = given.get(k)
            out[k] = jnp.float64(default if v is None else V.number(k, v, lo=lo, hi=hi, lo_open=lo_open))
        return out


_POS = (0.0, 1e12, True)   # > 0
_ETA = (0.05, 0.0, 1e6, True)
_TARGETS = {
    "fluidity": _Target("fluidity", "tw", np.log, np.exp, math.log(1.0), math.log(1e30), _fl_quantity,
                        dict(eta=_ETA, l0=(1e-3, 0.0, 1e3, False), delta=(0.01, 0.0, 1e3, False),
                             G=(1.0, *_POS), tau0=(1.0, *_POS))),
    # ltilde from 0.6 (barely annealed) to 5e-3 (deeply annealed); theta = -log ltilde.  Above
    # ~0.65 the first peak rises again (at gdot = 1e-4): the mass that starts above threshold
    # resets to l = 0 at once and reaches l_c as one pulse, so the peak is not monotone there.
    "epm": _Target("epm", "ltilde", lambda v: -np.log(v), lambda th: np.exp(-th), -math.log(0.6),
                   -math.log(5e-3), _epm_quantity, dict(eta=_ETA, tau0=(1.0, *_POS))),
    "sgr-age": _Target("sgr-age", "tw", np.log, np.exp, math.log(1.0), math.log(1e20), _sgr_quantity("age"),
                       dict(x=(0.3, 0.0, 10.0, False), eta=_ETA, tau0=(1.0, *_POS))),
    # cooling rates 1e2 ... 1e-6 (theta = -log alpha); x0 of the equilibrium start
    "sgr-cool": _Target("sgr-cool", "alpha", lambda v: -np.log(v), lambda th: np.exp(-th), -math.log(1e2),
                        -math.log(1e-6), _sgr_quantity("cool"),
                        dict(x0=(5.0, 1.0, 1e6, True), eta=_ETA, tau0=(1.0, *_POS))),
    # quench temperatures 101 ... 1.01 (theta = -log(x0 - 1))
    "sgr-quench": _Target("sgr-quench", "x0", lambda v: -np.log(v - 1.0), lambda th: 1.0 + np.exp(-th),
                          -math.log(100.0), -math.log(0.01), _sgr_quantity("quench"),
                          dict(eta=_ETA, tau0=(1.0, *_POS))),
}


def fit_models():
    """The names fit_overshoot takes (SGR: ``sgr`` with a protocol, or ``sgr-<protocol>``)."""
    return tuple(dict.fromkeys(name.partition("-")[0] for name in _TARGETS))


def _target(model, protocol=None):
    if model == "sgr":
        protocol = V.choice("protocol", "quench" if protocol is None else protocol, _sgr.PROTOCOLS)
        model = f"sgr-{protocol}"
    elif protocol is not None and not str(model).startswith("sgr-"):
        raise ValueError(f"protocol applies to model sgr only (got model {model!r})")
    if model not in _TARGETS:
        raise ValueError(f"model must be one of {', '.join(fit_models())} for fit overshoot (got {model!r})")
    return _TARGETS[model]


@dataclasses.dataclass
class FitResult:
    """A row of overshoot fits (numpy arrays over gdot)."""

    model: str
    quantity: str
    parameter: str
    gdot: np.ndarray
    target: np.ndarray
    value: np.ndarray        # the fitted parameter (e.g. tw [tau0])
    achieved: np.ndarray     # the quantity at value
    iterations: np.ndarray
    converged: np.ndarray
    rtol: float
    wall_s: float
    compile_s: float
    protocol: str = None     # SGR's preparation protocol (None for the other models)

    def summary(self, i=None):
        """JSON-ready dict (lists over gdot, or one point with i)."""
        pick = (lambda a: a.tolist()) if i is None else (lambda a: a[i].item())
        extra = {} if self.protocol is None else dict(protocol=self.protocol)
        return dict(model=self.model, **extra, gdot=pick(self.gdot), quantity=self.quantity, target=pick(self.target),
                    parameter=self.parameter, value=pick(self.value), achieved=pick(self.achieved),
                    rel_err=pick(np.abs(self.achieved - self.target) / self.target),
                    iterations=pick(self.iterations), converged=pick(self.converged), rtol=self.rtol,
                    wall_s=self.wall_s, compile_s=self.compile_s)


SCAN_POINTS = 17


def _lbfgs():
    """optax L-BFGS with a backtracking (Armijo) line search: as few iterations as the
    default zoom search on these fits, and a third less compilation (one call site of the
    loss's value and gradient in the search instead of two)."""
    return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=20,
                                                                        store_grad=True))


def _bracket(spec, g, target, over, fixed):
    """theta0 (log-linear interpolation on a coarse scan of theta's range) and whether the
    target lies inside what the range reaches."""
    grid = jnp.linspace(spec.lo, spec.hi, SCAN_POINTS)
    qs, found = jax.vmap(lambda th: spec.quantity(g, th, over, fixed))(grid)
    qs = jnp.where(found, qs, 0.0)
    above = qs >= target
    reachable = above[-1] & ~above[0]
    j = jnp.clip(jnp.argmax(above), 1, SCAN_POINTS - 1)  # first grid value at or above target
    lq = lambda a: jnp.log(jnp.maximum(a, 1e-300))
    w = (lq(target) - lq(qs[j - 1])) / (lq(qs[j]) - lq(qs[j - 1]))
    return grid[j - 1] + jnp.clip(w, 0.0, 1.0) * (grid[j] - grid[j - 1]), reachable


def _fitter(spec):
    """(init, step, evaluate) of one member's L-BFGS on 0.5 (log q - log target)^2; all
    their arguments arrays (one compilation a model and row length)."""
    q = forward_grad(lambda th, g, over, fixed: spec.quantity(g, th, over, fixed)[0])
    opt = _lbfgs()

    def loss(th, g, target, over, fixed):
        return 0.5 * (jnp.log(jnp.maximum(q(th, g, over, fixed), 1e-300)) - jnp.log(target)) ** 2

    def init(g, target, over, fixed):
        th, reachable = _bracket(spec, g, target, over, fixed)
        return th, opt.init(th), reachable

    def step(th, state, g, target, over, fixed):
        lf = lambda x: loss(x, g, target, over, fixed)
        val, grad = optax.value_and_grad_from_state(lf)(th, state=state)
        upd, state = opt.update(grad, state, th, value=val, grad=grad, value_fn=lf)
        return jnp.clip(optax.apply_updates(th, upd), spec.lo, spec.hi), state

    def evaluate(th, g, target, over, rtol, fixed):
        achieved, found = spec.quantity(g, th, over, fixed)
        return achieved, (jnp.abs(achieved - target) <= rtol * target) & found

    return init, step, evaluate


def _keep_live(live, new, old):
    """new where the member (leading axis) is still live, else old."""
    return jnp.where(jnp.reshape(live, live.shape + (1,) * (new.ndim - 1)), new, old)


_STATE_SHAPES = {}  # the shapes of a fit's (theta, optimiser state), by its init's compile key


def _padded(n):
    """Row length compiled for n members: 4, 8, 16, ... (so rows of other lengths reuse it)."""
    return max(4, 1 << (n - 1).bit_length())


def fit_overshoot(model, gdot, target, *, quantity="peak", rtol=1e-6, max_iter=30, protocol=None, **fixed):
    """The annealing parameter giving a homogeneous ``quantity`` (peak stress or overshoot
    = peak - steady stress, [G]) equal to ``target`` at each gdot (scalar or 1-D);
    returns a :class:`FitResult`.  The row's members step together (one compiled, vmapped
    L-BFGS step; rows padded to 4, 8, 16, ... members share it, as do both quantities,
    every rtol and every value of the fixed parameters).  Models and their parameter:
    fluidity tw; epm ltilde (the master equation); sgr with protocol age (tw), cool
    (alpha) or quench (x0; the default protocol) on the renewal curve.  fixed: the model's
    other parameters (fluidity: eta, l0, delta, G, tau0; epm: eta, tau0; sgr: eta, tau0,
    and x for age, x0 for cool).  ValueError for a
    target outside what the parameter's range reaches (below the steady stress, or above
    the most-annealed sample's); a member that does not meet rtol in max_iter
    iterations comes back with converged False."""
    spec = _target(model, protocol)
    model = spec.model
    name, _, protocol = model.partition("-")
    quantity = V.choice("quantity", quantity, PEAK_QUANTITIES)
    rtol = V.number("rtol", rtol, lo=1e-12, hi=0.1)
    max_iter = V.integer("max_iter", max_iter, lo=1, hi=1000)
    with x64():
        fx = spec.check_fixed(fixed)
        try:
            g = np.atleast_1d(np.asarray(gdot, np.float64))
        except (TypeError, ValueError):
            raise ValueError(f"gdot must be a number or a 1-D list of numbers (got {gdot!r})") from None
        if g.ndim != 1 or g.size == 0:
            raise ValueError("gdot must be a number or a non-empty 1-D list")
        g = np.array([V.number("gdot", x, lo=0, lo_open=True) for x in g])
        tg = np.broadcast_to(np.asarray(target, np.float64), g.shape).copy()
        for x in tg:
            V.number("target", x, lo=0, lo_open=True)
        t0 = time.perf_counter()
        n, m = g.size, _padded(g.size)
        pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], m - n)]))
        G, T = pad(g), pad(tg)
        O = jnp.full((m,), 1.0 if quantity == "overshoot" else 0.0)
        R = jnp.full((m,), rtol)
        init, step, evaluate = _fitter(spec)
        v_init = jax.vmap(init, (0, 0, 0, None))
        v_step = jax.vmap(step, (0, 0, 0, 0, 0, None))
        v_eval = jax.vmap(evaluate, (0, 0, 0, 0, 0, None))
        # the three compile side by side (the step's state shapes from tracing init alone)
        shape_key = _runtime_key(f"fit-{model}-init", (), (G, T, O, fx))
        if shape_key not in _STATE_SHAPES:
            _STATE_SHAPES[shape_key] = jax.eval_shape(v_init, G, T, O, fx)[:2]
        th_s, state_s = _STATE_SHAPES[shape_key]
        (c_init, c1), (c_step, c2), (c_eval, c3) = compiled_together(
            (f"fit-{model}-init", (), v_init, (G, T, O, fx)),
            (f"fit-{model}-step", (), v_step, (th_s, state_s, G, T, O, fx)),
            (f"fit-{model}-eval", (), v_eval, (th_s, G, T, O, R, fx)))
        th, state, reachable = c_init(G, T, O, fx)
        if not bool(np.all(np.asarray(reachable)[:n])):
            i = int(np.argmin(np.asarray(reachable)[:n]))
            lo, hi = spec.value_range()
            raise ValueError(f"target={tg[i]:g} ({quantity}) is not reached at gdot={g[i]:g} for {spec.parameter} "
                             f"in [{lo:g}, {hi:g}] (below the steady stress, or above the most annealed sample's)")
        achieved, ok = c_eval(th, G, T, O, R, fx)
        it = np.zeros(m, np.int64)
        while not bool(jnp.all(ok | ~reachable)) and it.max() < max_iter:
            new_th, new_state = c_step(th, state, G, T, O, fx)
            live = ~(ok | ~reachable)
            th = _keep_live(live, new_th, th)
            state = jax.tree_util.tree_map(lambda x, y, lv=live: _keep_live(lv, x, y), new_state, state)
            it += np.asarray(live)
            achieved, ok = c_eval(th, G, T, O, R, fx)
        th, achieved, ok, reachable, it = (np.asarray(a)[:n] for a in (th, achieved, ok, reachable, it))
        comp = max(c1, c2, c3)  # each: seconds until it was ready
        wall = time.perf_counter() - t0
    return FitResult(name, quantity, spec.parameter, g, tg, spec.back(th), achieved, it, ok, rtol, wall, comp,
                     protocol or None)


# --------------------------------------------------------------------------- (b) curve fits

# fitted parameters of the homogeneous fluidity curve, each in log space within these
# bounds (a sigmoid reparametrisation: the optimiser's variable is unbounded)
CURVE_PARAMS = {"fluidity": dict(tw=(1e-3, 1e30), eta=(1e-6, 10.0), G=(1e-6, 1e6), tau0=(1e-6, 1e6),
                                 gdot=(1e-12, 10.0))}
CURVE_PARAMS["epm"] = dict(ltilde=(1e-3, 3.0), eta=(1e-6, 10.0), tau0=(1e-6, 1e6), gdot=(1e-12, 10.0))
# SGR, one entry a protocol (its renewal curve); x0 > 1 in log space from just above 1
CURVE_PARAMS["sgr-age"] = dict(tw=(1e-2, 1e20), x=(1e-3, 3.0), eta=(1e-6, 10.0), tau0=(1e-6, 1e6),
                               gdot=(1e-12, 10.0))
CURVE_PARAMS["sgr-cool"] = dict(alpha=(1e-6, 1e2), x0=(1.01, 100.0), eta=(1e-6, 10.0), tau0=(1e-6, 1e6),
                                gdot=(1e-12, 10.0))
CURVE_PARAMS["sgr-quench"] = dict(x0=(1.001, 1000.0), eta=(1e-6, 10.0), tau0=(1e-6, 1e6), gdot=(1e-12, 10.0))
CURVE_DEFAULTS = {"fluidity": dict(eta=0.05, G=1.0, tau0=1.0), "epm": dict(eta=0.05, tau0=1.0),
                  "sgr-age": dict(x=0.3, eta=0.05, tau0=1.0), "sgr-cool": dict(x0=5.0, eta=0.05, tau0=1.0),
                  "sgr-quench": dict(eta=0.05, tau0=1.0)}
# the parameter a free start is scanned for (when init does not give it), and its scan
CURVE_SCAN = {"fluidity": ("tw", np.logspace(0.0, 20.0, 41)), "epm": ("ltilde", np.logspace(-2.5, 0.4, 30)),
              "sgr-age": ("tw", np.logspace(0.0, 16.0, 33)), "sgr-cool": ("alpha", np.logspace(-5.0, 1.5, 27)),
              "sgr-quench": ("x0", 1.0 + np.logspace(-2.0, 2.0, 30))}
CURVE_START = {"tw": 1e6, "ltilde": 0.1, "alpha": 1e-2, "x0": 2.0}
SGR_CURVE_DSTRAIN = 0.005  # the renewal's grid in strain (the data are interpolated on it)
# the curve fit's post-processing (the fitted curve and the Hessian) runs once: compiled
# without LLVM's optimisation (about 1 s less to compile; results equal to ~1e-14)
POST_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def _fl_curve(values, strain):
    """Homogeneous Sigma [G] at the strains (increasing from 0 or more), for the parameter
    dict ``values`` (gdot, tw, eta, G, tau0): diffrax Tsit5, ForwardMode (forward-mode
    differentiable, so jacfwd and its Hessian pass through)."""
    p = fl.FluidityParams(gdot=values["gdot"], tw=values["tw"], eta=values["eta"], G=values["G"],
                          tau0=values["tau0"])
    ts = strain / p.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_fl_vf), _SOLVER, 0.0, ts[-1], None, _fl_y0(p), args=p, saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=_controller(p), max_steps=20_000, throw=False,
        adjoint=dfx.ForwardMode())
    return sol.ys[0] + p.eta * p.gdot, sol.result == dfx.RESULTS.successful


def _epm_curve(values, strain, cap):
    """Homogeneous EPM Sigma [G] (the master equation, solved to the static strain ``cap``)
    at the strains, for the parameter dict (gdot, ltilde, eta, tau0); differentiable."""
    u, sig = master_equation_curve(values["gdot"], values["ltilde"], cap, eta=values["eta"], tau0=values["tau0"])
    out = jnp.interp(strain, u, sig)
    return out, jnp.all(jnp.isfinite(out))


def _sgr_curve(values, strain, protocol, L):
    """Homogeneous SGR Sigma [G] (the renewal curve on L points of SGR_CURVE_DSTRAIN) at the
    strains, for the parameter dict of ``protocol``; differentiable."""
    kw = {k: values[k] for k in _sgr.PROTOCOL_PARAMS[protocol]}
    p = _sgr.SGRParams(gdot=values["gdot"], eta=values["eta"], tau0=values["tau0"], protocol=protocol, **kw)
    du = SGR_CURVE_DSTRAIN
    u = du * jnp.arange(L, dtype=jnp.float64)
    sig = p.G * _sgr.renewal_moments(p, L, du, second=False)[0] + p.eta * p.gdot
    out = jnp.interp(strain, u, sig)
    return out, jnp.all(jnp.isfinite(out))


def _fl_curve_exact(values, strain):
    """Homogeneous Sigma [G] at the strains from the closed form
    (:func:`jaxyield.fluidity.homogeneous_exact`), for the parameter dict of _fl_curve."""
    p = fl.FluidityParams(gdot=values["gdot"], tw=values["tw"], eta=values["eta"], G=values["G"],
                          tau0=values["tau0"])
    out = fl.homogeneous_exact(p, strain)
    return out, jnp.all(jnp.isfinite(out))


CURVE_METHODS = {"fluidity": ("exact", "ode")}  # the first is the default


def _curve_fn(model, strain, method=None):
    """(curve(values, strain) -> (Sigma, ok), its static key) of a curve model."""
    if model == "fluidity":
        return (_fl_curve, "ode") if method == "ode" else (_fl_curve_exact, "exact")
    if model == "epm":
        cap = float(np.ceil(float(np.max(strain)) + 1e-9))
        return (lambda v, s: _epm_curve(v, s, cap)), cap
    if model.startswith("sgr-"):
        L = int(np.ceil(float(np.max(strain)) / SGR_CURVE_DSTRAIN + 1e-9)) + 1
        protocol = model[4:]
        return (lambda v, s: _sgr_curve(v, s, protocol, L)), L
    raise AssertionError(model)


@dataclasses.dataclass
class CurveFit:
    """A fit of model parameters to a measured stress-strain curve."""

    model: str
    free: tuple
    values: dict             # fitted (free) and fixed parameter values
    std: dict                # 1-sigma uncertainty of each free parameter (same units)
    rel_std: dict            # std / value (the std of log value)
    correlation: np.ndarray  # of the free parameters' logs
    rms_residual: float      # [G]
    r2: float
    iterations: int
    converged: bool
    loss: float
    strain: np.ndarray
    stress: np.ndarray       # the data
    fitted: np.ndarray       # the model at the data's strains
    wall_s: float
    protocol: str = None     # sgr: the preparation protocol
    method: str = None       # fluidity: "exact" (closed form) or "ode" (diffrax solve)

    def summary(self):
        extra = {} if self.protocol is None else dict(protocol=self.protocol)
        if self.method is not None:
            extra["method"] = self.method
        return dict(model=self.model, **extra, free=list(self.free), values=self.values, std=self.std, rel_std=self.rel_std,
                    correlation=self.correlation.tolist(), rms_residual=self.rms_residual, r2=self.r2,
                    n_points=int(self.strain.size), iterations=self.iterations, converged=self.converged,
                    loss=self.loss, wall_s=self.wall_s)


def read_curve(path):
    """(strain, stress) from a CSV file of two columns (lines starting with '#' and a
    non-numeric first line are skipped).  ValueError (naming the file) when it is empty,
    malformed, non-finite or its strains do not increase."""
    try:
        with open(path) as fh:
            rows = [ln.strip() for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as e:
        raise ValueError(f"data file {path}: cannot be read ({e.strerror})") from None
    if rows and not rows[0].replace(",", " ").split()[0].lstrip("+-").replace(".", "", 1).replace("e", "", 1) \
            .replace("E", "", 1).lstrip("+-").isdigit():
        rows = rows[1:]  # a header line of names
    data = []
    for i, ln in enumerate(rows):
        parts = [x for x in ln.replace(",", " ").split()]
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise ValueError(f"data file {path}: line {i + 1} of data is not numbers ({ln[:40]!r})") from None
        if len(vals) < 2:
            raise ValueError(f"data file {path}: line {i + 1} of data has {len(vals)} column(s), need strain,stress")
        data.append(vals[:2])
    if not data:
        raise ValueError(f"data file {path}: no data rows")
    a = np.asarray(data, np.float64)
    return check_curve(a[:, 0], a[:, 1], str(path))


def check_curve(strain, stress, what="data"):
    strain, stress = np.asarray(strain, np.float64), np.asarray(stress, np.float64)
    if strain.ndim != 1 or strain.shape != stress.shape or strain.size < 2:
        raise ValueError(f"{what}: strain and stress must be 1-D of equal length >= 2")
    if not (np.all(np.isfinite(strain)) and np.all(np.isfinite(stress))):
        raise ValueError(f"{what}: non-finite values")
    if strain[0] < 0 or np.any(np.diff(strain) <= 0):
        raise ValueError(f"{what}: strains must be >= 0 and strictly increasing")
    return strain, stress


def fit_curve(strain, stress, *, model="fluidity", free=("tw",), init=None, max_iter=200, gtol=1e-9, protocol=None,
              method=None, **fixed):
    """Fit the free parameters of the model's homogeneous curve to (strain, stress) by
    least squares (optax L-BFGS on log parameters within CURVE_PARAMS' bounds); returns a
    :class:`CurveFit` with uncertainties from the Hessian of the loss (autodiff):
    Cov(log theta) = s^2 H^-1, s^2 = sum r^2 / (n - k), H of 0.5 sum r^2.  Models:
    fluidity (the homogeneous curve; tw, eta, G, tau0, gdot), epm (the master equation;
    ltilde, eta, tau0, gdot) and sgr (the renewal curve of ``protocol``: age (tw, x, ...),
    cool (alpha, x0, ...) or quench (x0, ...), each with eta, tau0, gdot).  method
    (fluidity only): "exact" (default; the closed form of the homogeneous curve) or "ode"
    (the diffrax solve of the model's vector field, Tsit5 at rtol 1e-12).  fixed: the
    other parameters (gdot is required, free or fixed; the rest default to the model's).
    init: starting values of free parameters (default: tw, the EPM's ltilde or the SGR
    protocol's annealing, the best of a scan (CURVE_SCAN), the others their defaults)."""
    models = ("fluidity", "epm", "sgr")
    if model not in models:
        raise ValueError(f"model must be one of {', '.join(models)} for fit curve (got {model!r})")
    if model == "sgr":
        protocol = V.choice("protocol", "quench" if protocol is None else protocol, _sgr.PROTOCOLS)
    elif protocol is not None:
        raise ValueError(f"protocol applies to model sgr only (got model {model!r})")
    if model in CURVE_METHODS:
        method = V.choice("method", CURVE_METHODS[model][0] if method is None else method, CURVE_METHODS[model])
    elif method is not None:
        raise ValueError(f"method applies to model fluidity only (got model {model!r})")
    name = model
    model = f"sgr-{protocol}" if model == "sgr" else model
    bounds = CURVE_PARAMS[model]
    free = tuple(free)
    if not free:
        raise ValueError("free must name at least one parameter")
    bad = sorted(set(free) - set(bounds))
    if bad or len(set(free)) != len(free):
        raise ValueError(f"free: unknown or repeated parameter(s) {', '.join(bad) or free} "
                         f"(allowed: {', '.join(bounds)})")
    bad = sorted(set(fixed) - set(bounds))
    if bad:
        raise ValueError(f"unknown parameter(s) {', '.join(bad)} (allowed: {', '.join(bounds)})")
    clash = sorted(set(fixed) & set(free))
    if clash:
        raise ValueError(f"parameter(s) {', '.join(clash)} given both as free and fixed")
    strain, stress = check_curve(strain, stress)
    if strain.size <= len(free):
        raise ValueError(f"need more data points ({strain.size}) than free parameters ({len(free)})")
    values = dict(CURVE_DEFAULTS[model], **{k: V.number(k, v, lo=0, lo_open=True) for k, v in fixed.items()})
    if "gdot" not in values and "gdot" not in free:
        raise ValueError("gdot must be given (fixed) or named free")
    init = dict(init or {})
    for k, v in init.items():
        if k not in free:
            raise ValueError(f"init names {k!r}, which is not free")
        lo, hi = bounds[k]
        V.number(k, v, lo=lo, hi=hi)
    max_iter = V.integer("max_iter", max_iter, lo=1, hi=100_000)
    t0 = time.perf_counter()
    with x64():
        # starting values: init, else the defaults; a free tw without init starts from the
        # best of a scan of log tw (TW_SCAN) with the others at their starting values
        start = {k: float(init[k]) if k in init else float(CURVE_DEFAULTS[model].get(k, CURVE_START.get(k, 1.0)))
                 for k in free}
        if "gdot" in free and "gdot" not in init:
            raise ValueError("init must give gdot when gdot is free")
        scan_name, scan_values = CURVE_SCAN[model]
        scan = free.index(scan_name) if (scan_name in free and scan_name not in init) else -1
        lo = np.log([bounds[k][0] for k in free])
        hi = np.log([bounds[k][1] for k in free])
        x0 = np.log([start[k] for k in free])
        z0 = np.log((x0 - lo) / (hi - x0))  # inverse of the sigmoid map
        fx = {k: jnp.float64(v) for k, v in values.items()}
        S, Y = jnp.asarray(strain), jnp.asarray(stress)
        scale = jnp.float64(np.mean(stress**2))
        curve, ckey = _curve_fn(model, strain, method)
        # the solve and the post-processing (its Hessian) compile side by side
        (exe, _), (post, _) = compiled_together(
            (f"fit-curve-{model}", (free, max_iter, gtol, strain.size, scan, ckey),
             lambda z, s, y, f, sc: _curve_solve(z, s, y, f, free, lo, hi, max_iter, gtol, sc, scan, curve,
                                                 scan_values), (jnp.asarray(z0), S, Y, fx, scale)),
            (f"fit-curve-{model}-post", (free, strain.size, ckey),
             lambda lg, s, y, f: _curve_post(lg, s, y, f, free, curve), (jnp.asarray(x0), S, Y, fx),
             POST_COMPILER_OPTIONS))
        z, it, loss, ok, gnorm = exe(jnp.asarray(z0), S, Y, fx, scale)
        logs = lo + (hi - lo) * jax.nn.sigmoid(z)
        vals = dict(values, **{k: float(np.exp(v)) for k, v in zip(free, np.asarray(logs))})
        pred, solved, H = (np.asarray(a) for a in post(jnp.asarray(logs), S, Y, fx))
        r = pred - stress
        n, k = strain.size, len(free)
        s2 = float(np.sum(r**2)) / max(n - k, 1)
        try:
            cov = s2 * np.linalg.inv(H)
        except np.linalg.LinAlgError:
            cov = np.full((k, k), np.inf)
        sd = np.sqrt(np.abs(np.diag(cov)))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(sd, sd)
    wall = time.perf_counter() - t0
    ss_tot = float(np.sum((stress - stress.mean()) ** 2))
    return CurveFit(name, free, vals, {kk: float(vals[kk] * sd[i]) for i, kk in enumerate(free)},
                    {kk: float(sd[i]) for i, kk in enumerate(free)}, corr, float(np.sqrt(np.mean(r**2))),
                    1.0 - float(np.sum(r**2)) / ss_tot if ss_tot > 0 else float("nan"), int(it),
                    bool(ok) and bool(solved), float(loss), strain, stress, pred, wall, protocol, method)


def _curve_post(logs, strain, stress, fixed, free, curve=_fl_curve):
    """The fitted curve, whether its solve succeeded, and the Hessian of 0.5 sum r^2 in the
    free parameters' logs (forward over forward mode through the solve)."""
    def values(lg):
        return dict(fixed, **{name: jnp.exp(lg[i]) for i, name in enumerate(free)})

    def half_sse(lg):
        return 0.5 * jnp.sum((curve(values(lg), strain)[0] - stress) ** 2)

    pred, ok = curve(values(logs), strain)
    return pred, ok, jax.jacfwd(jax.jacfwd(half_sse))(logs)


TW_SCAN = CURVE_SCAN["fluidity"][1]


def _curve_solve(z0, strain, stress, fixed, free, lo, hi, max_iter, gtol, scale, scan=-1, curve=_fl_curve,
                 scan_values=TW_SCAN):
    """L-BFGS on z (theta = lo + (hi - lo) sigmoid(z), theta = log value) of
    0.5 mean(r^2) / scale (scale: mean(stress^2), an argument, not baked into the
    compiled code); stops when |grad| <= gtol or after max_iter.  scan >= 0: first set
    z[scan] to the best of scan_values."""
    lo, hi = jnp.asarray(lo), jnp.asarray(hi)

    def model(z, s, f, y, sc):  # everything traced passed in: no closure over the outer trace
        logs = lo + (hi - lo) * jax.nn.sigmoid(z)
        v = dict(f, **{name: jnp.exp(logs[i]) for i, name in enumerate(free)})
        return 0.5 * jnp.mean((curve(v, s)[0] - y) ** 2) / sc

    # one jitted loss: every call site below (the scan, the optimiser's values and
    # gradients, the line search) reuses its trace instead of tracing the solver anew
    q = forward_grad(jax.jit(model))
    if scan >= 0:
        zs = jnp.log((np.log(scan_values) - lo[scan]) / (hi[scan] - np.log(scan_values)))
        losses = jax.vmap(lambda zz: q(z0.at[scan].set(zz), strain, fixed, stress, scale))(zs)
        z0 = z0.at[scan].set(zs[jnp.argmin(jnp.where(jnp.isfinite(losses), losses, jnp.inf))])
    loss = lambda z: q(z, strain, fixed, stress, scale)
    opt = _lbfgs()
    vg = optax.value_and_grad_from_state(loss)

    def cond(c):
        z, state, it, g = c
        return (it < max_iter) & (g > gtol)

    def body(c):
        z, state, it, _ = c
        value, grad = vg(z, state=state)
        upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(z, upd), state, it + 1, optax.tree.norm(grad)

    z, state, it, g = jax.lax.while_loop(cond, body, (z0, opt.init(z0), jnp.int32(0), jnp.float64(jnp.inf)))
    value, grad = jax.value_and_grad(loss)(z)
    gn = jnp.linalg.norm(grad)
    return z, it, value, gn <= gtol * 10, gn
