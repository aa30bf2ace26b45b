"""The athermal EPM's slow-shear linear analysis: the homogeneous curve in the quasi-static
limit, its autodiff slopes, the SI's dgamma = dgamma(0)/d_gamma Sigma and each realisation's
linear response, against banded runs."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import _validate as V
from .._runtime import x64
from ..observables import peak_index
from ._common import B_CAP, _MeasuredHeterogeneity, _epm_linear, _freeze_at_cap, _streamline_strain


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
    from .. import epm as _epm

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
    from .. import epm as _epm
    from .._epm_master import master_equation_curve
    from ..observables import first_peak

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


@functools.partial(jax.jit, static_argnums=(4, 5))
def _epm_runs_linear(p, keys, strain, slope, n, m):
    """:func:`_epm_linear` driven by each key's frozen streamline noise (vmapped)."""
    return jax.vmap(lambda k: _epm_linear(p, _streamline_noise(p, k, n, m, strain), strain, slope))(keys)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _epm_paper_runs(p, keys, save, n, m, dt):
    """Banded EPM runs (the paper's scheme) recording each streamline's strain."""
    from .. import epm as _epm

    return jax.vmap(lambda k: _epm.solve_epm(p, k, save, method="paper", streamlines=n, elements=m, dt=dt,
                                             observe=_streamline_strain))(keys)
