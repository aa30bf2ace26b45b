"""The athermal SGR's (protocols cool and quench) quasi-static analysis on the renewal
curve: the seed's and the sampling noise's responses and each run's linear response, against
banded runs."""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import _validate as V
from .._runtime import x64
from ..observables import peak_index
from ._common import B_CAP, _MeasuredHeterogeneity, _bucket, _epm_linear, _epm_linear_jit, _freeze_at_cap, _pad_edge, _seed_offsets, _streamline_strain


def _sgr_streamline_forcing(p, key, n, m, strain, renewals):
    """sigma_n/G - gamma (n, T) of the M elements of each streamline of the run started from
    ``key`` (the paper scheme's initial depths, seed included), in homogeneous shear at
    gdot without coupling: independent elements at x = 0, each yielding when its strain
    since birth passes its threshold sqrt(2E/k) by gdot tau0 Exp(1) (rate 1/tau0 above
    threshold) and releasing that strain; the first E is the run's own, the next
    ``renewals`` - 1 from rho.  Also the fraction of elements whose last sampled yield
    falls within the grid (0: enough renewals sampled)."""
    from .. import sgr as _sgr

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



@functools.partial(jax.jit, static_argnums=(3,))
def _sgr_moments(p, du, scale, L):
    """The renewal curve's first two moments on L strains of du (see sgr.renewal_moments)."""
    from .. import sgr as _sgr

    return _sgr.renewal_moments(p, L, du, scale=scale)


@functools.partial(jax.jit, static_argnums=(1,))
def _peak_search_moment(p, L):
    """<l> of the renewal curve on L strains of 0.01 (the default window's peak search)."""
    from .. import sgr as _sgr

    return _sgr.renewal_moments(p, L, 0.01, second=False)[0]


def _default_window(p, past):
    """The renewal curve's first peak (searched within sgr.default_strain_max on a 0.01
    grid) plus ``past``; sgr.default_strain_max itself where no peak is found."""
    from .. import sgr as _sgr
    from ..observables import first_peak

    win = _sgr.default_strain_max(p)
    L0 = int(round(win / 0.01)) + 1
    m1 = np.asarray(_peak_search_moment(p, _bucket(L0)))[:L0]
    pk = first_peak(0.01 * np.arange(L0), m1)
    return (float(pk[1]) if pk[2] else win) + past


@functools.partial(jax.jit, static_argnums=(5, 6, 7))
def _sgr_paper_runs(p, law, keys, save, dt, n, m, chunk):
    """Banded SGR runs (the paper's scheme) recording each streamline's strain."""
    from .. import _ensemble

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
        from .. import sgr as _sgr

        ann = _sgr.ANNEALING[p.protocol]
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


def sgr_stability(gdot, annealing, *, protocol=None, **options):
    """The SGR's linear analysis at (gdot, annealing) for ``protocol`` (default quench):
    ``cool`` (annealing alpha, from x0) and ``quench`` (annealing x0): the athermal
    quasi-static analysis, an :class:`SGRStability` (see :func:`sgr_athermal_stability`);
    ``age`` (annealing tw, at temperature x, default 0.3): the tangent of the cohort form
    along steady shear, an :class:`SGRAgeingStability` (see :func:`sgr_ageing_stability`).
    Each protocol's analysis is its registry entry's ``stability``."""
    import inspect

    from ..models import get_model

    v = get_model("sgr").variant(protocol)
    fn = v.stability.fn
    takes = inspect.signature(fn).parameters
    bad = sorted(k for k, val in options.items() if k not in takes and val is not None)
    if bad:
        raise ValueError(f"{', '.join(bad)} does not apply to protocol {v.variant_value} (its parameters: "
                         f"{', '.join(k for k in takes if k not in ('gdot', 'protocol'))})")
    return fn(gdot, annealing, **{k: val for k, val in options.items() if k in takes})


def sgr_athermal_stability(gdot, annealing, *, protocol="quench", x0=None, eta=0.05, w=0.05, delta=1e-3,
                           streamlines=20, elements=4000, seeds=4, seed=0, strain_max=None, dstrain=None,
                           banded=False, dt=None, save_every=0.01):
    """The athermal SGR's quasi-static analysis at (gdot, annealing): protocol ``cool``
    (annealing alpha, from x0, default 5) or ``quench`` (annealing x0), an
    :class:`SGRStability` (strain_max: default the renewal curve's first peak + 0.3;
    dstrain default 0.0025).  banded=True also runs the banded ensemble (the paper's
    scheme, time step dt, default 0.05; seeds from ``seed``) recording each streamline's
    strain at every save."""
    from .. import sgr as _sgr
    from ..observables import first_peak

    t0 = time.perf_counter()
    dstrain = 0.0025 if dstrain is None else dstrain
    with x64():
        kw = {} if x0 is None else dict(x0=x0)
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
    from .. import _ensemble
    from .. import sgr as _sgr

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
