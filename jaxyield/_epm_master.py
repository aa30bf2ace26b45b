"""Homogeneous athermal elastoplastic model: deterministic solution of its master equation.

    dP/dt + gdot dP/dl = -r(l) P + Y(t) delta(l),   r = 1/tau0 for |l| > l_c, else 0
    Y = int r P dl,   sigma = G int l P dl,   Sigma = sigma + eta*gdot,   P0 = N(0, ltilde^2)

Units: E = 1, so l_c = sqrt(2E/G) = sqrt(2/G) (sqrt 2 at the default G = 1); tau0 = 1 by
default; the strain g = gdot*t is dimensionless and everything below is written in it.

Algorithm (no time stepping of P, no grid in l).  Under homogeneous shear every element is
advected rigidly, dl/dg = 1, and above threshold it yields at k = 1/(gdot*tau0) per unit
strain, so the problem is a renewal equation in strain:

* Initial cohort: an element starting at l0 survives with exp(-k m(l0, g)), m = length of
  [l0, l0+g] in |x| > l_c.  m is piecewise linear in l0 (slopes 0, +-1), so the surviving
  mass, the mass above threshold A0(g) and the stress int (l0+g) P0 e^{-km} dl0 are sums of
  closed-form Gaussian x exponential integrals, evaluated in log space (log Phi + u^2/2, each
  piece from the tail in which its integrand is bounded): exact to round-off for any k.
* Reborn cohort: an element reborn at strain g' travels to l_c (strain l_c), then decays at
  rate k.  With y(g) the yield rate per unit strain and K[y](x) = int_0^x y(g') e^{-k(x-g')} dg',
      y(g) = k [A0(g) + K[y](g - l_c)],
      sigma_reborn(g) = int_{g-l_c}^{g} y(g') (g-g') dg' + l_c K[y](g-l_c) + B[y](g-l_c),
  B[y](x) = int_0^x y(g') (x-g') e^{-k(x-g')} dg'.  On the uniform grid h = l_c/n the delay
  is exactly n steps, so y is explicit chunk by chunk (c <= n points at a time, c the largest
  divisor of n up to 512; a c x c matrix carries the linear recurrences).  K and B use
  exponential integration of piecewise-linear y (weights E_p(z) = int_0^1 t^p e^{-zt} dt,
  z = k h): exact for piecewise-linear y and stable for any k h, so there is no condition
  h << 1/k and the fast decay above threshold never turns into discrete drops.
* Sharp cohort: the mass a0 = 2 Phi(-l_c/ltilde) that starts above threshold all yields
  within ~1/k of g = 0 and its descendants stay a coherent pulse (generation j yields at
  (j-1) l_c + Gamma(j, k)), far narrower than h at slow shear.  Its source k a0 e^{-kg} is
  removed from the piecewise-linear renewal and the whole cascade is summed in closed form
  (Poisson / Gamma CDFs, one scan over generations).  It is physical: for ltilde >~ 0.3 at
  slow shear it makes a stress drop of l_c a0 within ~1/k of strain at g = l_c, l_c + ..., so
  -dSigma/dgamma sampled on the grid depends on h until h << 1/k.

Error: O(h^2) from the piecewise-linear y (tests/test_epm_master.py measures it).  A known
discretisation effect: each pass through threshold smears y by an extra strain variance
~ h/k (physical: 1/k^2), so the persistent slow-shear oscillation decays slightly faster than
it should (peaks lose ~2e-6 per period at gdot = 1e-4, ltilde = 0.0562, n = 1000).
Cost: O(T c) time, O(T + c^2) memory, T = strain_max/h points; compile ~1-2 s per
(strain_max, n_per_lc, G).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln, log_ndtr, ndtr

from .observables import hann_mean, peak_stress_refined  # noqa: F401  (their home is observables)

__all__ = ["master_equation_curve", "master_equation_yield", "master_equation_solve",
           "steady_stress_renewal", "hann_mean", "peak_stress_refined"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# ---------------------------------------------------------------- special functions
def _R(u):
    """log Phi(u) + u^2/2 (log of Phi/phi up to a constant), stable for all u.

    (jax's erfcx returns 0 on 26.55 < x < 26.64 in jax 0.10, so it is not used.)"""
    far = u < -15.0
    uf = jnp.where(far, u, -15.0)
    un = jnp.where(far, -15.0, u)
    inv = 1.0 / (uf * uf)
    series, term = jnp.ones_like(uf), jnp.ones_like(uf)
    for m in range(1, 15):  # asymptotic series of the Mills ratio, error < 1e-19 here
        term = -term * (2 * m - 1) * inv
        series = series + term
    left = -jnp.log(-uf) - _LOG_SQRT_2PI + jnp.log(series)
    near = log_ndtr(un) + 0.5 * un * un
    return jnp.where(far, left, near)


def _tails(x, expo, mu, sgn, s):
    """Tail integrals of phi_s(t) exp(c + beta t) {1, t} dt from -inf to x (sgn = +1) or
    from x to +inf (sgn = -1); expo = c + beta x is the exponent at x, mu = beta s^2.
    Uses e^{c + beta^2 s^2/2} Phi(sgn u) = exp(expo - x^2/2s^2 + R(sgn u)), u = (x-mu)/s,
    which has no large cancelling terms.  Returns (I0, I1)."""
    q = expo - 0.5 * (x / s) ** 2
    u = (x - mu) / s
    i0 = jnp.exp(q + _R(sgn * u))
    i1 = mu * i0 - sgn * s * jnp.exp(q - _LOG_SQRT_2PI)
    return i0, i1


def _initial_cohort(g, s, k, L):
    """Initial cohort at strain g (1-D): (mass above threshold, int (l0+g) P0 e^{-km} dl0,
    surviving mass).

    Pieces of l0 (m = strain spent above threshold; each piece is evaluated from the tail in
    which its integrand e^{-km} phi is bounded, i.e. by one sign per piece):
      P1 l0 < -L-g            m = g        above (below -L)   left tail
      P2 -L-g < l0 < min(-L, L-g)  m = -L-l0  middle          left  (beta = +k)
      P3 -L < l0 < L-g         m = 0        middle            either (by a+b)
      P4 L-g < l0 < -L         m = g-2L     above             either
      P5 max(-L, L-g) < l0 < L m = l0+g-L   above             right (beta = -k)
      P6 l0 > L                m = g        above             right tail"""
    z = jnp.zeros_like(g)
    one = jnp.ones_like(g)
    a2 = -L - g
    b2 = jnp.maximum(a2, jnp.minimum(-L, L - g))
    a3 = -L + z
    b3 = jnp.maximum(a3, L - g)
    a4 = L - g
    b4 = jnp.maximum(a4, -L)
    e4 = -k * jnp.maximum(g - 2.0 * L, 0.0)
    a5 = jnp.minimum(jnp.maximum(-L, L - g), L)
    b5 = L + z
    s3 = jnp.where(a3 + b3 < 0.0, 1.0, -1.0)
    s4 = jnp.where(a4 + b4 < 0.0, 1.0, -1.0)
    ks2 = k * s * s
    # endpoints: P1 b | P6 a | P2 a, b | P3 a, b | P4 a, b | P5 a, b
    X = jnp.stack([a2, b5, a2, b2, a3, b3, a4, b4, a5, b5])
    E = jnp.stack([-k * g, -k * g, -k * g,
                   k * jnp.maximum(-g, jnp.minimum(0.0, 2.0 * L - g)),
                   z, z, e4, e4, -k * jnp.minimum(jnp.maximum(g - 2.0 * L, 0.0), g), -k * g])
    MU = jnp.stack([z, z, ks2 * one, ks2 * one, z, z, z, z, -ks2 * one, -ks2 * one])
    SG = jnp.stack([one, -one, one, one, s3, s3, s4, s4, -one, -one])
    i0, i1 = _tails(X, E, MU, SG, s)
    # a piece [a, b] is sgn * (tail(b) - tail(a))
    p0 = jnp.stack([i0[0], i0[1], i0[3] - i0[2], s3 * (i0[5] - i0[4]), s4 * (i0[7] - i0[6]),
                    i0[8] - i0[9]])
    p1 = jnp.stack([i1[0], i1[1], i1[3] - i1[2], s3 * (i1[5] - i1[4]), s4 * (i1[7] - i1[6]),
                    i1[8] - i1[9]])
    above = p0[0] + p0[1] + p0[4] + p0[5]
    mass = jnp.sum(p0, axis=0)
    return above, jnp.sum(p1, axis=0) + g * mass, mass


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


def _pmf(m, u):
    """Poisson probability e^{-u} u^m / m! (u >= 0 on the support, 0 for u < 0)."""
    pos = u > 0.0
    us = jnp.where(pos, u, 1.0)
    val = jnp.exp(m * jnp.log(us) - us - gammaln(m + 1.0))
    return jnp.where(pos, val, jnp.where(u == 0.0, (m == 0).astype(u.dtype), 0.0))


def _sharp_cohort(g, k, L, n):
    """Reborn descendants of a unit mass yielding at rate k per strain from g = 0.

    Generation j (j >= 1) yields at Y_j = (j-1) l_c + Gamma(j, k).  With x = g - (j-1) l_c
    and F_j the Gamma(j, k) CDF, its reborn elements below threshold carry mass
    F_j(x) - F_j(x - l_c) and stress x [F_j(x) - F_j(x-l_c)] - (j/k)[F_{j+1}(x) - F_{j+1}(x-l_c)],
    those above threshold (w = x - l_c) mass pois(j; kw) and stress
    (w + l_c) pois(j; kw) - (j/k) pois(j+1; kw).  F_j on the shifted grid is carried from
    generation to generation (a shift by l_c is exactly n grid steps):
    F_{j+1}(k(g - j l_c)) = F_j(k(g - l_c - (j-1) l_c)) - pois(j; k(g - j l_c)).
    Returns (stress, mass, yield rate per strain), all on the grid g."""
    T = g.shape[0]
    J = int(math.floor(float((T - 1) * L / n) / L + 1e-9)) + 1  # generations with x >= 0
    shift = lambda v: jnp.concatenate([jnp.zeros((n,), v.dtype), v[:-n]])

    h = L / n
    idx = jnp.arange(T, dtype=g.dtype)

    def gen(carry, j):
        Fj, sig, mass, yld = carry          # Fj = F_j(x_j) on the grid
        x = (idx - (j - 1.0) * n) * h       # exact zero where a generation starts
        u = k * x
        p_jm1, p_j, p_jp1 = _pmf(j - 1.0, u), _pmf(j, u), _pmf(j + 1.0, u)
        Fj1 = jnp.where(x >= 0.0, Fj - p_j, 0.0)  # F_{j+1}(x)
        mid_mass = Fj - shift(Fj)
        mid = x * mid_mass - (j / k) * (Fj1 - shift(Fj1))
        up_mass = shift(p_j)
        up = x * up_mass - (j / k) * shift(p_jp1)
        carry = (shift(Fj1), sig + mid + up, mass + mid_mass + up_mass, yld + k * p_jm1)
        return carry, None

    F1 = -jnp.expm1(-k * g)
    z = jnp.zeros_like(g)
    (_, sig, mass, yld), _ = lax.scan(gen, (F1, z, z, z), jnp.arange(1, J + 1, dtype=g.dtype))
    return sig, mass, yld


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
    """Check a parameter in Python when it is concrete; traced values pass through."""
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return
    if arr.ndim:
        raise ValueError(f"{name} must be a scalar (use jax.vmap for batches), got shape {arr.shape}")
    if not (arr > 0 and np.isfinite(arr)):
        raise ValueError(f"{name} must be positive and finite, got {float(arr)}")


def _sizes(strain_max, n, G):
    """Grid sizes: L, h, points returned T, padded points Tp = n + 1 + nc*c, chunk c, nc."""
    L = math.sqrt(2.0 / G)
    h = L / n
    nsteps = max(1, math.ceil(strain_max / h - 1e-9))
    c = max(d for d in range(1, min(n, 512) + 1) if n % d == 0)  # chunk length, divides n
    nc = max(0, math.ceil((nsteps - n) / c))
    return L, h, nsteps + 1, n + 1 + nc * c, c, nc


def master_equation_solve(gdot, ltilde, strain_max, *, tau0=1.0, G=1.0, n_per_lc=1000):
    """Full solution on the grid g_i = i*h, h = l_c/n_per_lc, i = 0 .. ceil(strain_max/h).

    gdot, ltilde, tau0: scalars, may be traced (jit / vmap / grad); strain_max, G, n_per_lc:
    static.  Returns a dict of (T,) arrays: ``strain``; ``sigma`` = G int l P dl (no solvent
    term); ``y``, the yield rate per unit strain (per unit time: gdot*y; sampled point values,
    so the sharp-cohort pulses of width ~1/k are not resolved when k h > 1); ``above``, the
    fraction of elements above threshold (= y/k); ``mass``, the total probability (1 up to the
    O(h^2) error: a diagnostic)."""
    from ._runtime import require_x64

    require_x64("master_equation_solve")
    strain_max, G = _check_static(strain_max, n_per_lc, G)
    for name, v in (("gdot", gdot), ("ltilde", ltilde), ("tau0", tau0)):
        _check_value(name, v)
    return _solve(gdot, ltilde, tau0, strain_max, n_per_lc, G)


@partial(jax.jit, static_argnums=(3, 4, 5))
def _solve(gdot, ltilde, tau0, strain_max, n, G):
    L, h, T, Tp, c, nc = _sizes(strain_max, n, G)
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

    # The initially-above mass a0 = 2 Phi(-l_c/ltilde) yields within ~1/k of g = 0: a spike
    # in y far narrower than h when k h >> 1.  Its source k a0 e^{-kg} and all its descendants
    # (the "sharp cohort") are handled exactly by _sharp_cohort; the piecewise-linear renewal
    # below only sees the remaining, smooth, source.
    a0 = 2.0 * ndtr(-L / s)
    A0r = A0 - a0 * jnp.exp(-k * g)
    y_first = k * A0r[: n + 1]
    A0_chunks = A0r[n + 1:].reshape(nc, c)

    # x_{j+1} = a x_j + b_j over a chunk of c steps as a matrix product:
    # x_{j0+m} = a^m x_{j0} + sum_{l<m} a^{m-1-l} b_l.
    im = jnp.arange(c, dtype=jnp.float64)
    diff = im[:, None] - im[None, :]
    Mpow = jnp.where(diff >= 0.0, jnp.exp(-z * jnp.maximum(diff, 0.0)), 0.0)
    apow = jnp.exp(-z * (im + 1.0))

    def chunk(carry, A0c):
        # yh = y_{i0-n} .. y_{i0}; this chunk is i0+1 .. i0+c (c <= n), which needs K, B at
        # i0+1-n .. i0+c-n, i.e. y only up to i0+c-n <= i0: explicit.
        K0, B0, yh = carry
        ya, yb = yh[:c], yh[1:c + 1]
        Kc = Mpow @ (wa * ya + wb * yb) + apow * K0
        Kf = jnp.concatenate([K0[None], Kc[:-1]])
        Bc = Mpow @ (a * h * Kf + ua * ya + ub * yb) + apow * B0
        ynew = k * (A0c + Kc)
        return (Kc[-1], Bc[-1], jnp.concatenate([yh[c:], ynew])), (ynew, Kc, Bc)

    zero = jnp.zeros((1,), jnp.float64)
    if nc > 0:
        z0 = jnp.zeros((), jnp.float64)
        _, (yc, Kc, Bc) = lax.scan(chunk, (z0, z0, y_first), A0_chunks)
        y = jnp.concatenate([y_first, yc.reshape(-1)])
        K = jnp.concatenate([zero, Kc.reshape(-1)])   # K_0 .. K_{Tp-1-n}
        B = jnp.concatenate([zero, Bc.reshape(-1)])
    else:
        y, K, B = y_first, zero, zero
    # delayed by l_c = n steps: reborn mass / stress above threshold
    Kd = jnp.concatenate([jnp.zeros((n,)), K])
    Bd = jnp.concatenate([jnp.zeros((n,)), B])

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

    sh_sig, sh_mass, sh_y = _sharp_cohort(g, k, L, n)

    sigma = G * (S0 + mid + L * Kd + Bd + a0 * sh_sig)
    yld = y + a0 * sh_y
    mass = M0 + mid_mass + Kd + a0 * sh_mass
    out = dict(strain=g, sigma=sigma, y=yld, above=yld / k, mass=mass)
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
