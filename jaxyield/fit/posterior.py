"""Posterior of a curve fit: NUTS (BlackJAX, window adaptation) over the free parameters of
a model's homogeneous curve, several chains vmapped in one compiled program.

Model: the data are the curve plus independent Gaussian noise of std sigma at every point
(every replicate); sigma is given (``noise``) or unknown, with the Jeffreys prior 1/sigma:
then it is integrated out of the density (the likelihood becomes SSR^(-n/2), SSR the sum of
squared residuals) and drawn afterwards from its conditional, sigma^2 ~ InvGamma(n/2,
SSR/2).  Priors: each free parameter log-uniform within its bounds (the registry's, or
``bounds``).  Sampling runs in unbounded coordinates z,
ln theta = lo + (hi - lo) sigmoid(z), with the map's Jacobian in the density.  The result
is ArviZ's layout (an ``xarray.DataTree`` with groups posterior, sample_stats and
observed_data) and saves to netCDF."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import _validate as V
from .._runtime import x64
from ._optim import forward_grad
from .curve import fit_curve

CREDIBLE = 0.9              # the reported interval: 5% and 95% quantiles


def _need_blackjax():
    try:
        import blackjax
    except ImportError:
        raise ValueError("fit_posterior needs BlackJAX: pip install 'jaxyield[posterior]'") from None
    return blackjax


@dataclasses.dataclass
class CurvePosterior:
    """Posterior draws of a curve fit: ``draws`` name -> (chains, draws) values (the free
    parameters in their units, and "sigma" [stress units] when it was sampled); ``table``
    name -> mean, sd, q05, q95, rhat, ess; ``laplace``: the point fit
    (:class:`jaxyield.fit.CurveFit`) the chains started from."""

    model: str
    protocol: str
    method: str
    free: tuple
    values: dict             # the fixed parameters, and the point fit's free ones
    draws: dict
    table: dict
    divergences: int
    acceptance: float        # mean acceptance rate over chains and draws
    step_size: np.ndarray    # per chain
    priors: dict             # name -> ("log-uniform", lo, hi)
    noise: float             # the given sigma, or None (sampled)
    laplace: object
    strain: np.ndarray
    stress: np.ndarray
    wall_s: float
    key: int

    @property
    def n_chains(self):
        return int(next(iter(self.draws.values())).shape[0])

    @property
    def n_draws(self):
        return int(next(iter(self.draws.values())).shape[1])

    def summary(self):
        """JSON-ready: the table, diagnostics, priors and the Laplace intervals beside it."""
        lap = {k: dict(value=self.laplace.values[k], std=self.laplace.std[k]) for k in self.free}
        return dict(model=self.model, protocol=self.protocol, method=self.method, free=list(self.free),
                    posterior=self.table, divergences=self.divergences, acceptance=self.acceptance,
                    chains=self.n_chains, draws=self.n_draws, priors=self.priors, noise=self.noise,
                    noise_model="independent Gaussian, sigma " + ("given" if self.noise is not None else "sampled"),
                    credible=CREDIBLE, laplace=lap, laplace_warnings=list(self.laplace.warnings),
                    ok=self.ok, warnings=self.warnings, wall_s=self.wall_s, key=self.key)

    @property
    def warnings(self):
        out = []
        for k, row in self.table.items():
            if not row["rhat"] < 1.01:
                out.append(f"{k}: R-hat {row['rhat']:.3f} >= 1.01 (the chains disagree)")
            if not row["ess"] >= 100:
                out.append(f"{k}: effective sample size {row['ess']:.0f} < 100")
        if self.divergences:
            out.append(f"{self.divergences} divergent transitions")
        return out

    @property
    def ok(self):
        return not self.warnings

    def to_datatree(self):
        """ArviZ's layout: posterior (chain, draw) per parameter, sample_stats, observed_data."""
        import xarray as xr

        coords = dict(chain=np.arange(self.n_chains), draw=np.arange(self.n_draws))
        post = xr.Dataset({k: (("chain", "draw"), v) for k, v in self.draws.items()}, coords=coords)
        post.attrs.update(model=self.model, protocol=self.protocol or "", method=self.method or "",
                          priors=repr(self.priors), fixed=repr({k: v for k, v in self.values.items()
                                                                if k not in self.free}))
        stats = xr.Dataset(dict(step_size=(("chain",), self.step_size)), coords=dict(chain=coords["chain"]))
        stats.attrs.update(divergences=self.divergences, acceptance=self.acceptance)
        obs = xr.Dataset(dict(stress=(("replicate", "strain"), self.stress)),
                         coords=dict(strain=self.strain, replicate=np.arange(self.stress.shape[0])))
        return xr.DataTree.from_dict({"/posterior": post, "/sample_stats": stats, "/observed_data": obs})

    def to_netcdf(self, path):
        """Write :meth:`to_datatree` to a netCDF-4 file (h5netcdf)."""
        self.to_datatree().to_netcdf(path, engine="h5netcdf")
        return path

    def predictive(self, n=200, key=0):
        """(n, T) model curves at n posterior draws (without the noise): the posterior
        predictive mean curves, for plotting over the data."""
        from ..models import get_model

        rng = np.random.default_rng(key)
        c, d = self.n_chains, self.n_draws
        idx = rng.choice(c * d, size=min(n, c * d), replace=False)
        m = get_model(self.model if self.protocol is None else f"{self.model}-{self.protocol}")
        curve, _ = m.curve_fit.curve(self.strain, self.method)
        with x64():
            fixed = {k: jnp.float64(v) for k, v in self.values.items() if k not in self.free}
            th = jnp.asarray(np.stack([self.draws[k].reshape(-1)[idx] for k in self.free], axis=-1))
            f = jax.jit(jax.vmap(lambda t: curve(dict(fixed, **{k: t[i] for i, k in enumerate(self.free)}),
                                                 jnp.asarray(self.strain))[0]))
            return np.asarray(f(th))


_SAMPLERS = {}  # compiled samplers by (model, method, free, sigma sampled, data shape, chains, draws, warmup)


def _sampler(blackjax, curve, free, sample_sigma, n, chains, draws, warmup):
    """The jitted, chain-vmapped NUTS run: (keys, z starts, strain, stress, fixed, sigma
    (when given), log lower and upper bounds) -> (z draws (chains, draws, k), the sum of
    squared residuals at each draw, divergent, acceptance rate, step size per chain).
    With sigma sampled, it is integrated out of the density analytically (Jeffreys prior
    1/sigma: the likelihood becomes SSR^(-n/2)) and drawn afterwards from its conditional."""

    def ssr_z(z, s, y, f, L, H):
        logs = L + (H - L) * jax.nn.sigmoid(z)
        vals = dict(f, **{k: jnp.exp(logs[i]) for i, k in enumerate(free)})
        pred, ok = curve(vals, s)
        return jnp.sum((pred[None, :] - y) ** 2), ok

    def logdensity_z(z, s, y, f, sig_given, L, H):
        ssr, ok = ssr_z(z, s, y, f, L, H)
        ll = -0.5 * n * jnp.log(ssr) if sample_sigma else -0.5 * ssr / sig_given**2
        # log-uniform priors are flat in the logs; the map z -> logs adds its Jacobian
        jac = jnp.sum(jnp.log(H - L) + jax.nn.log_sigmoid(z) + jax.nn.log_sigmoid(-z))
        return jnp.where(ok, ll + jac, -jnp.inf)

    q = forward_grad(jax.jit(logdensity_z))

    def one_chain(k, z_init, s, y, f, sig, L, H):
        logdensity = lambda z: q(z, s, y, f, sig, L, H)
        k_warm, k_draw = jax.random.split(k)
        adapt = blackjax.window_adaptation(blackjax.nuts, logdensity, target_acceptance_rate=0.8)
        (state, params), _ = adapt.run(k_warm, z_init, num_steps=warmup)
        kernel = blackjax.nuts(logdensity, **params).step

        def body(st, kk):
            st, info = kernel(kk, st)
            return st, (st.position, ssr_z(st.position, s, y, f, L, H)[0], info.is_divergent, info.acceptance_rate)

        _, (zs, ssr, div, acc) = jax.lax.scan(body, state, jax.random.split(k_draw, draws))
        return zs, ssr, div, acc, params["step_size"]

    return jax.jit(jax.vmap(one_chain, in_axes=(0, 0) + (None,) * 6))


def fit_posterior(strain=None, stress=None, *, data=None, seeds="mean", model="fluidity", free=("tw",),
                  protocol=None, method=None, noise=None, bounds=None, chains=4, draws=1000, warmup=1000,
                  key=0, init=None, check_header=True, **fixed):
    """Sample the posterior of the free parameters of a model's homogeneous curve given a
    start-up curve (the data as :func:`jaxyield.fit_curve` takes them) by NUTS: ``chains``
    chains (vmapped), each ``warmup`` steps of window adaptation (step size and a diagonal
    mass matrix) then ``draws`` draws, from the point fit's values.  ``noise``: the data's
    noise std [stress units] (default: sampled, Jeffreys prior); ``bounds``: name -> (lo,
    hi) of a free parameter's log-uniform prior (default: the fit's bounds).  Returns a
    :class:`CurvePosterior`."""
    blackjax = _need_blackjax()
    chains = V.integer("chains", chains, lo=1, hi=1024)
    draws = V.integer("draws", draws, lo=10, hi=10**7)
    warmup = V.integer("warmup", warmup, lo=10, hi=10**7)
    key = V.integer("key", key, lo=0)
    lap = fit_curve(strain, stress, data=data, seeds=seeds, model=model, free=free, protocol=protocol,
                    method=method, noise=noise, check_header=check_header, init=init, **fixed)
    from .overshoot import _fitted

    m = _fitted(model, protocol, "curve_fit", "fit posterior")
    spec = m.curve_fit
    free = tuple(free)
    prior = {}
    for k in free:
        lo, hi = spec.bounds[k]
        if bounds and k in bounds:
            lo, hi = (V.number(f"bounds {k}", b, lo=0, lo_open=True) for b in bounds[k])
            if not lo < hi:
                raise ValueError(f"bounds {k} must be (lo, hi) with lo < hi (got {bounds[k]!r})")
        prior[k] = ("log-uniform", float(lo), float(hi))
    if bounds:
        bad = sorted(set(bounds) - set(free))
        if bad:
            raise ValueError(f"bounds names {', '.join(bad)}, which is not free")
    strain, stress = lap.strain, lap.stress
    sample_sigma = lap.noise_source != "given"
    if sample_sigma:
        prior["sigma"] = ("Jeffreys 1/sigma, integrated out",)
    names = free
    lo = np.log([prior[k][1] for k in names])
    hi = np.log([prior[k][2] for k in names])
    start = np.array([lap.values[k] for k in free])
    x0 = np.clip(np.log(start), lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
    z0 = np.log((x0 - lo) / (hi - x0))
    t0 = time.perf_counter()
    with x64():
        static = (m.name, lap.method, free, sample_sigma, stress.shape, chains, draws, warmup)
        run = _SAMPLERS.get(static)
        if run is None:
            run = _SAMPLERS[static] = _sampler(blackjax, spec.curve(strain, lap.method)[0], free, sample_sigma,
                                               stress.size, chains, draws, warmup)
        fx = {k: jnp.float64(v) for k, v in lap.values.items() if k not in free}
        sig = jnp.float64(lap.noise if not sample_sigma else 1.0)
        # chains start around the point fit, spread by a tenth of a unit in z
        jitter = 0.1 * jax.random.normal(jax.random.key(key + 1), (chains, len(names)))
        zs, ssr, div, acc, step = run(jax.random.split(jax.random.key(key), chains), jnp.asarray(z0)[None, :] + jitter,
                                 jnp.asarray(strain), jnp.asarray(stress), fx, sig, jnp.asarray(lo), jnp.asarray(hi))
        zs, ssr, div, acc, step = (np.asarray(v) for v in (zs, ssr, div, acc, step))
        logs = lo + (hi - lo) / (1.0 + np.exp(-zs))  # (chains, draws, k)
        rhat = np.asarray(blackjax.diagnostics.potential_scale_reduction(jnp.asarray(logs)))
        ess = np.asarray(blackjax.diagnostics.effective_sample_size(jnp.asarray(logs)))
    wall = time.perf_counter() - t0
    out, table = {k: np.exp(logs[..., i]) for i, k in enumerate(names)}, {}
    if sample_sigma:
        # sigma^2 | theta, data ~ InvGamma(n/2, SSR/2) under the 1/sigma prior
        ssr = np.asarray(ssr)
        g = np.random.default_rng(key).gamma(stress.size / 2.0, size=ssr.shape)
        out["sigma"] = np.sqrt(ssr / (2.0 * g))
        logs = np.concatenate([logs, np.log(out["sigma"])[..., None]], axis=-1)
        rhat = np.append(rhat, np.asarray(blackjax.diagnostics.potential_scale_reduction(jnp.asarray(logs[..., -1]))))
        ess = np.append(ess, np.asarray(blackjax.diagnostics.effective_sample_size(jnp.asarray(logs[..., -1]))))
    for i, k in enumerate(out):
        v = out[k]
        flat = v.reshape(-1)
        a, b = np.quantile(flat, [(1 - CREDIBLE) / 2, (1 + CREDIBLE) / 2])
        table[k] = dict(mean=float(flat.mean()), sd=float(flat.std(ddof=1)), q05=float(a), q95=float(b),
                        log_mean=float(logs[..., i].mean()), log_sd=float(logs[..., i].std(ddof=1)),
                        rhat=float(rhat[i]), ess=float(ess[i]))
    return CurvePosterior(lap.model, lap.protocol, lap.method, free, dict(lap.values), out, table,
                          int(np.sum(div)), float(np.mean(acc)), np.asarray(step), prior,
                          None if sample_sigma else float(lap.noise), lap, strain, stress, wall, key)
