"""SGR ageing (protocol age, x > 0): the tangent of the cohort form along steady shear,
with force balance, from the seed and from the sampling noise."""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import _validate as V
from .._runtime import compiled, x64
from ..observables import peak_index
from ._common import B_CAP, _MeasuredHeterogeneity, _bucket, _seed_offsets
from .sgr import _default_window, _sgr_banded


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
    from .. import sgr as _sgr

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
    from .. import sgr as _sgr
    from ..observables import first_peak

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
