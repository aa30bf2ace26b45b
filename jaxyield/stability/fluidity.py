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
import math
import time

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .. import _validate as V
from .. import fluidity as fl
from .._runtime import compiled, save_grid, x64
from ..observables import peak_index
from ._common import B_CAP


DEFAULT_CELLS = fl.STREAMLINES["fast"]  # the banded solver's grid: A is what it integrates
# Kvaerno5 with a Chord iteration of its own tolerances: the default (VeryChord with the
# controller's) stalls at old ages (every step rejected at tw ~ 1e16, gdot ~ 1e-5)
_SOLVER = dfx.Kvaerno5(root_finder=optx.Chord(rtol=1e-9, atol=1e-9))
# The linear prediction of B is followed up to B_CAP and then frozen (a banded run's B
# saturates long before: the linear theory holds for B << 1); beyond it the solve of a
# mode grown by e^40 only costs steps (10^5 at gdot = 0.1, tw = 1e12).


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
