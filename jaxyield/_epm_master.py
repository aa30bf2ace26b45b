"""Homogeneous athermal elastoplastic model: deterministic solution of its master equation.

    dP/dt + gdot dP/dl = -r(l) P + Y(t) delta(l),   r = 1/tau0 for |l| > l_c = sqrt(2E/G), else 0
    Y = int r P dl,   sigma = G int l P dl,   Sigma = sigma + eta*gdot,   P0 = N(0, ltilde^2)

Units: E = 1; stresses in units of G (G is kept as a parameter, l_c = sqrt(2/G)); strain
g = gdot*t is dimensionless; gdot in 1/tau0.  Everything below is written in strain.

Algorithm (no time stepping of P, no grid in l).  Under homogeneous shear every element is
advected rigidly, dl/dg = 1, and above threshold it yields at k = 1/(gdot*tau0) per unit
strain.  So the problem is a renewal equation in strain:

* Initial cohort: an element starting at l0 survives with exp(-k m(l0, g)), m = length of
  [l0, l0+g] in |x| > l_c.  m is piecewise linear in l0 (slopes 0, +-1, four breakpoints), so
  the surviving mass above threshold A0(g) and the cohort's stress int (l0+g) P0 e^{-km} dl0
  are sums of closed-form Gaussian x exponential integrals.  They are evaluated in log space
  with erfcx (each piece uses the tail in which its integrand is bounded by 1), so they are
  exact to round-off for any k, including k*ltilde^2 >> 1.
* Reborn cohort: an element reborn at strain g' travels to l_c (strain l_c) and then decays at
  rate k.  With the yield rate per unit strain y(g) and K[y](x) = int_0^x y(g') e^{-k(x-g')}dg'
      y(g) = k [A0(g) + K[y](g - l_c)],
      sigma_reborn(g) = int_{g-l_c}^{g} y(g') (g-g') dg' + l_c K[y](g-l_c) + B[y](g-l_c),
  B[y](x) = int_0^x y(g') (x-g') e^{-k(x-g')} dg'.  On the uniform grid h = l_c/n the delay
  is exactly n steps, so y is explicit block by block (n points at a time).  K and B are
  advanced with exponential integration of piecewise-linear y (weights from
  E_p(z) = int_0^1 t^p e^{-zt} dt, z = k h), exact for piecewise-linear y and stable for any
  k h: there is no condition h << 1/k, the fast decay never turns into discrete drops.

Error: O(h^2) from the piecewise-linear y (measured in tests/test_epm_master.py).  One
known discretisation effect: each pass through threshold smears y by an extra strain
variance ~ h/k (physical: 1/k^2), so the persistent oscillation of slow-shear curves decays
artificially, but only over ~ ltilde^2 k/h periods (thousands at gdot = 1e-4).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import erfcx, log_ndtr

__all__ = ["master_equation_curve", "master_equation_yield", "master_equation_solve",
           "steady_stress_renewal", "hann_mean", "peak_stress_refined"]

_SQRT2 = math.sqrt(2.0)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# ---------------------------------------------------------------- special functions
def _R(u):
    """log Phi(u) + u^2/2 (log of Phi/phi up to a constant), stable for all u."""
    un = jnp.minimum(u, 0.0)
    up = jnp.maximum(u, 0.0)
    left = jnp.log(0.5 * erfcx(-un / _SQRT2))
    right = log_ndtr(up) + 0.5 * up * up
    return jnp.where(u < 0.0, left, right)


def _tail(x, expo, mu, s, left):
    """Tail integrals of phi_s(t) exp(c + beta t) {1, t} dt from -inf to x (left) or from x
    to +inf (right), with expo = c + beta x (the exponent at x) and mu = beta s^2.
    Returned as (I0, I1)."""
    q = expo - 0.5 * (x / s) ** 2 - _LOG_SQRT_2PI  # log of the integrand at x (times s)
    u = (x - mu) / s
    sgn = 1.0 if left else -1.0
    i0 = jnp.exp(q + _R(sgn * u) + _LOG_SQRT_2PI)
    i1 = mu * i0 - sgn * s * jnp.exp(q)
    return i0, i1


def _piece(a, b, ea, eb, mu, s, left):
    """int_a^b phi_s(t) e^{c+beta t} {1, t} dt (b >= a) from the tail in which the integrand
    is bounded."""
    la0, la1 = _tail(a, ea, mu, s, left)
    lb0, lb1 = _tail(b, eb, mu, s, left)
    if left:
        return lb0 - la0, lb1 - la1
    return la0 - lb0, la1 - lb1


def _initial_cohort(g, s, k, L):
    """Initial cohort at strain g (any shape): (mass above threshold, int (l0+g) P0 e^{-km})."""
    zero = jnp.zeros_like(g)
    # P1: l0 < -L-g, m = g, now below -L (above threshold)
    b1 = -L - g
    m1_0, m1_1 = _tail(b1, -k * g, zero, s, True)
    # P6: l0 > L, m = g, above
    m6_0, m6_1 = _tail(L + zero, -k * g, zero, s, False)
    # P2: -L-g < l0 < min(-L, L-g), m = -L-l0 (beta = +k), now in the middle
    a2 = -L - g
    b2 = jnp.maximum(a2, jnp.minimum(-L, L - g))
    m2_0, m2_1 = _piece(a2, b2, -k * g, k * jnp.maximum(-g, jnp.minimum(0.0, 2.0 * L - g)),
                        k * s * s + zero, s, True)
    # P3: -L < l0 < L-g (g < 2L), m = 0, middle
    a3 = -L + zero
    b3 = jnp.maximum(a3, L - g)
    l3 = _piece(a3, b3, zero, zero, zero, s, True)
    r3 = _piece(a3, b3, zero, zero, zero, s, False)
    lft = (a3 + b3) < 0.0
    m3_0 = jnp.where(lft, l3[0], r3[0])
    m3_1 = jnp.where(lft, l3[1], r3[1])
    # P4: L-g < l0 < -L (g > 2L), m = g-2L, above
    a4 = L - g
    b4 = jnp.maximum(a4, -L)
    e4 = -k * jnp.maximum(g - 2.0 * L, 0.0)
    l4 = _piece(a4, b4, e4, e4, zero, s, True)
    r4 = _piece(a4, b4, e4, e4, zero, s, False)
    lft = (a4 + b4) < 0.0
    m4_0 = jnp.where(lft, l4[0], r4[0])
    m4_1 = jnp.where(lft, l4[1], r4[1])
    # P5: max(-L, L-g) < l0 < L, m = l0+g-L (beta = -k), above
    a5 = jnp.minimum(jnp.maximum(-L, L - g), L)
    b5 = L + zero
    e5a = -k * jnp.minimum(jnp.maximum(g - 2.0 * L, 0.0), g)
    m5_0, m5_1 = _piece(a5, b5, e5a, -k * g, -k * s * s + zero, s, False)

    above = m1_0 + m4_0 + m5_0 + m6_0
    mass = m1_0 + m2_0 + m3_0 + m4_0 + m5_0 + m6_0
    first = m1_1 + m2_1 + m3_1 + m4_1 + m5_1 + m6_1
    return above, first + g * mass, mass


# ---------------------------------------------------------------- exponential integration
def _E012(z):
    """E_p(z) = int_0^1 t^p e^{-z t} dt for p = 0, 1, 2; series for small z, recursion else."""
    small = z < 0.5
    zs = jnp.where(small, z, 0.0)
    zl = jnp.where(small, 1.0, z)
    out_s = []
    for p in range(3):
        term, acc = jnp.ones_like(zs), jnp.zeros_like(zs)
        for j in range(20):
            acc = acc + term / (p + j + 1)
            term = term * (-zs) / (j + 1)
        out_s.append(acc)
    em = jnp.exp(-zl)
    e0 = -jnp.expm1(-zl) / zl
    e1 = (e0 - em) / zl
    e2 = (2.0 * e1 - em) / zl
    return tuple(jnp.where(small, a, b) for a, b in zip(out_s, (e0, e1, e2)))


def _linrec(a, b, x0):
    """x_{j+1} = a x_j + b_j (constant a); returns x_1 ... x_N."""
    A = jnp.full_like(b, a)

    def comb(l, r):
        return l[0] * r[0], r[0] * l[1] + r[1]

    As, Bs = lax.associative_scan(comb, (A, b))
    return As * x0 + Bs


# ---------------------------------------------------------------- solver
def _check_static(strain_max, n_per_lc, G):
    if not isinstance(n_per_lc, int) or n_per_lc < 4:
        raise ValueError(f"n_per_lc must be a Python int >= 4, got {n_per_lc!r}")
    try:
        strain_max = float(strain_max)
        G = float(G)
    except TypeError as e:  # traced
        raise ValueError("strain_max and G must be static Python numbers") from e
    if not strain_max > 0 or not math.isfinite(strain_max):
        raise ValueError(f"strain_max must be positive and finite, got {strain_max}")
    if not G > 0:
        raise ValueError(f"G must be positive, got {G}")
    return strain_max, G


def _check_value(name, v):
    try:
        val = float(v)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return  # traced: cannot check here
    if not val > 0 or not math.isfinite(val):
        raise ValueError(f"{name} must be positive and finite, got {val}")


def _sizes(strain_max, n, G):
    L = math.sqrt(2.0 / G)
    h = L / n
    nsteps = max(1, math.ceil(strain_max / h - 1e-9))
    nb = max(0, math.ceil((nsteps - n) / n))  # blocks after the first (indices 0..n)
    return L, h, nsteps + 1, (nb + 1) * n + 1, nb


def master_equation_solve(gdot, ltilde, strain_max, *, tau0=1.0, G=1.0, n_per_lc=1000):
    """Full solution on the grid g_i = i*h, h = l_c/n_per_lc, i = 0 .. ceil(strain_max/h).

    Returns a dict of arrays (T,): ``strain``; ``sigma`` (elastoplastic stress, units of G
    times G, i.e. G int l P dl); ``y`` (yield rate per unit strain; per unit time it is
    gdot*y); ``above`` (fraction of elements above threshold, = y/k); ``mass`` (total
    probability, 1 up to discretisation error: a diagnostic)."""
    strain_max, G = _check_static(strain_max, n_per_lc, G)
    for name, v in (("gdot", gdot), ("ltilde", ltilde), ("tau0", tau0)):
        _check_value(name, v)
    return _solve(gdot, ltilde, tau0, strain_max, n_per_lc, G)


@partial(jax.jit, static_argnums=(3, 4, 5))
def _solve(gdot, ltilde, tau0, strain_max, n, G):
    L, h, T, Tp, nb = _sizes(strain_max, n, G)
    gdot = jnp.asarray(gdot, jnp.float64)
    s = jnp.asarray(ltilde, jnp.float64)
    k = 1.0 / (gdot * jnp.asarray(tau0, jnp.float64))

    g = jnp.arange(Tp, dtype=jnp.float64) * h
    A0, S0, M0 = _initial_cohort(g, s, k, L)

    z = k * h
    E0, E1, E2 = _E012(z)
    a = jnp.exp(-z)
    wa, wb = h * E1, h * (E0 - E1)            # K step weights (y_j, y_{j+1})
    ua, ub = h * h * E2, h * h * (E1 - E2)    # B step weights

    y_first = k * A0[: n + 1]
    A0_blocks = A0[n + 1:].reshape(nb, n)

    def block(carry, A0b):
        K_prev, yprev = carry
        Kb = _linrec(a, wa * yprev[:-1] + wb * yprev[1:], K_prev)
        ynew = k * (A0b + Kb)
        return (Kb[-1], jnp.concatenate([yprev[-1:], ynew])), ynew

    if nb > 0:
        _, yb = lax.scan(block, (jnp.zeros((), jnp.float64), y_first), A0_blocks)
        y = jnp.concatenate([y_first, yb.reshape(-1)])
    else:
        y = y_first

    # K and B on the whole grid, then delayed by n steps
    zero = jnp.zeros((1,), jnp.float64)
    K = jnp.concatenate([zero, _linrec(a, wa * y[:-1] + wb * y[1:], 0.0)])
    B = jnp.concatenate([zero, _linrec(a, a * h * K[:-1] + ua * y[:-1] + ub * y[1:], 0.0)])
    Kd = jnp.concatenate([jnp.zeros((n,)), K[:-n]])
    Bd = jnp.concatenate([jnp.zeros((n,)), B[:-n]])

    # reborn elements still below threshold (born within the last l_c of strain)
    c = 0.5 * h * (y[:-1] + y[1:])
    d = h * h * (y[:-1] / 6.0 + y[1:] / 3.0)
    m = jnp.arange(Tp - 1, dtype=jnp.float64)
    cs = lambda v: jnp.concatenate([zero, jnp.cumsum(v)])
    C0, C1, D = cs(c), cs(m * c), cs(d)
    i = jnp.arange(Tp)
    lo = jnp.maximum(i - n, 0)
    mid_mass = C0 - C0[lo]
    mid = h * (i * mid_mass - (C1 - C1[lo])) - (D - D[lo])

    sigma = G * (S0 + mid + L * Kd + Bd)
    above = A0 + Kd
    mass = M0 + mid_mass + Kd
    out = dict(strain=g, sigma=sigma, y=k * above, above=above, mass=mass)
    return {key: v[:T] for key, v in out.items()}


def master_equation_curve(gdot, ltilde, strain_max, *, eta=0.05, tau0=1.0, G=1.0, n_per_lc=1000):
    """Total stress Sigma = G int l P dl + eta*gdot of the homogeneous athermal EPM.

    gdot, ltilde, eta, tau0 may be traced (jit/vmap/grad); strain_max, G and n_per_lc are
    static.  Returns (strain, Sigma), both (T,), on g_i = i*h, h = sqrt(2/G)/n_per_lc,
    i = 0 .. ceil(strain_max/h) (the last point is >= strain_max by less than h)."""
    r = master_equation_solve(gdot, ltilde, strain_max, tau0=tau0, G=G, n_per_lc=n_per_lc)
    return r["strain"], r["sigma"] + jnp.asarray(eta) * jnp.asarray(gdot)


def master_equation_yield(gdot, ltilde, strain_max, *, tau0=1.0, G=1.0, n_per_lc=1000):
    """(strain, y, above): yield rate per unit strain y(g) (per unit time: gdot*y) and the
    fraction of elements above threshold (= y*gdot*tau0)."""
    r = master_equation_solve(gdot, ltilde, strain_max, tau0=tau0, G=G, n_per_lc=n_per_lc)
    return r["strain"], r["y"], r["above"]


def steady_stress_renewal(gdot, *, eta=0.05, tau0=1.0, G=1.0):
    """Exact steady state: Sigma_ss = G (l_c^2/2 + l_c g + g^2)/(l_c + g) + eta*gdot,
    g = gdot*tau0 (renewal-reward over one cycle: travel l_c, then an Exp(g) strain wait)."""
    L = math.sqrt(2.0 / G)
    gg = gdot * tau0
    return G * (0.5 * L * L + L * gg + gg * gg) / (L + gg) + eta * gdot


def hann_mean(strain, stress, start):
    """Hann-weighted mean of a curve over strain >= start.  This is how a steady state is
    read off the persistently oscillating homogeneous curve: the raised-cosine window
    suppresses an oscillation of N periods in the window as ~ 1/N^3 (a plain mean: 1/N)."""
    strain = jnp.asarray(strain)
    x = (strain - start) / (strain[-1] - start)
    w = jnp.where(x >= 0.0, jnp.sin(jnp.pi * jnp.clip(x, 0.0, 1.0)) ** 2, 0.0)
    return jnp.sum(w * stress, axis=-1) / jnp.sum(w)


def peak_stress_refined(stress):
    """Maximum of a sampled curve refined by a parabola through the three points around it
    (smooth in the parameters while the argmax stays put, hence differentiable)."""
    i = jnp.clip(jnp.argmax(stress), 1, stress.shape[-1] - 2)
    s0, s1, s2 = stress[i - 1], stress[i], stress[i + 1]
    den = s0 - 2.0 * s1 + s2
    safe = jnp.where(den < 0.0, den, -1.0)
    return jnp.where(den < 0.0, s1 - (s2 - s0) ** 2 / (8.0 * safe), s1)
