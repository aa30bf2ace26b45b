"""Linear stability of the homogeneous base state against shear banding (SI section 1).

Fluidity model.  Around the homogeneous ("banding forbidden") state (sigma(t), tau(t))
a heterogeneous mode cos(k y) of amplitudes (d_sigma, d_u), u = log tau, obeys

    d/dt (d_sigma, d_u) = A(t) (d_sigma, d_u)          (+ the model's noise on d_sigma)

with force balance (d_gdot = -d_sigma/eta), eta and the tau diffusion l0 kept.  A is
not written by hand: it is ``jax.jacfwd`` of the model's own method-of-lines vector field
(:func:`jaxyield.fluidity._banded_vf`, zero-flux walls, on ``cells`` cells) along the
mode, projected back onto it.  Reported over strain:

* ``eigenvalues`` of A and ``omega``, the growing one (largest real part) [1/tau0];
* ``omega_si`` = -g_gdot f_tau / f_gdot + g_tau, the SI's eigenvalue, from
  ``jax.jacfwd`` of the local laws :func:`jaxyield.fluidity.local_rates`;
* ``minus_dSigma_dt`` = -d_t Sigma, which the SI shows equals omega_si for Maxwell-like f
  with g_gdot = -tau, g_tau = -gdot (eta -> 0, gdot tau0 -> 0, k l0 -> 0);
* ``growth``: |d_gdot| of the linearised system (started from a heterogeneous age,
  d_u = 1, d_sigma = 0) relative to its value at the homogeneous stress peak, against
  ``growth_si`` = exp(int omega_si dt) (-f_tau/f_gdot)(t) / (-f_tau/f_gdot)(t_peak) (the SI's
  integrated form, the eigenvector-spinning term included) and ``growth_drop`` =
  exp(Sigma_peak - Sigma(t)) (the SI's exp(Delta Sigma));
* ``banding``: the mean degree of banding B = (gdot_max - gdot_min)/gdot that the linear
  system predicts at the run's noise level (the additive (delta gdot / sqrt 12) cos(pi y) dW
  on sigma: the mode's covariance C obeys dC/dt = A C + C A^T + b b^T; B = 2 cos(pi/2N)
  |d_gdot| / gdot, mean sqrt(2/pi) x its rms).

Everything is one diffrax solve (Kvaerno5, adaptive) of the base state, the tangent and
the covariance together, float64.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from functools import partial

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _validate as V
from . import fluidity as fl
from ._runtime import compiled, padded_length, save_grid, x64
from .observables import peak_index

__all__ = ["FluidityStability", "fluidity_mode_matrix", "fluidity_si_omega", "fluidity_stability",
           "diffusive_cutoff", "EPMStability", "epm_slow_curve", "epm_slow_peak", "epm_stability",
           "SGRStability", "sgr_stability", "SGRAgeingStability", "sgr_ageing_stability"]

DEFAULT_CELLS = fl.STREAMLINES["fast"]  # the banded solver's grid: A is what it integrates
# Kvaerno5 with a Chord iteration of its own tolerances: the default (VeryChord with the
# controller's) stalls at old ages (every step rejected at tw ~ 1e16, gdot ~ 1e-5)
_SOLVER = dfx.Kvaerno5(root_finder=optx.Chord(rtol=1e-9, atol=1e-9))
# The linear prediction of B is followed up to B_CAP and then frozen (a banded run's B
# saturates long before: the linear theory holds for B << 1); beyond it the solve of a
# mode grown by e^40 only costs steps (10^5 at gdot = 0.1, tw = 1e12).
B_CAP = 1e3


def _check_k(k, cells):
    """k must be m pi, 1 <= m < cells (the zero-flux modes cos(m pi y) of the grid)."""
    k = V.number("k", k, lo=0, lo_open=True)
    m = k / math.pi
    if abs(m - round(m)) > 1e-9 or not 1 <= round(m) < cells:
        raise ValueError(f"k must be m*pi with integer 1 <= m < cells={cells} (zero-flux modes; got {k!r})")
    return round(m) * math.pi


def _mode(k, cells):
    y = (jnp.arange(cells, dtype=jnp.float64) + 0.5) / cells
    return jnp.cos(k * y)


def fluidity_mode_matrix(p, sigma, tau, k=math.pi, cells=DEFAULT_CELLS, log_tau=False):
    """A [1/tau0], the 2x2 linearisation of the model's vector field for the mode
    cos(k y) around the homogeneous state (sigma [G], tau [tau0]) in the SI's variables
    (d_sigma, d_tau), or with log_tau=True in (d_sigma, d_u), u = log tau (what the
    tangent is integrated in: tau spans 1 ... 1e12): ``jax.jacfwd`` of the
    method-of-lines right-hand side on ``cells`` cells, projected onto the mode.  The
    eigenvalues differ between the two by the base state's own d_t log tau (a
    time-dependent change of variables); the SI's omega is for (d_sigma, d_tau)."""
    c = _mode(k, cells)
    proj = lambda f: jnp.dot(f, c) / jnp.dot(c, c)

    def rhs(amp):
        sig = sigma + amp[0] * c
        t = tau * jnp.exp(amp[1] * c) if log_tau else tau + amp[1] * c
        d = fl._banded_vf(None, jnp.stack([sig, t]), p)
        return jnp.stack([proj(d[0]), proj(d[1] / t if log_tau else d[1])])

    return jax.jacfwd(rhs)(jnp.zeros(2, jnp.float64))


def fluidity_si_omega(p, sigma, tau, gdot=None):
    """The SI's omega = -g_gdot f_tau / f_gdot + g_tau [1/tau0] at (gdot, sigma, tau), and
    -f_tau/f_gdot, from ``jax.jacfwd`` of :func:`jaxyield.fluidity.local_rates`."""
    gdot = p.gdot if gdot is None else gdot
    fg = lambda a: jnp.stack(fl.local_rates(a[0], a[1], a[2], p))
    J = jax.jacfwd(fg)(jnp.stack([gdot, sigma, tau]))  # rows f, g; columns gdot, sigma, tau
    f_gd, f_tau, g_gd, g_tau = J[0, 0], J[0, 2], J[1, 0], J[1, 2]
    return -g_gd * f_tau / f_gd + g_tau, -f_tau / f_gd


def _eig2(A):
    """Eigenvalues of a real 2x2 matrix (complex, the larger real part first)."""
    tr = A[0, 0] + A[1, 1]
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    disc = jnp.sqrt((0.25 * tr * tr - det).astype(jnp.complex128))
    return jnp.stack([0.5 * tr + disc, 0.5 * tr - disc])


def _span(cells):
    """(max - min) over the cells of cos(pi y), y the cell centres."""
    return 2.0 * jnp.cos(jnp.pi / (2 * cells))


def _solve(p, strain, k, cells, rtol):
    """(base, tangent, covariance, stats) at the saved strains: one Kvaerno5 solve."""
    b = fl._noise_amplitude(p) * jnp.where(jnp.abs(k - jnp.pi) < 1e-9, 1.0, 0.0)
    c_cap = (B_CAP * p.eta * p.gdot / (_span(cells) * jnp.sqrt(2.0 / jnp.pi))) ** 2

    def vf(t, y, args):
        sigma, u, x, C = y
        base = fl._banded_vf(t, jnp.stack([sigma[None], jnp.exp(u)[None]]), p)
        A = fluidity_mode_matrix(p, sigma, jnp.exp(u), k, cells, log_tau=True)
        grow = C[0, 0] < c_cap  # the covariance frozen once the predicted B passes B_CAP
        return (base[0, 0], base[1, 0] * jnp.exp(-u), jnp.where(jnp.max(jnp.abs(x)) < 1e30, A @ x, 0.0),
                jnp.where(grow, A @ C + C @ A.T + jnp.array([[b * b, 0.0], [0.0, 0.0]]), 0.0))

    y0 = (jnp.zeros(()), jnp.log(p.tw), jnp.array([0.0, 1.0]), jnp.zeros((2, 2)))
    ts = strain / p.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(vf), _SOLVER, ts[0], ts[-1], None, y0, saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=dfx.PIDController(rtol=rtol, atol=1e-12 * (1.0 + b * b)), max_steps=100_000,
        throw=False)
    return sol.ys, sol.stats["num_steps"], sol.result == dfx.RESULTS.successful


def _analyse(p, strain, k, cells, rtol):
    (sigma, u, x, C), n_steps, ok = _solve(p, strain, k, cells, rtol)
    tau = jnp.exp(u)
    A = jax.vmap(lambda s, t: fluidity_mode_matrix(p, s, t, k, cells))(sigma, tau)
    eig = jax.vmap(_eig2)(A)
    om_si, ratio = jax.vmap(lambda s, t: fluidity_si_omega(p, s, t))(sigma, tau)
    f, _ = fl.local_rates(p.gdot, sigma, tau, p)
    Sigma = sigma + p.eta * p.gdot
    # d_gdot of the mode = -d_sigma/eta (force balance); B = range over the cells / gdot
    rms = jnp.sqrt(jnp.maximum(C[:, 0, 0], 0.0)) / p.eta
    banding = jnp.minimum(_span(cells) * jnp.sqrt(2.0 / jnp.pi) * rms / p.gdot, B_CAP)
    return dict(sigma=sigma, tau=tau, Sigma=Sigma, minus_dSigma_dt=-f, eigenvalues=eig, omega=eig[:, 0].real,
                omega_si=om_si, ratio_si=ratio, dgdot_tangent=-x[:, 0] / p.eta, banding=banding, A=A,
                n_steps=n_steps, ok=ok)


@dataclasses.dataclass
class FluidityStability:
    """The linear analysis along one homogeneous run (numpy arrays over ``strain``; rates
    in 1/tau0).  :meth:`summary` gives the scalar report."""

    params: object
    k: float
    cells: int
    strain: np.ndarray
    Sigma: np.ndarray
    tau: np.ndarray
    eigenvalues: np.ndarray        # (T, 2) complex, the growing one first
    omega: np.ndarray              # its real part
    omega_si: np.ndarray
    minus_dSigma_dt: np.ndarray
    growth: np.ndarray             # |d_gdot| / its value at the peak (linearised system)
    growth_si: np.ndarray
    growth_drop: np.ndarray
    banding: np.ndarray            # predicted mean B(strain) at the run's noise
    A: np.ndarray                  # (T, 2, 2)
    n_steps: int
    ok: bool
    wall_s: float
    measured: object = None        # a banded jaxyield.Run, when requested

    @property
    def i_peak(self):
        return int(peak_index(self.Sigma)[0])

    def summary(self):
        """Scalars (JSON-ready): omega_max, strain_omega_positive (first strain where
        omega > 0, None if never), rel_err_omega_vs_minus_dSigma_dt (max over omega > 0 of
        |omega + d_t Sigma| / max |d_t Sigma|; the same for the SI's formula),
        predicted_B_max (max over strain of the predicted mean B, at most B_CAP;
        predicted_B_capped says it got there), measured_B_max (seed
        mean, when a banded run was requested), the drop Delta Sigma after the peak and
        the linear growth over it against exp(Delta Sigma)."""
        p = self.params
        pos = self.omega > 0
        scale = float(np.max(np.abs(self.minus_dSigma_dt)))
        err = np.abs(self.omega - self.minus_dSigma_dt) / scale
        err_si = np.abs(self.omega_si - self.minus_dSigma_dt) / scale
        ip = self.i_peak
        drop = float(self.Sigma[ip] - self.Sigma[ip:].min())
        j = ip + int(np.argmin(self.Sigma[ip:]))
        out = dict(model="fluidity", gdot=float(p.gdot), tw=float(p.tw), eta=float(p.eta), l0=float(p.l0),
                   delta=float(p.delta), k=self.k, cells=self.cells,
                   omega_max=float(self.omega.max()),
                   strain_at_omega_max=float(self.strain[int(np.argmax(self.omega))]),
                   strain_omega_positive=float(self.strain[np.argmax(pos)]) if pos.any() else None,
                   rel_err_omega_vs_minus_dSigma_dt=float(err[pos].max()) if pos.any() else None,
                   rel_err_omega_si_vs_minus_dSigma_dt=float(err_si[pos].max()) if pos.any() else None,
                   rel_err_omega_vs_omega_si=(float((np.abs(self.omega - self.omega_si) / scale)[pos].max())
                                              if pos.any() else None),
                   peak_stress=float(self.Sigma[ip]), strain_at_peak=float(self.strain[ip]),
                   stress_drop=drop, log_growth_over_drop=float(np.log(self.growth[j])),
                   log_growth_si_over_drop=float(np.log(self.growth_si[j])),
                   predicted_B_max=float(self.banding.max()),
                   predicted_B_capped=bool(self.banding.max() >= B_CAP * (1 - 1e-9)),
                   strain_at_predicted_B_max=float(self.strain[int(np.argmax(self.banding))]),
                   measured_B_max=None, n_steps=self.n_steps, ok=self.ok, wall_s=self.wall_s)
        if self.measured is not None:
            o = self.measured.observables()
            out["measured_B_max"] = float(np.nanmean(o["B_max"]))
            out["measured_B_max_se"] = (float(np.nanstd(o["B_max"], ddof=1) / np.sqrt(o["B_max"].size))
                                        if o["B_max"].size > 1 else None)
            out["measured_seeds"] = int(o["B_max"].size)
        return out


def _growth(an, strain, Sigma):
    """growth (linear system), growth_si and growth_drop, each 1 at the peak."""
    ip = int(peak_index(np.asarray(Sigma))[0])
    dg = np.abs(np.asarray(an["dgdot_tangent"]))
    growth = dg / dg[ip]
    t = np.asarray(strain) / float(an["gdot"])
    om = np.asarray(an["omega_si"])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (om[1:] + om[:-1]) * np.diff(t))])
    ratio = np.asarray(an["ratio_si"])
    with np.errstate(divide="ignore", invalid="ignore"):
        growth_si = np.exp(integral - integral[ip]) * ratio / ratio[ip]
    return growth, growth_si, np.exp(Sigma[ip] - Sigma)


def fluidity_stability(gdot, tw, *, eta=0.05, l0=1e-3, delta=0.01, k=math.pi, cells=DEFAULT_CELLS,
                       strain_max=None, dstrain=0.01, rtol=1e-9, banded=False, seeds=4, seed=0,
                       streamlines=None):
    """Linear stability along the fluidity model's homogeneous run at (gdot, tw); a
    :class:`FluidityStability`.  k: the mode's wavenumber, m pi (default pi, the noise's
    mode); cells: the grid of the model's vector field; strain_max: default the model's
    window.  banded=True also runs the banded model (``seeds`` realisations, fast method,
    ``streamlines`` cells) for the measured B_max."""
    with x64():
        p = fl.fluidity_params(gdot, tw, eta=eta, l0=l0, delta=delta)
        cells = V.integer("cells", cells, lo=2, hi=100_000)
        k = _check_k(k, cells)
        rtol = V.number("rtol", rtol, lo=1e-13, hi=1e-3)
        strain_max = fl.default_strain_max(p) if strain_max is None else V.number("strain_max", strain_max, lo=0,
                                                                                 lo_open=True)
        dstrain = V.number("dstrain", dstrain, lo=0, lo_open=True)
        grid, t_real = save_grid(strain_max, dstrain, fl.CAPACITY)  # padded: one kernel for all windows
        strain = grid[:t_real]
        t0 = time.perf_counter()
        exe, _ = compiled("fl-stability", (k, cells, rtol), lambda q, s: _analyse(q, s, k, cells, rtol), p,
                          jnp.asarray(grid))
        an = {name: np.asarray(v) for name, v in exe(p, jnp.asarray(grid)).items()}
        an = {name: (v[:t_real] if v.ndim and v.shape[0] == grid.shape[0] else v) for name, v in an.items()}
        an["gdot"] = float(p.gdot)
        growth, growth_si, growth_drop = _growth(an, strain, an["Sigma"])
        wall = time.perf_counter() - t0
        measured = None
        if banded:
            measured = fl.run_fluidity(gdot, tw, eta=eta, l0=l0, delta=delta, seeds=seeds, seed=seed,
                                       strain_max=strain_max, dstrain=dstrain, streamlines=streamlines)
            wall = time.perf_counter() - t0
        return FluidityStability(
            params=p, k=k, cells=cells, strain=strain, Sigma=an["Sigma"], tau=an["tau"], eigenvalues=an["eigenvalues"],
            omega=an["omega"], omega_si=an["omega_si"], minus_dSigma_dt=an["minus_dSigma_dt"], growth=growth,
            growth_si=growth_si, growth_drop=growth_drop, banding=an["banding"], A=an["A"],
            n_steps=int(an["n_steps"]), ok=bool(an["ok"]), wall_s=wall, measured=measured)


def diffusive_cutoff(tw, *, l0=1e-3, level=10.0, gdot_lo=1e-8, gdot_hi=1e-3, eta=0.05, delta=0.01, tol=0.01,
                     cells=DEFAULT_CELLS):
    """The shear rate [1/tau0] below which the predicted B_max at age tw stays under
    ``level``: bisection in log gdot on :func:`fluidity_stability`'s predicted_B_max (the
    linear theory with the tau diffusion kept), to ``tol`` decades.  ValueError when the
    bracket [gdot_lo, gdot_hi] does not straddle the level."""
    tw = V.number("tw", tw, lo=fl.TAU_FLOOR)
    lo = math.log10(V.number("gdot_lo", gdot_lo, lo=0, lo_open=True))
    hi = math.log10(V.number("gdot_hi", gdot_hi, lo=0, lo_open=True))
    if lo >= hi:
        raise ValueError(f"gdot_lo must be below gdot_hi (got {gdot_lo!r}, {gdot_hi!r})")

    def at(lg):
        return fluidity_stability(10.0**lg, tw, l0=l0, eta=eta, delta=delta, cells=cells).summary()["predicted_B_max"]

    b_lo, b_hi = at(lo), at(hi)
    if not (b_lo < level <= b_hi):
        raise ValueError(f"predicted B_max does not cross level={level:g} between gdot {gdot_lo:g} ({b_lo:.3g}) "
                         f"and {gdot_hi:g} ({b_hi:.3g})")
    a, b = lo, hi
    while b - a > tol:
        mid = 0.5 * (a + b)
        if at(mid) < level:
            a = mid
        else:
            b = mid
    return dict(tw=tw, l0=l0, level=level, gdot_cutoff=10.0 ** (0.5 * (a + b)), D_k2=(l0 * math.pi) ** 2)


# --------------------------------------------------------------------------- EPM (athermal)
#
# In slow shear an element yields as soon as it reaches l_c, so until any element has
# yielded twice (mean strain < l_c) a streamline's stress is a function of its strain and
# its own initial strains: sigma_n(gamma) = G [gamma + <l0'>_n - l_c F_n(gamma)], F_n the
# fraction of its elements with l_c - gamma < l0 < l_c, l0' = l0 for |l0| < l_c, else 0
# (those reset at once).  Averaged over the law N(0, ltilde^2) that is the homogeneous
# curve Sigma(gamma) = G [gamma - l_c (Phi(l_c/s) - Phi((l_c - gamma)/s))] (s = ltilde), whose
# slope G [1 - l_c P0(l_c - gamma)] is the SI's.  With force balance
# sigma_n + eta gdot_n = Sigma(t) and sigma_n = Sigma(gamma_bar) + Sigma' dgamma_n + dF_n,
#     eps d(dgamma_n)/d gamma_bar = -Sigma'(gamma_bar) dgamma_n - dF_n(gamma_bar),  eps = eta gdot,
# so for eps -> 0 dgamma_n = -dF_n/Sigma': the SI's dgamma(0)/d_gamma Sigma when dF_n is
# frozen at its initial value, dF_n(0) = -G dgamma(0).  dF_n also grows as elements yield
# (binomial noise l_c^2 F(1-F)/M); the realisation's own dF_n (from the run's initial
# strains) carries both.  The rates d gdot_n / gdot = d(dgamma_n)/d gamma_bar give B.


def epm_slow_curve(gamma, ltilde, G=1.0, E=1.0):
    """Slow-shear (gdot tau0 -> 0) homogeneous stress [G] of the athermal EPM at mean
    strain gamma, exact for 0 <= gamma <= l_c = sqrt(2E/G) (no element has yielded twice):
    G [gamma - l_c (Phi(l_c/ltilde) - Phi((l_c - gamma)/ltilde))] (no solvent term).
    Differentiable (jax.grad in gamma gives the SI's slope G [1 - l_c P0(l_c - gamma)])."""
    from jax.scipy.special import ndtr

    lc = math.sqrt(2.0 * E / G)
    return G * (gamma - lc * (ndtr(lc / ltilde) - ndtr((lc - gamma) / ltilde)))


@partial(jax.jit, static_argnums=(2, 3))
def _slow_slopes(gamma, ltilde, G, E):
    """(Sigma, d Sigma/d gamma, d2 Sigma/d gamma2) of the slow-shear curve, by autodiff."""
    f = lambda g: epm_slow_curve(g, ltilde, G, E)
    d1 = jax.grad(f)
    return jax.vmap(lambda g: jnp.stack([f(g), d1(g), jax.grad(d1)(g)]))(gamma).T


@partial(jax.jit, static_argnums=(2, 3))
def _slow_newton(x, ltilde, G, E):
    """Newton on d Sigma/d gamma = 0 from x (30 steps, autodiff derivatives)."""
    d1 = jax.grad(lambda g: epm_slow_curve(g, ltilde, G, E))
    d2 = jax.grad(d1)
    lc = math.sqrt(2.0 * E / G)
    return jax.lax.fori_loop(0, 30, lambda i, y: jnp.clip(y - d1(y) / d2(y), 0.0, lc), x)


def _slow_noise_var(gamma, ltilde, G=1.0, E=1.0):
    """Var over the law of one element's contribution s = l0' - l_c 1(l_c - gamma < l0 < l_c)
    to sigma_n / G (so Var dF_n = G^2 Var s / M): the SI's frozen part ltilde^2-like plus the
    binomial noise of the yields so far.  Closed form (Gaussian moments)."""
    from jax.scipy.special import ndtr

    lc = math.sqrt(2.0 * E / G)
    s = ltilde
    phi = lambda z: jnp.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    a, b = (lc - gamma) / s, lc / s
    p = ndtr(b) - ndtr(a)
    e_l2 = s * s * ((2.0 * ndtr(b) - 1.0) - 2.0 * b * phi(b))   # E[l0'^2]
    e_l1 = s * (phi(a) - phi(b))                                # E[l0 1(a s < l0 < b s)]
    return e_l2 - 2.0 * lc * e_l1 + lc * lc * p - (lc * p) ** 2


def epm_slow_peak(ltilde, G=1.0, E=1.0):
    """(strain at the slow-shear peak, peak stress [G]): the root of d Sigma/d gamma in
    (0, l_c) by Newton on autodiff derivatives (None if the curve has no peak there)."""
    lc = math.sqrt(2.0 * E / G)
    with x64():
        grid = np.linspace(0.0, lc, 4001)
        slope = np.asarray(_slow_slopes(jnp.asarray(grid), ltilde, G, E)[1])
        neg = np.nonzero(slope < 0)[0]
        if neg.size == 0:
            return None, None
        x = _slow_newton(jnp.float64(grid[neg[0]]), jnp.float64(ltilde), G, E)
        return float(x), float(epm_slow_curve(x, ltilde, G, E))


def _streamline_noise(p, key, n, m, strain):
    """dF_n(gamma) / G - its streamline mean, (n, T), of the run started from ``key`` (the
    paper scheme's initial strains), in the slow-shear bookkeeping above."""
    from . import epm as _epm

    k_init = jax.random.split(key, 3)[0]
    l0, _ = _epm.epm_law(p).start(k_init, n, m)
    l0 = l0.reshape(n, m).astype(jnp.float64)
    lc = p.lc
    inside = jnp.abs(l0) < lc
    lsum = jnp.sum(jnp.where(inside, l0, 0.0), axis=1) / m
    c = jnp.sort(jnp.where(inside, lc - l0, jnp.inf), axis=1)         # strain at which each yields
    crossed = jax.vmap(lambda cn: jnp.searchsorted(cn, strain, side="right"))(c) / m
    F = lsum[:, None] - lc * crossed                                 # sigma_n/G - gamma
    return F - jnp.mean(F, axis=0, keepdims=True)


def _epm_linear(p, dF, strain, slope):
    """The linear response along the grid: dgamma_n (n, T) of eps d(dgamma)/d gamma =
    -Sigma' dgamma - dF (exponential integration, coefficients frozen on each interval at
    its left end; dgamma = 0 at gamma = 0) and the rates d(dgamma_n)/d gamma_bar (n, T)."""
    eps = p.eta * p.gdot
    h = jnp.diff(strain)
    z = slope[:-1] * h / eps
    decay = jnp.exp(-z)
    phi = jnp.where(jnp.abs(z) > 1e-8, -jnp.expm1(-z) / jnp.where(jnp.abs(z) > 1e-8, z, 1.0), 1.0 - 0.5 * z)

    def step(dg, j):
        # past the peak the mode grows as exp(int |Sigma'| / eps): bounded so it stays finite
        nxt = jnp.clip(dg * decay[j] - dF[:, j] * (h[j] / eps) * phi[j], -1e100, 1e100)
        return nxt, nxt

    _, dgs = jax.lax.scan(step, jnp.zeros(dF.shape[0]), jnp.arange(h.shape[0]))
    dgam = jnp.concatenate([jnp.zeros((dF.shape[0], 1)), dgs.T], axis=1)
    rate = -(slope[None, :] * dgam + dF) / eps
    return dgam, rate


def _freeze_at_cap(banding, dgam):
    """B (..., T) and the linear dgamma (..., N, T) frozen from where B first reaches
    B_CAP (the linear theory holds for B << 1; past it the mode only grows by e^{many})."""
    capped = np.maximum.accumulate(~(banding < B_CAP), axis=-1)
    first = np.where(capped.any(axis=-1), np.argmax(capped, axis=-1), banding.shape[-1] - 1)
    frozen = np.take_along_axis(dgam, first[..., None, None] * np.ones(dgam.shape[:-1] + (1,), int), axis=-1)
    return np.where(capped, B_CAP, banding), np.where(capped[..., None, :], frozen, dgam)


class _MeasuredHeterogeneity:
    """Comparisons of a slow-shear analysis with its banded runs (measured_dgamma,
    measured_strain, strain, strain_peak)."""

    def health(self, **curves):
        """(ok, failure): False and a one-line cause where a computed curve (or the banded
        runs' B) is not finite everywhere; the numbers of the summary then mean nothing."""
        if self.measured_banding is not None:
            curves["measured_banding"] = self.measured_banding
        bad = [name for name, a in curves.items() if not np.all(np.isfinite(np.asarray(a, float)))]
        return not bad, ("non-finite " + ", ".join(bad) if bad else None)

    @staticmethod
    def rms(a):
        """rms over every axis but the last (seeds, streamlines)."""
        return np.sqrt(np.mean(np.asarray(a) ** 2, axis=tuple(range(a.ndim - 1))))

    def rel_err(self, pred, against=None, start=0.2, before=0.15):
        """max |a / pred - 1| over the saves from ``start`` to ``before`` short of the peak,
        a = ``against`` on self.strain (default: the measured rms dgamma of the banded runs,
        on their own saves): how well a prediction of the heterogeneity holds on its way to
        the peak (None without those curves or without a window)."""
        if against is None:
            if self.measured_dgamma is None:
                return None
            s, a = self.measured_strain, self.rms(self.measured_dgamma)
        else:
            s, a = self.strain, np.asarray(against)
        stop = (self.strain_peak if self.strain_peak is not None else float(self.strain[-1])) - before
        want = np.interp(s, self.strain, pred)
        idx = (s >= start) & (s < stop) & (want > 0)
        if not idx.any():
            return None
        return float(np.max(np.abs(a[idx] / want[idx] - 1.0)))

    def holds_until(self, pred, tol=0.25, start=0.2):
        """The strain (from ``start``, before the peak) after which the measured rms dgamma
        leaves the band [1/(1+tol), 1+tol] x ``pred`` for good: the last save within it
        (so early scatter of a few discrete yields does not end the comparison)."""
        if self.measured_dgamma is None:
            return None
        s = self.measured_strain
        meas = self.rms(self.measured_dgamma)
        want = np.interp(s, self.strain, pred)
        stop = self.strain_peak if self.strain_peak is not None else self.strain[-1]
        idx = np.nonzero((s >= start) & (s < stop))[0]
        if idx.size == 0:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            good = np.abs(np.log(meas[idx] / want[idx])) <= np.log1p(tol)
        return float(s[idx[np.nonzero(good)[0][-1]]]) if good.any() else None


@dataclasses.dataclass
class EPMStability(_MeasuredHeterogeneity):
    """The slow-shear linear analysis of the athermal EPM (numpy arrays over ``strain``,
    the mean strain 0 ... l_c)."""

    params: object
    streamlines: int
    elements: int
    strain: np.ndarray
    Sigma: np.ndarray              # slow-shear homogeneous curve [G] (with eta gdot)
    dSigma: np.ndarray             # d Sigma / d gamma (autodiff)
    d2Sigma: np.ndarray
    strain_peak: float             # root of d Sigma/d gamma (None: no peak before l_c)
    dgamma_si: np.ndarray          # rms dgamma: dgamma(0) / d Sigma, dgamma(0) = rms of the initial offsets
    dgamma_noise: np.ndarray       # rms dgamma with the yields' binomial noise: sqrt(Var dF / M) / |d Sigma|
    dgamma_linear: np.ndarray      # (seeds, N, T) the linear response of each realisation (eps kept)
    banding_linear: np.ndarray     # (seeds, T) its B = var_n of the rates / gdot^2 (the EPM's measure)
    master_strain_peak: float      # the master equation's first peak at the run's gdot
    wall_s: float
    measured_dgamma: np.ndarray = None   # (seeds, N, T') from the banded runs (paper scheme)
    measured_strain: np.ndarray = None
    measured_banding: np.ndarray = None  # (seeds, T') B of the banded runs

    def summary(self):
        p = self.params
        gp = self.strain_peak
        eps = float(p.eta * p.gdot)
        om = -self.dSigma / float(p.eta)          # growth rate of dgamma in time [1/tau0] (G = 1)
        pos = om > 0
        b_pred = self.banding_linear
        out = dict(model="epm", gdot=float(p.gdot), ltilde=float(p.ltilde), eta=float(p.eta), w=float(p.w),
                   streamlines=self.streamlines, elements=self.elements, seeds=int(self.dgamma_linear.shape[0]),
                   strain_at_peak=gp, strain_at_peak_master=self.master_strain_peak,
                   peak_stress=float(self.Sigma[peak_index(self.Sigma)[0]]),
                   omega_max=float(om.max()),
                   strain_omega_positive=float(self.strain[np.argmax(pos)]) if pos.any() else None,
                   # the SI's dgamma d_gamma Sigma = dgamma(0), constant towards the peak, against the
                   # linear response with eps = eta gdot kept and against the banded runs' streamlines
                   rel_err_linear_vs_si=self.rel_err(self.dgamma_si, self.rms(self.dgamma_linear)),
                   rel_err_measured_vs_si=self.rel_err(self.dgamma_si),
                   rel_err_measured_vs_linear=self.rel_err(self.rms(self.dgamma_linear)),
                   eps=eps,
                   dgamma0=float(self.dgamma_si[0]),
                   predicted_B_max=float(np.mean(b_pred.max(axis=-1))),
                   predicted_B_capped=bool(np.any(b_pred.max(axis=-1) >= B_CAP * (1 - 1e-9))),
                   measured_B_max=None, wall_s=self.wall_s)
        out["ok"], out["failure"] = self.health(Sigma=self.Sigma, dSigma=self.dSigma,
                                                dgamma_linear=self.dgamma_linear, banding_linear=b_pred)
        if self.measured_dgamma is not None:
            out["measured_B_max"] = float(np.mean(np.max(self.measured_banding, axis=-1)))
            for name, pred in (("si", self.dgamma_si), ("noise", self.dgamma_noise),
                               ("linear", self.rms(self.dgamma_linear))):
                h = self.holds_until(pred)
                out[f"holds_until_{name}"] = h
                out[f"distance_to_peak_{name}"] = (None if h is None or gp is None else float(gp - h))
        return out


def epm_stability(gdot, ltilde, *, eta=0.05, w=0.05, streamlines=20, elements=4000, seeds=4, seed=0,
                  dstrain=1e-4, banded=False, dt=None, save_every=0.005):
    """The athermal EPM's slow-shear linear analysis at (gdot, ltilde); an
    :class:`EPMStability`.  The homogeneous slow-shear curve and its slopes by autodiff;
    the SI's dgamma(0)/d_gamma Sigma with dgamma(0) the rms initial offset of a streamline
    (ltilde / sqrt(M)), the same with the yields' binomial noise, and the linear response
    (eps = eta gdot kept) of each realisation's own initial strains (seeds from ``seed``,
    the keys the paper scheme's runs use).  banded=True also runs the banded ensemble (the
    paper's scheme, time step dt, default 0.05) with the same keys and records each
    streamline's strain at every save (``save_every``) for the measured heterogeneity."""
    from . import epm as _epm
    from ._epm_master import master_equation_curve
    from .observables import first_peak

    t0 = time.perf_counter()
    with x64():
        p = _epm.epm_params(gdot, ltilde, eta=eta, w=w)
        n = V.integer("streamlines", streamlines, lo=2, hi=10_000)
        m = V.integer("elements", elements, lo=10, hi=10_000_000)
        seeds = V.integer("seeds", seeds, lo=1, hi=10_000)
        seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
        dstrain = V.number("dstrain", dstrain, lo=1e-7, hi=0.01)
        lc = float(p.lc)
        T = int(math.ceil(lc / dstrain))
        strain = jnp.asarray(np.linspace(0.0, lc * (1 - 1e-12), T + 1))
        S, d1, d2 = (np.asarray(a) for a in _slow_slopes(strain, p.ltilde, p.G, p.E))
        gp, _ = epm_slow_peak(float(p.ltilde), p.G, p.E)
        frozen = float(p.ltilde) / math.sqrt(m) * math.sqrt((n - 1) / n)
        with np.errstate(divide="ignore"):
            dg_si = frozen / np.abs(d1)
            var = np.asarray(_slow_noise_var(strain, p.ltilde, p.G, p.E))
            dg_noise = np.sqrt(var / m * (n - 1) / n) / np.abs(d1)
        keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
        dgam, rate = (np.asarray(a) for a in _epm_runs_linear(p, keys, strain, jnp.asarray(d1), n, m))
        with np.errstate(invalid="ignore", over="ignore"):
            banding = rate.var(axis=1)   # the EPM's B: var_n(gdot_n) / gdot^2
        # over the first 20 eps of strain the initial offsets relax (rates ~ dF/eps): not
        # banding, so those points take the value after them (the ensemble's readout does
        # the same); then frozen at B_CAP
        j0 = min(int(np.searchsorted(np.asarray(strain), 20.0 * float(p.eta * p.gdot))), banding.shape[1] - 1)
        banding[:, :j0] = banding[:, j0:j0 + 1]
        banding, dgam = _freeze_at_cap(banding, dgam)
        ms, msig = master_equation_curve(p.gdot, p.ltilde, 3.0, eta=p.eta)
        mpk = first_peak(np.asarray(ms), np.asarray(msig))
        out = EPMStability(p, n, m, np.asarray(strain), S + float(p.eta * p.gdot), d1, d2, gp, dg_si, dg_noise,
                           dgam, banding, float(mpk[1]) if mpk[2] else None, 0.0)
        if banded:
            dt = _epm.PAPER_DT if dt is None else V.number("dt", dt, lo=0, lo_open=True)
            save = np.linspace(0.0, lc * (1 - 1e-9), int(math.ceil(lc / save_every)) + 1)
            curves, gam = _epm_paper_runs(p, keys, jnp.asarray(save), n, m, float(dt))
            gam = np.asarray(gam)                                      # (seeds, T'-1, n)
            gam = np.concatenate([np.zeros((seeds, 1, n)), gam], axis=1).transpose(0, 2, 1)
            out.measured_dgamma = gam - gam.mean(axis=1, keepdims=True)
            out.measured_strain = save
            out.measured_banding = np.asarray(curves.banding)
        out.wall_s = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- SGR (athermal protocols)
#
# The same quasi-static force balance as the EPM's, on SGR's deterministic homogeneous limit
# (the renewal curve, any gdot).  Every element starts at l = 0, so unlike the EPM there is
# no initial offset (dgamma(0) = 0): a streamline departs from the mean only through its seed
# E -> E (1 + delta_n), delta_n = delta sin(2 pi y_n), and through the sampling of its M
# elements.  sigma_n = Sigma(gamma_n) + delta_n d_s Sigma + noise, d_s Sigma = d<l>/d scale by
# autodiff through the renewal curve, and Var(noise) = (<l^2> - <l>^2) / M (one element's
# strain, by the same renewal).  Quasi-static: dgamma_n = -(delta_n d_s Sigma + noise_n)/Sigma'.
# The linear response (eps = eta gdot kept, as for the EPM) is driven by each run's own
# elements: the banded run's initial depths (its key), seed included, each element's later
# depths from rho, in homogeneous shear (:func:`_sgr_streamline_forcing`); so its B is the
# prediction at the run's noise level, and the seed's response alone is kept beside it.


def _seed_offsets(n, delta):
    """delta sin(2 pi y_n), y_n = (n + 1/2)/N, minus its mean (what force balance sees)."""
    d = delta * np.sin(2 * np.pi * (np.arange(n) + 0.5) / n)
    return d - d.mean()


def _sgr_streamline_forcing(p, key, n, m, strain, renewals):
    """sigma_n/G - gamma (n, T) of the M elements of each streamline of the run started from
    ``key`` (the paper scheme's initial depths, seed included), in homogeneous shear at
    gdot without coupling: independent elements at x = 0, each yielding when its strain
    since birth passes its threshold sqrt(2E/k) by gdot tau0 Exp(1) (rate 1/tau0 above
    threshold) and releasing that strain; the first E is the run's own, the next
    ``renewals`` - 1 from rho.  Also the fraction of elements whose last sampled yield
    falls within the grid (0: enough renewals sampled)."""
    from . import sgr as _sgr

    _, thr = _sgr.sgr_law(p).start(jax.random.split(key, 3)[0], n, m)
    k_e, k_d = jax.random.split(jax.random.fold_in(key, 0x5E7))
    later = jnp.sqrt(2.0 * p.xg * jax.random.exponential(k_e, (n, m, renewals - 1), jnp.float64) / p.G)
    inc = (jnp.concatenate([thr.reshape(n, m, 1).astype(jnp.float64), later], axis=2)
           + p.gdot * p.tau0 * jax.random.exponential(k_d, (n, m, renewals), jnp.float64))
    at = jnp.cumsum(inc, axis=2)
    short = jnp.mean(at[..., -1] <= strain[-1])
    at, inc = at.reshape(n, -1), inc.reshape(n, -1)
    order = jnp.argsort(at, axis=1)
    released = jnp.cumsum(jnp.take_along_axis(inc, order, axis=1), axis=1)
    idx = jax.vmap(lambda t: jnp.searchsorted(t, strain, side="right"))(jnp.take_along_axis(at, order, axis=1))
    rel = jnp.where(idx > 0, jnp.take_along_axis(released, jnp.maximum(idx - 1, 0), axis=1), 0.0)
    return -rel / m, short


@functools.partial(jax.jit, static_argnums=(4, 5, 6))
def _sgr_runs_linear(p, keys, grid, slope, n, m, renewals):
    """(dgamma, rates, short) of :func:`_epm_linear` driven by each run's own elements
    (:func:`_sgr_streamline_forcing`), one run (key) at a time: memory ~ N M renewals."""
    def one(k):
        F, short = _sgr_streamline_forcing(p, k, n, m, grid, renewals)
        return _epm_linear(p, F - jnp.mean(F, axis=0, keepdims=True), grid, slope) + (short,)
    return jax.lax.map(one, keys)


# Module-level compiled pieces (parameters as arguments, sizes static), so that a new
# gdot or annealing value reuses them instead of compiling closures over p on every call.

def _streamline_strain(p, st):
    """What the banded runs record at every save: each streamline's strain."""
    return st.gamma


_epm_linear_jit = jax.jit(_epm_linear)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _epm_runs_linear(p, keys, strain, slope, n, m):
    """:func:`_epm_linear` driven by each key's frozen streamline noise (vmapped)."""
    return jax.vmap(lambda k: _epm_linear(p, _streamline_noise(p, k, n, m, strain), strain, slope))(keys)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _epm_paper_runs(p, keys, save, n, m, dt):
    """Banded EPM runs (the paper's scheme) recording each streamline's strain."""
    from . import epm as _epm

    return jax.vmap(lambda k: _epm.solve_epm(p, k, save, method="paper", streamlines=n, elements=m, dt=dt,
                                             observe=_streamline_strain))(keys)


@functools.partial(jax.jit, static_argnums=(3,))
def _sgr_moments(p, du, scale, L):
    """The renewal curve's first two moments on L strains of du (see sgr.renewal_moments)."""
    from . import sgr as _sgr

    return _sgr.renewal_moments(p, L, du, scale=scale)


def _bucket(L, base=129):
    """The padded strain-grid length of an SGR analysis (see _runtime.padded_length), so
    that a new window (a new x0, alpha, tw or gdot) reuses a compiled kernel.  The analyses
    are causal along strain, so their first L points do not see the padding."""
    return padded_length(L, base)


@functools.partial(jax.jit, static_argnums=(1,))
def _peak_search_moment(p, L):
    """<l> of the renewal curve on L strains of 0.01 (the default window's peak search)."""
    from . import sgr as _sgr

    return _sgr.renewal_moments(p, L, 0.01, second=False)[0]


def _default_window(p, past):
    """The renewal curve's first peak (searched within sgr.default_strain_max on a 0.01
    grid) plus ``past``; sgr.default_strain_max itself where no peak is found."""
    from . import sgr as _sgr
    from .observables import first_peak

    win = _sgr.default_strain_max(p)
    L0 = int(round(win / 0.01)) + 1
    m1 = np.asarray(_peak_search_moment(p, _bucket(L0)))[:L0]
    pk = first_peak(0.01 * np.arange(L0), m1)
    return (float(pk[1]) if pk[2] else win) + past


def _pad_edge(a, Lb):
    """a (..., L) padded along its last axis to Lb by repeating its last value."""
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[..., -1:], Lb - a.shape[-1], axis=-1)], axis=-1)


@functools.partial(jax.jit, static_argnums=(5, 6, 7))
def _sgr_paper_runs(p, law, keys, save, dt, n, m, chunk):
    """Banded SGR runs (the paper's scheme) recording each streamline's strain."""
    from . import _ensemble

    return jax.vmap(lambda k: _ensemble.solve_paper(p, law, k, save, n, m, False, dt, chunk,
                                                    _streamline_strain))(keys)


@dataclasses.dataclass
class SGRStability(_MeasuredHeterogeneity):
    """The athermal SGR's quasi-static linear analysis (numpy arrays over ``strain``)."""

    params: object
    streamlines: int
    elements: int
    strain: np.ndarray
    Sigma: np.ndarray          # the renewal curve [G] (with eta gdot)
    dSigma: np.ndarray         # d Sigma / d gamma (second-order differences of the smooth curve)
    dSeed: np.ndarray          # d Sigma / d scale of the initial depths (autodiff through the renewal)
    var_l: np.ndarray          # one element's strain variance <l^2> - <l>^2
    strain_peak: float
    dgamma_seed: np.ndarray    # rms over streamlines of the seed's quasi-static response
    dgamma_noise: np.ndarray   # rms of the sampling noise's
    dgamma_linear: np.ndarray  # (seeds, N, T) each run's linear response (eps = eta gdot kept) to its
                               # sampled elements' stress (seed and noise), frozen where B reaches B_CAP
    banding_linear: np.ndarray  # (seeds, T) its B = std_n(gdot_n)/gdot (SGR's measure)
    dgamma_seed_linear: np.ndarray  # (N, T) the seed's linear response alone
    banding_seed: np.ndarray   # (T,) its B
    renewals: int              # yields sampled an element (enough for the window)
    wall_s: float
    measured_dgamma: np.ndarray = None
    measured_strain: np.ndarray = None
    measured_banding: np.ndarray = None

    def dgamma_quasistatic(self):
        return np.sqrt(self.dgamma_seed**2 + self.dgamma_noise**2)

    def summary(self):
        p = self.params
        eps = float(p.eta * p.gdot)
        om = -self.dSigma / float(p.eta)
        pos = om > 0
        ann = ANNEALING_SGR[p.protocol]
        qs = self.dgamma_quasistatic()
        # from where the prediction reaches 1e-4 (a few yields a streamline: before, the
        # measured heterogeneity is a handful of discrete events)
        start = float(self.strain[np.argmax(qs >= 1e-4)]) if np.any(qs >= 1e-4) else 0.2
        out = dict(model="sgr", protocol=p.protocol, gdot=float(p.gdot), **{ann: float(getattr(p, ann))},
                   eta=float(p.eta), w=float(p.w), delta=float(p.delta), streamlines=self.streamlines,
                   elements=self.elements, strain_at_peak=self.strain_peak,
                   peak_stress=float(self.Sigma[peak_index(self.Sigma)[0]]),
                   omega_max=float(om.max()),
                   strain_omega_positive=float(self.strain[np.argmax(pos)]) if pos.any() else None,
                   # the quasi-static dgamma = -(seed + noise stress) / d_gamma Sigma towards the peak,
                   # against the linear response (eps kept) and against the banded runs' streamlines
                   rel_err_linear_vs_quasistatic=self.rel_err(qs, self.rms(self.dgamma_linear), start, 0.4),
                   rel_err_measured_vs_quasistatic=self.rel_err(qs, None, start, 0.4),
                   eps=eps, seeds=int(self.banding_linear.shape[0]),
                   predicted_B_max=float(np.mean(self.banding_linear.max(axis=-1))),
                   predicted_B_capped=bool(np.any(self.banding_linear.max(axis=-1) >= B_CAP * (1 - 1e-9))),
                   predicted_B_at_peak=(float(np.mean(self.banding_linear[:, peak_index(self.Sigma)[0]]))),
                   predicted_B_max_seed=float(self.banding_seed.max()),
                   measured_B_max=None, wall_s=self.wall_s)
        out["ok"], out["failure"] = self.health(Sigma=self.Sigma, dSigma=self.dSigma, dSeed=self.dSeed,
                                                dgamma_seed=self.dgamma_seed, dgamma_noise=self.dgamma_noise,
                                                dgamma_linear=self.dgamma_linear, banding_linear=self.banding_linear,
                                                banding_seed=self.banding_seed)
        if self.measured_dgamma is not None:
            out["measured_B_max"] = float(np.mean(np.max(self.measured_banding, axis=-1)))
            out["compared_from"] = start
            for name, pred in (("quasistatic", qs), ("seed", self.dgamma_seed),
                               ("linear", self.rms(self.dgamma_linear))):
                h = self.holds_until(pred, start=start)
                out[f"holds_until_{name}"] = h
                out[f"distance_to_peak_{name}"] = (None if h is None or self.strain_peak is None
                                                   else float(self.strain_peak - h))
        return out


ANNEALING_SGR = {"cool": "alpha", "quench": "x0"}


def sgr_stability(gdot, annealing, *, protocol="quench", x0=None, x=None, eta=0.05, w=0.05, delta=1e-3,
                  streamlines=20, elements=4000, seeds=4, seed=0, strain_max=None, dstrain=None, banded=False,
                  dt=None, save_every=0.01, noise_samples=16, n_cells=256):
    """The SGR's linear analysis at (gdot, annealing).  Protocols ``cool`` (annealing
    alpha, from x0) and ``quench`` (annealing x0): the athermal quasi-static analysis, an
    :class:`SGRStability` (strain_max: default the renewal curve's first peak + 0.3;
    dstrain default 0.0025).  Protocol ``age`` (annealing tw, at temperature x, default
    0.3): the tangent of the cohort form along steady shear, an
    :class:`SGRAgeingStability` (see :func:`sgr_ageing_stability`).  banded=True also runs
    the banded ensemble (the paper's scheme, time step dt, default 0.05; seeds from
    ``seed``) recording each streamline's strain at every save."""
    from . import sgr as _sgr
    from .observables import first_peak

    t0 = time.perf_counter()
    protocol = V.choice("protocol", protocol, ("age",) + tuple(ANNEALING_SGR))
    if protocol == "age":
        if x0 is not None:
            raise ValueError("x0 does not apply to protocol age (its parameters: x, tw)")
        return sgr_ageing_stability(gdot, annealing, x=x, eta=eta, w=w, delta=delta, streamlines=streamlines,
                                    elements=elements, seeds=seeds, seed=seed, strain_max=strain_max,
                                    dstrain=0.02 if dstrain is None else dstrain, banded=banded, dt=dt,
                                    save_every=save_every, noise_samples=noise_samples, n_cells=n_cells)
    if x is not None:
        raise ValueError(f"x does not apply to protocol {protocol} (sheared at x = 0)")
    dstrain = 0.0025 if dstrain is None else dstrain
    with x64():
        kw = dict(x0=x0) if protocol == "cool" and x0 is not None else {}
        p = _sgr.sgr_params(gdot, annealing, protocol=protocol, eta=eta, w=w, delta=delta, **kw)
        n = V.integer("streamlines", streamlines, lo=3, hi=10_000)
        m = V.integer("elements", elements, lo=10, hi=10_000_000)
        seeds = V.integer("seeds", seeds, lo=1, hi=10_000)
        seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
        dstrain = V.number("dstrain", dstrain, lo=1e-5, hi=0.01)
        if strain_max is None:
            strain_max = _default_window(p, 0.3)
        strain_max = V.number("strain_max", strain_max, lo=0, lo_open=True)
        L = int(math.ceil(strain_max / dstrain)) + 1
        Lb = _bucket(L)
        strain = dstrain * np.arange(L)
        (m1, m2), (dm1, _) = jax.jvp(lambda sc: _sgr_moments(p, jnp.float64(dstrain), sc, Lb),
                                     (jnp.float64(0.0),), (jnp.float64(1.0),))
        m1, m2, dm1 = (np.asarray(a)[:L] for a in (m1, m2, dm1))
        S = p.G * m1
        slope = np.gradient(S, strain)
        pk = first_peak(strain, S)
        gp = float(pk[1]) if pk[2] else None
        offs = _seed_offsets(n, float(p.delta))
        rms_off = float(np.sqrt(np.mean(offs**2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            dg_seed = rms_off * np.abs(p.G * dm1) / np.abs(slope)
            dg_noise = np.sqrt(np.maximum(m2 - m1**2, 0.0) / m * (n - 1) / n) * p.G / np.abs(slope)
        # the linear runs on the padded grid (its last strain repeated: steps of zero strain
        # past the window, which change nothing), cut back to the window's L points
        grid, sl = jnp.asarray(_pad_edge(strain, Lb)), jnp.asarray(_pad_edge(slope, Lb))
        dF = jnp.asarray(_pad_edge(offs[:, None] * (p.G * dm1)[None, :], Lb))
        dgam_s, rate_s = (np.asarray(a)[..., :L] for a in _epm_linear_jit(p, dF, grid, sl))
        with np.errstate(invalid="ignore", over="ignore"):
            b_seed, dgam_s = _freeze_at_cap(rate_s.std(axis=0), dgam_s)
        # each run's own elements (seed and sampling noise), one run at a time (memory ~ N M renewals)
        keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
        for renewals in (16, 32, 64, 128, 256):
            dgam, rate, short = (np.asarray(a) for a in _sgr_runs_linear(p, keys, grid, sl, n, m, renewals))
            dgam, rate = dgam[..., :L], rate[..., :L]
            if short.max() == 0:
                break
        else:
            raise ValueError(f"strain_max ({strain[-1]:g}) too long: elements yield more than 256 times in it")
        with np.errstate(invalid="ignore", over="ignore"):
            banding, dgam = _freeze_at_cap(rate.std(axis=1), dgam)
        out = SGRStability(p, n, m, strain, S + float(p.eta * p.gdot), slope, p.G * dm1, m2 - m1**2, gp,
                           dg_seed, dg_noise, dgam, banding, dgam_s, b_seed, renewals, 0.0)
        if banded:
            _sgr_banded(out, p, strain[-1], n, m, seeds, seed, dt, save_every)
        out.wall_s = time.perf_counter() - t0
    return out


def _sgr_banded(out, p, strain_end, n, m, seeds, seed, dt, save_every):
    """Banded runs of ``p`` (the paper's scheme, time step dt, default 0.05; keys from
    ``seed``) recording each streamline's strain at every save: out.measured_*."""
    from . import _ensemble
    from . import sgr as _sgr

    dt = _sgr.PAPER_DT if dt is None else V.number("dt", dt, lo=0, lo_open=True)
    _ensemble.check_paper_stability(p, dt)
    save = np.linspace(0.0, strain_end, int(math.ceil(strain_end / save_every)) + 1)
    law = _sgr.sgr_law(p)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    curves, gam = _sgr_paper_runs(p, law, keys, jnp.asarray(save), jnp.float64(dt), n, m, min(512, n * m))
    gam = np.concatenate([np.zeros((seeds, 1, n)), np.asarray(gam)], axis=1).transpose(0, 2, 1)
    out.measured_dgamma = gam - gam.mean(axis=1, keepdims=True)
    out.measured_strain = save
    out.measured_banding = np.sqrt(np.asarray(curves.banding))


# --------------------------------------------------------------------------- SGR, thermal ageing
#
# At x > 0 the stress depends on the strain-rate history, not on strain alone, so the
# quasi-static balance above does not apply.  The base state is the cohort form of the
# homogeneous SGR (:func:`jaxyield.sgr.cohort_solver`, steps of strain du at gdot), and a
# streamline's deviation is its tangent (jax.linearize of the step): in each step the tangent
# state moves by the step's Jacobian, the streamline's extra strain increment d_dgamma enters
# through the step's derivative in dgamma, and force balance at the end of the step,
# d_sigma + eta d_gdot = 0 (d_gdot = d_dgamma/dt), fixes d_dgamma (implicit, so dt >> eta is
# fine).  Sources: the seed (the tangent of the initial depths' scale, 1 per unit delta_n)
# and the sampling of M elements, in the linear noise approximation: the initial law's
# multinomial noise, and in each step the binomial noise of each cell's yields and the
# multinomial noise of where the reborn elements land (mass-conserving; K realisations,
# the same linear system).  The (-1, +2, -1) coupling: a yield on streamline n kicks one
# element on each of n-1, n, n+1 by w l (-1, +2, -1), so streamline n gains
# w (2 Y_n - Y_{n-1} - Y_{n+1}) of the stresses Y the yields release; on a mode of
# wavenumber k that is w lam_k dY, lam_k = 2 - 2 cos(2 pi k / N), carried as a uniform shift
# of the streamline's elastic strain by w lam_k dY / G (the kicks land on random elements;
# to first order in the kick the law moves as a whole).  The seed is mode 1; the sampling
# noise, independent per streamline, spreads evenly over the N - 1 modes, so realisation i
# is given mode 1 + floor((i + 1/2)(N - 1)/K), a stratified average over them.


def coupling_eigenvalues(n, noise_samples):
    """(lam_seed, lam_noise (K,)): 2 - 2 cos(2 pi k / N) of the seed's mode k = 1 and of the
    modes the K noise realisations stand for (stratified over k = 1 .. N-1)."""
    k = 1 + np.floor((np.arange(noise_samples) + 0.5) * (n - 1) / noise_samples)
    lam = lambda kk: 2.0 - 2.0 * np.cos(2.0 * np.pi * kk / n)
    return float(lam(1)), lam(k)


def _sgr_thermal_linear(p, L, du, n_cells, m, keys, lam_seed=0.0, lam_noise=None):
    """Base stress (L,), the seed's d_dgamma per unit scale (L-1,) and the noise
    realisations' d_dgamma (K, L-1) along the steady-shear base state (keys (K,)); the
    coupling w acts on the seed's mode with lam_seed and on realisation i's with
    lam_noise[i] (default 0: no coupling)."""
    from . import sgr as _sgr

    init, step, stress = _sgr.cohort_solver(p, L, n_cells)
    dt = du / p.gdot
    st0 = init()
    zero = jax.tree_util.tree_map(jnp.zeros_like, st0)
    f64 = lambda v: jnp.asarray(v, jnp.float64)
    lam_noise = jnp.zeros(keys.shape[0]) if lam_noise is None else jnp.asarray(lam_noise, jnp.float64)
    c_seed, c_noise = p.w * f64(lam_seed), p.w * lam_noise

    def body(carry, j):
        st, dseed, dnoise, keys, dd_prev_seed, dd_prev_noise = carry
        st1, f = jax.linearize(lambda s, d: step(s, j, d, dt), st, f64(du))
        sig1, fs = jax.linearize(stress, st1)
        b_st = f(zero, f64(1.0))
        b = fs(b_st)
        shift = dataclasses.replace(zero, gamma=f64(1.0))
        s_shift = fs(shift)                                    # G x the mass: d sigma per unit shift

        def balance(a_st, c, dd_prev):
            # released dY = sigma_before + G dd - sigma_after; the coupling adds c dY to the
            # stress (a strain shift c dY / G); force balance sigma + eta dd/dt = 0 each step
            # (so sigma_before = -eta dd_prev / dt), solved for dd (linear)
            s0, fa, kap = -p.eta * dd_prev / dt, fs(a_st), c * s_shift / p.G
            dd = -((1.0 - kap) * fa + kap * s0) / ((1.0 - kap) * b + kap * p.G + p.eta / dt)
            dY = s0 + p.G * dd - (fa + dd * b)
            out = jax.tree_util.tree_map(lambda u, v, z: u + dd * v + (c * dY / p.G) * z, a_st, b_st, shift)
            return out, dd

        dseed, dd_seed = balance(f(dseed, f64(0.0)), c_seed, dd_prev_seed)
        q0 = 1.0 - st1.S0 / jnp.where(st.S0 > 0, st.S0, 1.0)    # yield probabilities of the step
        qr = (1.0 - st1.Sr / jnp.where(st.Sr > 0, st.Sr, 1.0)).at[j].set(0.0)
        g = st1.Sr[j] / jnp.maximum(jnp.sum(st1.Sr[j]), 1e-300)   # where the reborn land
        sg, n_born = jnp.sqrt(g), jnp.sum(st1.Sr[j])

        def one(dn, key, c, dd_prev):
            key, k0, kr, kb = jax.random.split(key, 4)
            x0 = jnp.sqrt(jnp.maximum(st.S0 * q0 * (1 - q0), 0.0) / m) * jax.random.normal(k0, q0.shape)
            xr = jnp.sqrt(jnp.maximum(st.Sr * qr * (1 - qr), 0.0) / m) * jax.random.normal(kr, qr.shape)
            zb = jax.random.normal(kb, g.shape)
            births = (jnp.sum(x0) + jnp.sum(xr)) * g + jnp.sqrt(n_born / m) * (sg * zb - g * jnp.sum(sg * zb))
            a_st = f(dn, f64(0.0))
            a_st = dataclasses.replace(a_st, S0=a_st.S0 - x0, Sr=(a_st.Sr - xr).at[j].add(births))
            dn, dd = balance(a_st, c, dd_prev)
            return dn, dd, key

        dnoise, dd_noise, keys = jax.vmap(one)(dnoise, keys, c_noise, dd_prev_noise)
        return (st1, dseed, dnoise, keys, dd_seed, dd_noise), (sig1, dd_seed, dd_noise)

    dseed0 = dataclasses.replace(zero, scale=f64(1.0))
    split = jax.vmap(jax.random.split)(keys)
    z0 = jax.vmap(lambda k: jax.random.normal(k, st0.S0.shape))(split[:, 0])
    sm = jnp.sqrt(st0.S0)
    dS0 = (sm * z0 - st0.S0 * jnp.sum(sm * z0, axis=1, keepdims=True)) / jnp.sqrt(m)   # multinomial, / M
    dnoise0 = jax.vmap(lambda d: dataclasses.replace(zero, S0=d))(dS0)
    carry0 = (st0, dseed0, dnoise0, split[:, 1], f64(0.0), jnp.zeros(keys.shape[0]))
    _, (sig, dd_seed, dd_noise) = jax.lax.scan(body, carry0, jnp.arange(L - 1))
    return jnp.concatenate([jnp.zeros(1), sig]), dd_seed, dd_noise.T


@dataclasses.dataclass
class SGRAgeingStability(_MeasuredHeterogeneity):
    """The thermal SGR's linear analysis after ageing (numpy arrays over ``strain``, the
    ends of the cohort form's steps; rates in 1/tau0)."""

    params: object
    streamlines: int
    elements: int
    noise_samples: int
    strain: np.ndarray
    Sigma: np.ndarray            # the base state's stress + eta gdot [G]
    minus_dSigma_dt: np.ndarray  # -d_t Sigma [G/tau0]
    response: np.ndarray         # d_gdot per unit seed scale (the tangent with force balance)
    omega: np.ndarray            # d log|response| / dt
    dgamma_seed: np.ndarray      # rms over streamlines of the seed's d_gamma
    dgamma_noise: np.ndarray     # rms of the sampling noise's d_gamma (linear noise approximation)
    banding_linear: np.ndarray   # predicted B = std_n(gdot_n)/gdot, seed and noise, frozen at B_CAP
    banding_seed: np.ndarray     # the seed's part alone
    strain_peak: float
    wall_s: float
    measured_dgamma: np.ndarray = None
    measured_strain: np.ndarray = None
    measured_banding: np.ndarray = None

    def dgamma_linear(self):
        return np.sqrt(self.dgamma_seed**2 + self.dgamma_noise**2)

    def drop(self):
        """(i_peak, i_grow): the stress peak and, after it, the largest |response| (the
        end of the linear growth over the drop; later the mode decays as the stress
        levels off)."""
        ip = int(peak_index(self.Sigma)[0])
        return ip, ip + int(np.argmax(np.abs(self.response[ip:])))

    def omega_factor(self):
        """c in omega = c (-d_t Sigma), least squares from the peak to the largest growth."""
        ip, im = self.drop()
        a, b = self.minus_dSigma_dt[ip:im + 1], self.omega[ip:im + 1]
        return float(np.sum(a * b) / np.sum(a * a)) if im > ip else None

    def summary(self):
        p = self.params
        pos = self.omega > 0
        scale = float(np.max(np.abs(self.minus_dSigma_dt)))
        ip, im = self.drop()
        dS = float(self.Sigma[ip] - self.Sigma[im])
        growth = float(np.log(abs(self.response[im]) / abs(self.response[ip]))) if im > ip else None
        c = self.omega_factor()
        out = dict(model="sgr", protocol="age", gdot=float(p.gdot), tw=float(p.tw), x=float(p.x), eta=float(p.eta),
                   w=float(p.w), delta=float(p.delta), streamlines=self.streamlines, elements=self.elements,
                   noise_samples=self.noise_samples, strain_at_peak=self.strain_peak,
                   peak_stress=float(self.Sigma[ip]),
                   omega_max=float(self.omega.max()),
                   strain_omega_positive=float(self.strain[np.argmax(pos)]) if pos.any() else None,
                   rel_err_omega_vs_minus_dSigma_dt=(float((np.abs(self.omega - self.minus_dSigma_dt) / scale)[pos].max())
                                                     if pos.any() else None),
                   omega_over_minus_dSigma_dt=c,
                   rel_err_omega_vs_c_minus_dSigma_dt=(
                       float(np.max(np.abs(self.omega - c * self.minus_dSigma_dt)[ip:im + 1]) / (c * scale))
                       if c else None),
                   strain_at_max_growth=float(self.strain[im]), stress_drop=dS, log_growth_over_drop=growth,
                   log_growth_per_unit_drop=growth / dS if growth is not None and dS > 0 else None,
                   predicted_B_max=float(self.banding_linear.max()),
                   predicted_B_capped=bool(self.banding_linear.max() >= B_CAP * (1 - 1e-9)),
                   predicted_B_at_peak=float(self.banding_linear[ip]),
                   # the noise part is an rms over noise_samples Gaussian realisations
                   predicted_noise_rel_se=float(1.0 / np.sqrt(2.0 * self.noise_samples)),
                   measured_B_max=None, wall_s=self.wall_s)
        out["ok"], out["failure"] = self.health(Sigma=self.Sigma, response=self.response,
                                                dgamma_seed=self.dgamma_seed, dgamma_noise=self.dgamma_noise,
                                                banding_linear=self.banding_linear)
        if self.measured_dgamma is not None:
            out["measured_B_max"] = float(np.mean(np.max(self.measured_banding, axis=-1)))
            out["measured_B_at_peak"] = float(np.mean(np.interp(self.strain[ip], self.measured_strain,
                                                                np.mean(self.measured_banding, axis=0))))
            qs = self.dgamma_linear()
            start = float(self.strain[np.argmax(qs >= 1e-4)]) if np.any(qs >= 1e-4) else 0.2
            out["compared_from"] = start
            h = self.holds_until(qs, start=start)
            out["holds_until_linear"] = h
            out["distance_to_peak_linear"] = None if h is None or self.strain_peak is None else float(self.strain_peak - h)
        return out


def sgr_ageing_stability(gdot, tw, *, x=None, eta=0.05, w=0.05, delta=1e-3, streamlines=20, elements=4000,
                         seeds=4, seed=0, strain_max=None, dstrain=0.02, banded=False, dt=None, save_every=0.01,
                         noise_samples=16, n_cells=256):
    """Linear stability of the thermal SGR (protocol ``age``: aged for tw at x, sheared at
    x, default 0.3) along its homogeneous base state: the tangent of the cohort form
    (steps of strain ``dstrain``, ``n_cells`` cells in E) with force balance, from the seed
    delta sin(2 pi y) and from the sampling noise of M = ``elements`` elements a streamline
    (``noise_samples`` realisations of the linear noise approximation), the coupling w acting
    on each one's mode (:func:`coupling_eigenvalues`).  The noise part is an rms over those
    realisations, so it carries a relative sampling error of about 1/sqrt(2 noise_samples)
    (18% at the default 16; the summary's predicted_noise_rel_se): use a few hundred to
    compare with banded runs.  strain_max:
    default the renewal curve's first peak + 1.5 (past the drop).  An
    :class:`SGRAgeingStability`."""
    from . import sgr as _sgr
    from .observables import first_peak

    t0 = time.perf_counter()
    with x64():
        p = _sgr.sgr_params(gdot, tw, protocol="age", x=x, eta=eta, w=w, delta=delta)
        if not float(p.x) > 0:
            raise ValueError("x must be > 0 for the thermal analysis of protocol age (got 0)")
        n = V.integer("streamlines", streamlines, lo=3, hi=10_000)
        m = V.integer("elements", elements, lo=10, hi=10_000_000)
        seeds = V.integer("seeds", seeds, lo=1, hi=10_000)
        seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
        K = V.integer("noise_samples", noise_samples, lo=2, hi=4096)
        n_cells = V.integer("n_cells", n_cells, lo=16, hi=8192)
        du = V.number("dstrain", dstrain, lo=1e-4, hi=0.1)
        if strain_max is None:
            strain_max = _default_window(p, 1.5)
        strain_max = V.number("strain_max", strain_max, lo=0, lo_open=True)
        L = int(math.ceil(strain_max / du)) + 1
        Lb = _bucket(L, base=65)   # causal steps in time: the first L see nothing of the rest
        keys = jax.random.split(jax.random.PRNGKey(seed + 7919), K)
        lam_seed, lam_noise = (jnp.asarray(a, jnp.float64) for a in coupling_eigenvalues(n, K))
        args = (p, keys, jnp.float64(m), lam_seed, lam_noise)
        exe, _ = compiled("sgr-age-stability", (Lb, du, n_cells, K),
                          lambda q, ks, mm, ls, ln: _sgr_thermal_linear(q, Lb, du, n_cells, mm, ks, ls, ln), *args)
        sig, dd_seed, dd_noise = (np.asarray(a) for a in exe(*args))
        sig, dd_seed, dd_noise = sig[:L], dd_seed[:L - 1], dd_noise[:, :L - 1]
        dtime = du / float(p.gdot)
        strain = du * np.arange(1, L)
        S = sig[1:] + float(p.eta * p.gdot)
        R = dd_seed / dtime
        with np.errstate(divide="ignore"):
            omega = np.gradient(np.log(np.abs(R)), strain) * float(p.gdot)
        mdsdt = -np.gradient(S, strain) * float(p.gdot)
        offs = _seed_offsets(n, float(p.delta))
        rms_off = float(np.sqrt(np.mean(offs**2)))
        frac = (n - 1) / n
        var_rate = np.mean((dd_noise / dtime) ** 2, axis=0) * frac
        b_seed = rms_off * np.abs(R) / float(p.gdot)
        banding = np.sqrt(b_seed**2 + var_rate / float(p.gdot) ** 2)
        capped = np.maximum.accumulate(~(banding < B_CAP))
        banding = np.where(capped, B_CAP, banding)
        dg_seed = rms_off * np.abs(np.cumsum(dd_seed))
        dg_noise = np.sqrt(np.mean(np.cumsum(dd_noise, axis=1) ** 2, axis=0) * frac)
        pk = first_peak(strain, S)
        out = SGRAgeingStability(p, n, m, K, strain, S, mdsdt, R, omega, dg_seed, dg_noise, banding,
                                 np.minimum(b_seed, B_CAP), float(pk[1]) if pk[2] else None, 0.0)
        if banded:
            _sgr_banded(out, p, strain[-1], n, m, seeds, seed, dt, save_every)
        out.wall_s = time.perf_counter() - t0
    return out
