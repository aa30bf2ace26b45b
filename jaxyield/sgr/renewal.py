"""SGR's renewal theory: the deterministic homogeneous curve (the renewal curve, any x),
its moments, the cohort form (steps in time, any rate history) and the exact steady stress."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from .._runtime import require_x64, x64
from ..results import Status, make_curves
from .laws import _phi, exponential_masses, trap_edges, trap_law
from .params import N_CELLS, SGRParams, TAIL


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
