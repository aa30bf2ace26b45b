"""Overshoot fits (optax): the annealing that gives a target homogeneous stress peak.

The overshoot is differentiable: each model's :class:`jaxyield.OvershootFit` gives the
peak (or peak - steady stress) as a function of its fitted variable theta, forward-mode
differentiable (the fluidity model's peak is the root of d_t Sigma, found by diffrax's
event handling; the EPM's and SGR's the first local maximum of their deterministic curve
refined by a parabola).  :func:`jaxyield.fit.forward_grad` hands that forward-mode gradient
to reverse mode (optax) through a custom VJP: a gradient costs one solve with a tangent
per parameter, about 1.6-1.9x the value alone (make bench-fit).

:func:`fit_overshoot`: a coarse scan of theta's range for a bracket and the starting
point, then optax L-BFGS (backtracking line search) on 0.5 (log q - log target)^2, every
member of a row of gdot values in one vmapped, compiled step, until |achieved - target| <=
rtol * target.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _validate as V
from .._runtime import _key as _runtime_key
from .._runtime import compiled_together, x64
from ._optim import forward_grad, lbfgs

PEAK_QUANTITIES = ("peak", "overshoot")


def _fitted(model, protocol, field, what):
    """The registered model (a variant resolved by ``protocol``, its default when None)
    that carries ``field``; ValueError naming the models that do otherwise."""
    from ..models import get_model

    m = get_model(model)
    if protocol is not None and not (m.variant_option or m.parent):
        raise ValueError(f"protocol applies to models with protocols only (got model {model!r})")
    if m.variant_option:
        m = m.variant(protocol)
    elif m.parent and protocol is not None and protocol != m.variant_value:
        raise ValueError(f"model {m.name} is protocol {m.variant_value} (got protocol {protocol!r})")
    if getattr(m, field) is None:
        raise ValueError(f"model must be one of {', '.join(fit_models(field))} for {what} (got {model!r})")
    return m


def fit_models(field="overshoot_fit"):
    """The model names a fit takes (``field``: the registry entry's overshoot_fit or
    curve_fit; a model with protocols once)."""
    from ..models import _REGISTRY

    return tuple(sorted({m.family for m in _REGISTRY.values() if getattr(m, field) is not None}))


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
    opt = lbfgs()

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
    every rtol and every value of the fixed parameters).  Any registered model with an
    ``overshoot_fit`` (:class:`jaxyield.OvershootFit`): fluidity (fits tw), epm (ltilde,
    on the master equation), sgr with protocol age (tw), cool (alpha) or quench (x0, the
    default) on the renewal curve.  fixed: the model's other parameters (fluidity: eta,
    l0, delta, G, tau0; epm: eta, tau0; sgr: eta, tau0, and x for age, x0 for cool).
    ValueError for a target outside what the parameter's range reaches (below the steady
    stress, or above the most-annealed sample's); a member that does not meet rtol in
    max_iter iterations comes back with converged False."""
    entry = _fitted(model, protocol, "overshoot_fit", "fit overshoot")
    spec = entry.overshoot_fit
    model = entry.name
    quantity = V.choice("quantity", quantity, PEAK_QUANTITIES)
    rtol = V.number("rtol", rtol, lo=1e-12, hi=0.1)
    max_iter = V.integer("max_iter", max_iter, lo=1, hi=1000)
    with x64():
        fx = spec.check_fixed(fixed, entry.family)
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
    return FitResult(entry.family, quantity, spec.parameter, g, tg, spec.back(th), achieved, it, ok, rtol, wall,
                     comp, entry.variant_value or None)
