"""Soft glassy rheology (SGR, the seed's SI section 2) on the shared streamline ensemble.

Elements carry a trap depth E and a strain l; they yield at rate
r = tau0^-1 min{1, exp(-(E - k l^2/2)/x)} (k = G = 1), and a yield resets l = 0 and draws a
fresh E from rho(E) = exp(-E/x_g)/x_g (x_g = 1).  Streamlines, force balance and the
(-1, +2, -1) coupling are the EPM's (:mod:`jaxyield._ensemble`).  At x = 0 the rate is
1/tau0 where k l^2/2 > E, i.e. |l| > sqrt(2E/k): the EPM's rule with a threshold per
element, so athermal SGR runs through the ensemble core with a per-element
:class:`TrapLaw`.

Preparation protocols (each gives the state at the start of shear; l = 0 everywhere):

* ``age``: fresh (every E from rho) at t = -t_w, aged at temperature x for t_w, sheared at x;
* ``cool``: equilibrated at x0 (> 1), cooled linearly x(t) = x0 - alpha t to 0, sheared at 0;
* ``quench``: equilibrated at x0 (> 1), jumped to x = 0, sheared at 0.

Before shear l = 0 and elements are independent, so a protocol only sets the one-element
law of E.  Equilibrium at x0 is P_eq(E) ~ rho(E) e^{E/x0}, an exponential of rate
1/x_g - 1/x0 (sampled exactly).  Ageing and cooling evolve the master equation
dP/dt = -r(E) P + rho(E) Y(t), Y = int r P, on cells in E (:func:`relax_traps`): over each
time step Y is held constant and the rest is exact (P <- P e^{-r dt} + Y rho (1 - e^{-r dt})/r,
Y fixed by conservation of mass), which stays accurate for r dt >> 1 and on geometric time
grids, so ageing to t_w = 1e12 costs a fixed 2048 steps.  The law is then sampled by
inverse transform on its cells.

Seed of banding (after preparation): E -> E (1 + delta sin(2 pi y)), y = (n + 1/2)/N.
Banding measure: the std over y of gdot_n / gdot (``banding_std``).

Methods.  The athermal protocols (``cool``, ``quench``) run banded with both methods of the
ensemble core: per-element thresholds sqrt(2E/k) (:class:`TrapLaw`).  ``age`` (thermal,
any x >= 0, :class:`ThermalTrapLaw`) runs with our fast stepper (the default): hazards
integrated along each step's linear paths, an active set bounded by the hazard over a time
horizon, yields processed in time order (see jaxyield._ensemble_fast); or with the paper's
scheme, every element yielding with probability r Dt a step.  Against the renewal curve
both sit within about 0.1% (docs/models/sgr.md).
"""

from __future__ import annotations

import math

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _ensemble, _ensemble_fast
from . import _validate as V
from ._ensemble import FAST_COMPILER_OPTIONS, YieldLaw
from ._runtime import as_f64 as _f64
from ._runtime import check_strain, require_x64, save_grid, x64
from .results import Status, make_curves, trim

PROTOCOLS = ("age", "cool", "quench")
ANNEALING = {"age": "tw", "cool": "alpha", "quench": "x0"}  # each protocol's annealing parameter
PROTOCOL_PARAMS = {"age": ("x", "tw"), "cool": ("alpha", "x0"), "quench": ("x0",)}
DSTRAIN = 0.005     # default save spacing in strain
CAPACITY = 2049     # default save-grid length (longer windows double it)
PAPER_DT = 0.05     # the paper's time step [tau0]
N_CELLS = 2048      # cells of the trap-depth law
N_TIMES = 2048      # time steps of ageing / cooling
TAIL = 40.0         # the E grid reaches TAIL mean depths: the mass beyond is e^-40
AGE_MARGIN = 12.0   # ageing: the grid reaches this far past the emptied depths (mass beyond ~6e-6)


class SGRParams(eqx.Module):
    """Parameters of one SGR run (array leaves; ``protocol`` static).

    gdot: mean shear rate [1/tau0]; x: noise temperature during shear (``age``; 0 for the
    athermal protocols); tw: ageing time [tau0] (``age``); alpha: cooling rate [1/tau0]
    (``cool``); x0: equilibration temperature (``cool``, ``quench``); eta: solvent
    viscosity [G tau0]; w: coupling strength; delta: seed amplitude of the trap depths;
    tau0: attempt time; static: protocol, G (= k, the modulus) and xg (the glass
    temperature, mean depth of rho)."""

    gdot: jax.Array = eqx.field(converter=_f64)
    x: jax.Array = eqx.field(converter=_f64, default=0.0)
    tw: jax.Array = eqx.field(converter=_f64, default=0.0)
    alpha: jax.Array = eqx.field(converter=_f64, default=1.0)
    x0: jax.Array = eqx.field(converter=_f64, default=5.0)
    eta: jax.Array = eqx.field(converter=_f64, default=0.05)
    w: jax.Array = eqx.field(converter=_f64, default=0.05)
    delta: jax.Array = eqx.field(converter=_f64, default=1e-3)
    tau0: jax.Array = eqx.field(converter=_f64, default=1.0)
    protocol: str = eqx.field(static=True, default="quench")
    G: float = eqx.field(static=True, converter=float, default=1.0)
    xg: float = eqx.field(static=True, converter=float, default=1.0)

    @property
    def annealing(self):
        """The value of this protocol's annealing parameter (tw, alpha or x0)."""
        return getattr(self, ANNEALING[self.protocol])


def sgr_params(gdot, annealing=None, *, protocol="quench", x=None, tw=None, alpha=None, x0=None,
               eta=0.05, w=0.05, delta=1e-3, tau0=1.0):
    """Validated :class:`SGRParams` (ValueError naming any bad argument).  ``annealing``
    is the protocol's own parameter (age: tw, cool: alpha, quench: x0), an alternative to
    naming it.  Defaults: age x = 0.3; cool x0 = 5."""
    protocol = V.choice("protocol", protocol, PROTOCOLS)
    given = dict(x=x, tw=tw, alpha=alpha, x0=x0)
    own = ANNEALING[protocol]
    if annealing is not None:
        if given[own] is not None:
            raise ValueError(f"give {own} once (as annealing or as {own}=)")
        given[own] = annealing
    allowed = PROTOCOL_PARAMS[protocol]
    wrong = [k for k, v in given.items() if v is not None and k not in allowed]
    if wrong:
        raise ValueError(f"{', '.join(wrong)} does not apply to protocol {protocol} "
                         f"(its parameters: {', '.join(allowed)})")
    if given[own] is None:
        raise ValueError(f"protocol {protocol} needs {own}")
    kw = {}
    if protocol == "age":
        kw["x"] = V.number("x", 0.3 if x is None else x, lo=0, hi=1e3)
        kw["tw"] = V.number("tw", given["tw"], lo=0, hi=1e300)
        # ageing empties the traps shallower than E* = x ln(tw/tau0) and leaves e^-(E - E*)
        # beyond: the grid's last cell, at TAIL, must sit AGE_MARGIN past E* (mass beyond it
        # below e^-AGE_MARGIN), else deeper ageing would read the same law
        t0 = V.number("tau0", tau0, lo=0, lo_open=True)
        # (for x > 1 the law tends to equilibrium, whose own tail e^-E(1 - 1/x) fits when
        # 40 (1 - 1/x) >= AGE_MARGIN: no limit then)
        x = kw["x"]
        deep = 0.0 < x < TAIL / (TAIL - AGE_MARGIN)
        tw_max = t0 * math.exp(min((TAIL - AGE_MARGIN) / min(x, 1.0), 700.0)) if deep else math.inf
        if kw["tw"] > tw_max:
            raise ValueError(f"tw must be <= {tw_max:.3g} tau0 at x={kw['x']:g} (got {kw['tw']:g}): older samples "
                             f"hold traps deeper than the trap-depth grid (E <= {TAIL:g}) resolves")
    else:
        x0 = 5.0 if given["x0"] is None else given["x0"]
        kw["x0"] = V.number("x0", x0, lo=1.0, lo_open=True, hi=1e6)
        if protocol == "cool":
            kw["alpha"] = V.number("alpha", given["alpha"], lo=0, lo_open=True, hi=1e6)
    return SGRParams(gdot=V.number("gdot", gdot, lo=0, lo_open=True), eta=V.number("eta", eta, lo=0, lo_open=True),
                     w=V.number("w", w, lo=0, hi=0.5), delta=V.number("delta", delta, lo=0, hi=0.5),
                     tau0=V.number("tau0", tau0, lo=0, lo_open=True), protocol=protocol, **kw)


# --------------------------------------------------------------------------- trap laws

class ExponentialTraps(eqx.Module):
    """E ~ Exp(rate): rho (rate 1/x_g) and equilibrium at x0 (rate 1/x_g - 1/x0)."""

    rate: jax.Array

    def sample(self, key, shape):
        return jax.random.exponential(key, shape, dtype=jnp.float64) / self.rate

    def mean(self):
        return 1.0 / self.rate

    def cells(self, n=N_CELLS):
        """(edges, masses) of the law on n cells up to TAIL mean depths."""
        edges = trap_edges(TAIL / self.rate, n)
        mass = exponential_masses(edges, self.rate)
        return edges, mass / jnp.sum(mass)


class TabulatedTraps(eqx.Module):
    """A law of E given by its cell edges (n+1,) and cell masses (n,) (sum 1); sampled by
    inverse transform, uniform within a cell."""

    edges: jax.Array
    mass: jax.Array

    def sample(self, key, shape):
        cdf = jnp.concatenate([jnp.zeros(1), jnp.cumsum(self.mass)])
        u = jax.random.uniform(key, shape, dtype=jnp.float64) * cdf[-1]
        return jnp.interp(u, cdf, self.edges)

    def mean(self):
        return jnp.sum(self.mass * 0.5 * (self.edges[1:] + self.edges[:-1])) / jnp.sum(self.mass)

    def cells(self, n=None):
        return self.edges, self.mass / jnp.sum(self.mass)


def trap_edges(e_max, n=N_CELLS):
    """Cell edges 0 ... e_max, quadratic in the index: fine near E = 0, where thresholds
    sqrt(2E) and the rates e^{-E/x} change fastest."""
    return e_max * (jnp.arange(n + 1, dtype=jnp.float64) / n) ** 2


def exponential_masses(edges, rate):
    """Masses of Exp(rate) in the cells (the tail beyond the last edge dropped)."""
    return jnp.exp(-rate * edges[:-1]) * -jnp.expm1(-rate * (edges[1:] - edges[:-1]))


def _phi(z):
    """(1 - e^{-z}) / z, and 1 at z = 0."""
    zs = jnp.where(z > 1e-12, z, 1.0)
    return jnp.where(z > 1e-12, -jnp.expm1(-zs) / zs, 1.0 - 0.5 * z)


def relax_traps(mass, edges, dts, xs, tau0=1.0, xg=1.0):
    """Evolve cell masses of E under hops at l = 0, dP/dt = -r P + rho Y, through steps of
    length dts (K,) [tau0] at temperatures xs (K,): r = e^{-E/x}/tau0 at each cell's
    midpoint; over a step Y is constant and the rest exact, Y from conservation of mass."""
    mid = 0.5 * (edges[1:] + edges[:-1])
    rho = exponential_masses(edges, 1.0 / xg)

    def step(P, dx):
        dt, x = dx
        r = jnp.exp(-mid / jnp.maximum(x, 1e-300)) / tau0
        z = r * dt
        lost = jnp.sum(P * -jnp.expm1(-z))          # mass that hops out in the step
        gain = rho * dt * _phi(z)                    # rho (1 - e^{-r dt}) / r
        sg = jnp.sum(gain)
        Y = jnp.where(sg > 0, lost / jnp.where(sg > 0, sg, 1.0), 0.0)
        return P * jnp.exp(-z) + Y * gain, None

    P, _ = jax.lax.scan(step, mass, (dts, xs))
    return P


def age_times(tw, n=N_TIMES, first=1e-15):
    """Step lengths (n,) of a geometric time grid 0 < t_1 < ... < t_n = tw, t_1 = first*tw."""
    k = jnp.arange(n + 1, dtype=jnp.float64)
    t = tw * jnp.where(k == 0, 0.0, first ** (1.0 - (k - 1) / (n - 1)))
    return jnp.diff(t)


def trap_law(p: SGRParams, n_cells=N_CELLS, n_times=N_TIMES):
    """The one-element law of E at the start of shear after ``p.protocol``."""
    xg = p.xg
    if p.protocol == "quench":
        return ExponentialTraps(1.0 / xg - 1.0 / p.x0)
    if p.protocol == "cool":
        rate0 = 1.0 / xg - 1.0 / p.x0
        edges = trap_edges(TAIL / rate0, n_cells)
        t_cool = p.x0 / p.alpha
        dts = jnp.full((n_times,), 1.0) * (t_cool / n_times)
        xs = p.x0 - p.alpha * (jnp.arange(n_times) + 0.5) * (t_cool / n_times)
        return TabulatedTraps(edges, relax_traps(exponential_masses(edges, rate0), edges, dts, xs, p.tau0, xg))
    edges = trap_edges(TAIL * xg, n_cells)
    dts = age_times(p.tw, n_times)
    xs = jnp.full((n_times,), 1.0) * p.x
    return TabulatedTraps(edges, relax_traps(exponential_masses(edges, 1.0 / xg), edges, dts, xs, p.tau0, xg))


def seeded_depths(traps, delta, key, n, m):
    """Trap depths (n, m) float64 drawn from ``traps`` and seeded for banding,
    E (1 + delta sin 2 pi y) with y = (n + 1/2)/N."""
    E = traps.sample(key, (n, m))
    y = (jnp.arange(n) + 0.5) / n
    return E * (1.0 + delta * jnp.sin(2 * jnp.pi * y))[:, None]


class TrapLaw(YieldLaw):
    """SGR at x = 0 for the ensemble core: l = 0 at the start, E from the protocol's law
    (seeded as E (1 + delta sin 2 pi y)), threshold sqrt(2E/k) per element; a reborn
    element draws E from rho."""

    traps: eqx.Module
    delta: jax.Array
    k: float = eqx.field(static=True, default=1.0)
    xg: float = eqx.field(static=True, default=1.0)

    def start(self, key, n, m):
        E = seeded_depths(self.traps, self.delta, key, n, m)
        return jnp.zeros((n * m,), jnp.float32), jnp.sqrt(2.0 * E / self.k).astype(jnp.float32).ravel()

    def reborn(self, key, rows):
        E = self.xg * jax.random.exponential(key, rows.shape, dtype=jnp.float32)
        return jnp.sqrt(2.0 * E / self.k)


class ThermalTrapLaw(YieldLaw):
    """SGR at temperature x >= 0 for the paper's stepper: l = 0 at the start, trap depths E
    from the protocol's law (seeded as E (1 + delta sin 2 pi y)) stored per element, every
    element yielding with probability r dt a step, r = min{1, exp(-(E - k l^2/2)/x)}/tau0
    (at x = 0: 1/tau0 where k l^2/2 > E); a reborn element draws E from rho."""

    traps: eqx.Module
    delta: jax.Array
    x: jax.Array
    tau0: jax.Array
    k: float = eqx.field(static=True, default=1.0)
    xg: float = eqx.field(static=True, default=1.0)
    thermal = True

    def start(self, key, n, m):
        E = seeded_depths(self.traps, self.delta, key, n, m)
        return jnp.zeros((n * m,), jnp.float32), E.astype(jnp.float32).ravel()

    def reborn(self, key, rows):
        return self.xg * jax.random.exponential(key, rows.shape, dtype=jnp.float32)

    def log_rate(self, l, E):
        """log(r tau0) = min{0, (k l^2/2 - E)/x} (float32), clamped at -80 (r tau0 < 2e-35
        counts as 0; at x = 0 this is the athermal rule: 0 above threshold, -80 below)."""
        x = jnp.maximum(self.x.astype(jnp.float32), 1e-30)
        return jnp.clip((0.5 * self.k * l * l - E) / x, -80.0, 0.0)

    def threshold(self, E):
        """|l| where the rate reaches 1/tau0: sqrt(2E/k)."""
        return jnp.sqrt(2.0 * jnp.maximum(E, 0.0) / self.k)

    def hazard(self, l, E, dt):
        x = self.x.astype(jnp.float32)
        excess = 0.5 * self.k * l * l - E                     # k l^2/2 - E
        xs = jnp.where(x > 0, x, 1.0)
        r = jnp.where(x > 0, jnp.exp(jnp.minimum(excess / xs, 0.0)), (excess > 0).astype(jnp.float32))
        pr = jnp.minimum(r * (dt / self.tau0).astype(jnp.float32), 1.0 - 1e-7)
        return (-jnp.log1p(-pr)).astype(jnp.float64)  # float32 is enough per step; the clock is float64


def sgr_law(p: SGRParams):
    """The ensemble core's law for ``p``: ageing (thermal; any x >= 0) or the athermal
    protocols (per-element thresholds sqrt(2E/k))."""
    if p.protocol == "age":
        return ThermalTrapLaw(trap_law(p), p.delta, p.x, p.tau0, k=p.G, xg=p.xg)
    return TrapLaw(trap_law(p), p.delta, k=p.G, xg=p.xg)


# --------------------------------------------------------------------------- kernels

# The fast method's SGR defaults, as the EPM's (jaxyield.epm.FAST_DEFAULTS): steps of up to
# 0.01 strain on any streamline with the step's stress jumps predicted in its force balance.
# Against a fine run (dl_max 1e-3, h_max 1) as close as the earlier default (dl_max 0.0025
# without prediction) in 3-4x fewer steps (docs/models/sgr.md, speed against error).
FAST_DEFAULTS = dict(dl_max=0.01, lag_max=0.0025, predict=0.3)

# Ageing (thermal) runs the native yield queue where it builds (queue "auto"), else the XLA
# one.  Its default lag_max is smaller: with exact in-step cascades, steps of 0.0025
# stress-drop strain gave S_max 10% high at M = 2000 (z = 2.4 against the paper's scheme);
# at 1e-3 it is within noise of the paper's and of the XLA queue's (docs/models/sgr.md, "The native
# thermal queue"), at 15-20% more steps at M = 80000 and none more at slow shear.
AGE_QUEUE = "auto"
NATIVE_LAG_MAX = 1e-3


def _check_queue(p, method, queue):
    """ValueError for a yield queue given where none applies (only the fast method at
    protocol age has one)."""
    if queue is not None and (method != "fast" or p.protocol != "age"):
        raise ValueError("queue applies to method='fast' with protocol='age' only")


def fast_config(p, fast):
    """The fast method's options for a run of ``p`` with the given ones (dict; None or
    absent: the default): FAST_DEFAULTS, and for ageing the queue that runs ("native" or
    "xla", from ``queue``, default AGE_QUEUE) with its lag_max.  ValueError for a queue
    given to another protocol, an unknown one, or native where it cannot build."""
    fast = {k: v for k, v in fast.items() if v is not None}
    queue = fast.pop("queue", None)
    _check_queue(p, "fast", queue)
    if p.protocol != "age":
        return dict(FAST_DEFAULTS, **fast)
    native = _ensemble_fast.resolve_queue(AGE_QUEUE if queue is None else queue)
    lag = NATIVE_LAG_MAX if native else FAST_DEFAULTS["lag_max"]
    return {**FAST_DEFAULTS, "lag_max": lag, **fast, "queue": "native" if native else "xla"}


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


def _safe_sqrt(a):
    """sqrt with a finite derivative at 0 (the first cell edge: its tangent is 0, and
    0 * inf would be NaN in forward mode)."""
    pos = a > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1.0)), 0.0)


def _survival(edges, mass, v, gdot, x, tau0, k):
    """sum_i mass_i exp(-H(E_i, v)) for strains since birth v (uniform from 0, spacing
    v[1]): H the integrated hazard in strain, tau0^-1 min{1, exp(-(E - k v^2/2)/x)} / gdot.
    At x > 0 by trapezoids in v at the cells' midpoints, carried cell by cell (memory ~
    cells, not cells x strains).  At x = 0 exact for E uniform within each cell,
    H = (v - sqrt(2E/k))+ / (gdot tau0) averaged over the cell in closed form: a smooth
    curve (midpoint thresholds would make it a staircase with one step a cell, and the
    stress a sawtooth whose first local maximum is not the overshoot)."""
    E = 0.5 * (edges[1:] + edges[:-1])
    g = gdot * tau0
    hv = v[1] - v[0]
    sa, sb = _safe_sqrt(2.0 * edges[:-1] / k), _safe_sqrt(2.0 * edges[1:] / k)
    half_width = jnp.maximum(0.5 * (sb * sb - sa * sa), 1e-300)

    def hazard(vj):
        xs = jnp.where(x > 0, x, 1.0)
        return jnp.exp(jnp.minimum(-(E - 0.5 * k * vj * vj) / xs, 0.0)) / g

    def athermal(vj):
        # (1/|cell|) int exp(-(v - s)+/g) dE over the cell, E = k s^2/2: the part with
        # s > v survives; below, int e^{-(v-s)/g} s ds = g [e^{-(v-s)/g} (s - g)]
        c = jnp.clip(vj, sa, sb)
        upper = 0.5 * (sb * sb - c * c)
        lower = g * (jnp.exp(-jnp.maximum(vj - c, 0.0) / g) * (c - g)
                     - jnp.exp(-jnp.maximum(vj - sa, 0.0) / g) * (sa - g))
        return (upper + lower) / half_width

    def step(H, vj):
        H = H + 0.5 * hv * (hazard(vj - hv) + hazard(vj))
        surv = jnp.where(x > 0, jnp.exp(-H), athermal(vj))
        return H, jnp.sum(mass * surv)

    _, surv = jax.lax.scan(step, jnp.zeros_like(E), v[1:])
    return jnp.concatenate([jnp.sum(mass)[None], surv])


def homogeneous_curves(p: SGRParams, strain, n_cells=N_CELLS):
    """The deterministic homogeneous SGR curve (no coupling, as the EPM's master
    equation), on the save grid ``strain`` (uniform from 0, padding allowed):
    :class:`jaxyield.Curves` with B = 0.  Under steady shear an element's survival
    depends on its E and its strain since birth, so the stress obeys a renewal equation
    in strain: births B_k in each interval (reborn at its midpoint, E from rho) and the
    initial elements (E from the protocol's law, l = 0) yield as their survival
    functions fall; Sigma = G [S0(u) u + sum_j B_j (u - u_j) S_rho(u - u_j)] + eta gdot.
    Differentiable in gdot, x and the protocol parameter."""
    require_x64("homogeneous_curves")
    strain = jnp.asarray(strain, jnp.float64)
    L = strain.shape[0]
    du = strain[1] - strain[0]
    u = du * jnp.arange(L, dtype=jnp.float64)
    sigma = p.G * renewal_moments(p, L, du, n_cells, second=False)[0] + p.eta * p.gdot
    stress = jnp.interp(strain, u, sigma)
    status = jnp.where(jnp.all(jnp.isfinite(stress)), Status.OK, Status.NONFINITE).astype(jnp.int32)
    return make_curves(strain, stress, jnp.zeros_like(stress), jnp.asarray(L - 1), status)


def renewal_moments(p: SGRParams, L, du, n_cells=N_CELLS, scale=0.0, second=True):
    """(<l>, <l^2>) over the elements under homogeneous shear, at strains u = du * (0 ..
    L-1) (the renewal equation of :func:`homogeneous_curves`; sigma = G <l>).  ``scale``
    multiplies the initial trap depths by (1 + scale), the streamline seed's effect
    (differentiable: d<l>/d scale is a streamline's response to its seed).  second=False
    (static): <l> only (<l^2> is None), a third less work."""
    k = p.G
    e0, m0 = trap_law(p, n_cells=n_cells).cells(n_cells)
    e0 = e0 * (1.0 + scale)
    er = trap_edges(TAIL * p.xg, n_cells)
    mr = exponential_masses(er, 1.0 / p.xg)
    mr = mr / jnp.sum(mr)
    u = du * jnp.arange(L, dtype=jnp.float64)
    half = 0.5 * du * jnp.arange(2 * L + 1, dtype=jnp.float64)   # strains at half steps
    S0 = _survival(e0, m0, u, p.gdot, p.x, p.tau0, k)
    Sh = _survival(er, mr, half, p.gdot, p.x, p.tau0, k)[1::2]     # S_rho((m + 1/2) du), m = 0 .. L-1
    q = jnp.concatenate([1.0 - Sh[:1], Sh[:-1] - Sh[1:]])            # yields of a cohort m intervals on
    lag_strain = (jnp.arange(L) + 0.5) * du
    wgt = lag_strain * Sh                                            # its strain (u - u_j) S_rho(u - u_j)
    D0 = jnp.concatenate([jnp.zeros(1), S0[:-1] - S0[1:]])
    idx = jnp.arange(L)

    def step(B, kk):
        lag = kk - idx
        past = (idx >= 1) & (lag >= 1)
        conv = jnp.sum(jnp.where(past, B * q[jnp.clip(lag, 0, L - 1)], 0.0))
        Bk = (D0[kk] + conv) / (1.0 - q[0])
        B = B.at[kk].set(Bk)
        born = jnp.where((idx >= 1) & (lag >= 0), B, 0.0)
        lg = jnp.clip(lag, 0, L - 1)
        m1 = S0[kk] * u[kk] + jnp.sum(born * wgt[lg])
        m2 = S0[kk] * u[kk] ** 2 + jnp.sum(born * lag_strain[lg] * wgt[lg]) if second else None
        return B, (m1, m2)

    _, (m1, m2) = jax.lax.scan(step, jnp.zeros(L), jnp.arange(1, L))
    z = jnp.zeros(1)
    return jnp.concatenate([z, m1]), (jnp.concatenate([z, m2]) if second else None)


class CohortState(eqx.Module):
    """Homogeneous SGR at x > 0 under any strain history, by birth cohort: surviving
    masses of the initial elements on their E cells (``S0``) and of the elements born in
    step j on rho's cells (``Sr[j]``), each cohort's strain at birth (``born``), the strain
    ``gamma`` and the seed ``scale`` (initial depths E (1 + scale)).  All float64 leaves,
    so jax.jvp carries a perturbation of any of them (a streamline's heterogeneity)."""

    S0: jax.Array
    Sr: jax.Array
    born: jax.Array
    gamma: jax.Array
    scale: jax.Array


def cohort_solver(p: SGRParams, L, n_cells=512):
    """(init, step, stress) of the cohort form of the homogeneous thermal SGR for up to L
    steps (static).  ``init(scale)``: the protocol's law of E, l = 0.  ``step(state, j,
    dgamma, dt)``: step j (0-based) of strain dgamma in time dt [tau0]; each element
    survives exp(-r dt), r at the step's mid strain (midpoint rule in time), and the
    elements born during the step (at a constant rate Y, fixed by conservation of mass,
    their own hops within the step exact as in :func:`relax_traps`) form cohort j, born at
    the mid strain.  ``stress(state)`` = G <l> [G].  Unlike the renewal curve the rate may
    vary from step to step: it is the base state of a streamline whose strain history is
    perturbed."""
    k, x, tau0 = p.G, p.x, p.tau0
    e0_edges, m0 = trap_law(p, n_cells=n_cells).cells(n_cells)
    e0 = 0.5 * (e0_edges[1:] + e0_edges[:-1])
    er_edges = trap_edges(TAIL * p.xg, n_cells)
    er = 0.5 * (er_edges[1:] + er_edges[:-1])
    mr = exponential_masses(er_edges, 1.0 / p.xg)
    mr = mr / jnp.sum(mr)
    xs = jnp.where(x > 0, x, 1.0)

    def rate(E, l):
        return jnp.exp(jnp.minimum(-(E - 0.5 * k * l * l) / xs, 0.0)) / tau0

    def init(scale=0.0):
        z = jnp.zeros((), jnp.float64)
        return CohortState(m0, jnp.zeros((L, m0.shape[0])), jnp.zeros(L), z, z + scale)

    def step(st: CohortState, j, dgamma, dt):
        mid = st.gamma + 0.5 * dgamma
        q0 = -jnp.expm1(-rate(e0 * (1.0 + st.scale), mid) * dt)      # yield probabilities in the step
        qr = -jnp.expm1(-rate(er[None, :], (mid - st.born)[:, None]) * dt)
        lost = jnp.sum(st.S0 * q0) + jnp.sum(st.Sr * qr)
        gain = mr * _phi(rate(er, 0.25 * dgamma) * dt)                # rho (1 - e^{-r dt})/(r dt)
        Sr = (st.Sr * (1.0 - qr)).at[j].set(gain * (lost / jnp.sum(gain)))
        return CohortState(st.S0 * (1.0 - q0), Sr, st.born.at[j].set(mid), st.gamma + dgamma, st.scale)

    def stress(st: CohortState):
        return k * (jnp.sum(st.S0) * st.gamma + jnp.sum(jnp.sum(st.Sr, axis=1) * (st.gamma - st.born)))

    return init, step, stress


def cohort_curve(p: SGRParams, L, du, n_cells=512):
    """The cohort form's stress (L,) at strains du * (0 .. L-1) under steady shear p.gdot
    (an independent discretisation of the renewal curve, in time rather than in strain)."""
    init, step, stress = cohort_solver(p, L, n_cells)
    dt = du / p.gdot

    def body(st, j):
        st = step(st, j, du, dt)
        return st, stress(st)

    _, sig = jax.lax.scan(body, init(), jnp.arange(L - 1))
    return jnp.concatenate([jnp.zeros(1), sig])


def _phi2(z):
    """int_0^1 s e^{-z s} ds = (1 - (1 + z) e^{-z}) / z^2, and 1/2 - z/3 near z = 0."""
    zs = jnp.where(z > 1e-4, z, 1.0)
    return jnp.where(z > 1e-4, (-jnp.expm1(-zs) - zs * jnp.exp(-zs)) / (zs * zs), 0.5 - z / 3.0 + z * z / 8.0)


def steady_stress(p: SGRParams, n_points=8001):
    """Steady-state Sigma [G] of homogeneous shear at p.gdot and the shearing temperature
    (x for ``age``, 0 for the athermal protocols), by renewal-reward over one element's
    life from its birth (E from rho, l = 0): sigma = k <int_0^T l dl> / <T>, T its strain
    at yield.  At x = 0 closed form (T = sqrt(2E/k) + Exp(gdot tau0) strain):
    k (x_g/k + g m + g^2)/(m + g), m = <sqrt(2E/k)> = sqrt(pi x_g/(2k)), g = gdot tau0.
    At x > 0: k <int v S dv> / <int S dv> over the cells of rho, S = e^{-H} the survival in
    strain since birth, H by trapezoids on n_points strains up to every threshold plus
    40 g and integrated exactly over each interval for H linear in it (shallow traps at
    slow shear live far less than an interval).  Differentiable."""
    k, xg = p.G, p.xg
    g = p.gdot * p.tau0
    m = jnp.sqrt(jnp.pi * xg / (2.0 * k))
    athermal = k * (xg / k + g * m + g * g) / (m + g)
    if p.protocol != "age":
        return athermal + p.eta * p.gdot
    er = trap_edges(TAIL * xg, N_CELLS)
    mr = exponential_masses(er, 1.0 / xg)
    E = 0.5 * (er[1:] + er[:-1])
    x = jnp.maximum(p.x, 1e-300)
    hv = (jnp.sqrt(2.0 * TAIL * xg / k) + 40.0 * g + 1.0) / (n_points - 1)
    rate = lambda v: jnp.exp(jnp.minimum(-(E - 0.5 * k * v * v) / x, 0.0)) / g

    def step(c, j):
        H, i0, i1 = c
        v = j * hv
        dH = 0.5 * hv * (rate(v) + rate(v + hv))
        w = jnp.exp(-H)
        return (H + dH, i0 + w * hv * _phi(dH), i1 + w * (v * hv * _phi(dH) + hv * hv * _phi2(dH))), None

    z = jnp.zeros_like(E)
    (_, i0, i1), _ = jax.lax.scan(step, (z, z, z), jnp.arange(n_points - 1, dtype=jnp.float64))
    thermal = k * jnp.sum(mr * i1) / jnp.sum(mr * i0)
    return jnp.where(p.x > 0, thermal, athermal) + p.eta * p.gdot


_steady_jit = jax.jit(steady_stress)


@functools.lru_cache(maxsize=4096)
def _steady_cached(protocol, gdot, x, eta, tau0, G, xg):
    p = SGRParams(gdot=gdot, x=x, eta=eta, tau0=tau0, protocol=protocol, G=G, xg=xg)
    return float(_steady_jit(p))


def steady_value(p: SGRParams):
    """:func:`steady_stress` as a float [G], memoised: it depends only on gdot, the shearing
    temperature, eta and tau0, not on the protocol's annealing parameter, so a plane of
    homogeneous curves pays one quadrature per rate.  The exact long-time stress of the
    renewal curve, whose window can end before it settles (deep quenches)."""
    with x64():
        return _steady_cached("age" if p.protocol == "age" else "quench",
                              *(float(getattr(p, n)) for n in ("gdot", "x", "eta", "tau0")), p.G, p.xg)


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
    from .observables import first_peak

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
    """A sweep's options with ageing's yield queue made explicit ("native" or "xla", see
    :func:`fast_config`): a store made with one queue is not resumed with the other."""
    if method != "fast" or p.protocol != "age":
        return options
    return dict(options, queue=fast_config(p, {"queue": options.get("queue")})["queue"])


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
    queue (fast method, ``age``): None or "auto" (the default: the C++ yield queue of
    :mod:`jaxyield._native` where it builds, 1.7-1.8x faster a run, else the XLA one),
    "native" or "xla" (the chunked loop).  lag_max defaults to NATIVE_LAG_MAX with the
    native queue (see :func:`fast_config`); ``config["queue"]`` says which ran."""
    from .models import get_model, run

    model = get_model("sgr").variant(protocol)
    if annealing is None:
        annealing = kw.pop(model.annealing, None)
    elif kw.get(model.annealing) is not None:
        raise ValueError(f"give {model.annealing} once (as annealing or by name)")
    return run(model, gdot, annealing, **kw)


def runner(model, p, *, homogeneous, method, seeds, seed, strain_max, dstrain, streamlines, elements=80_000,
           dt=PAPER_DT, chunk=512, h_max=10.0, dl_max=None, lag_max=None, predict=None, max_steps=2_000_000,
           memory_budget=4e9, queue=None):
    """SGR's methods for :func:`jaxyield._runner.run_point`."""
    from ._runner import Solved, deterministic_curve, keys_for, run_seeds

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
        if p.protocol == "age":
            cfg["queue"] = opts["queue"]
        batch = seeds
    else:
        opts = dict(chunk=chunk, dt=V.number("dt", dt, lo=0, lo_open=True))
        _ensemble.check_paper_stability(p, opts["dt"])
        state = 56 * n * m
        batch = max(1, min(seeds, int(V.number("memory_budget", memory_budget, lo=state) // state)))
    one = lambda q, k, s: solve_sgr(q, k, s, streamlines=n, elements=m, method=method,
                                    homogeneous=homogeneous, **opts)
    curves, comp = run_seeds("sgr-" + method, (n, m, homogeneous) + tuple(sorted(opts.items())), one, p, keys,
                             strain, batch, FAST_COMPILER_OPTIONS if method == "fast" else None)
    return Solved(trim(curves, t_real), cfg, comp)
