"""Curve fits: model parameters fitted to a measured stress-strain curve by least squares
(optax L-BFGS on log parameters), with uncertainties from the Hessian of the loss
(autodiff), for any registered model with a ``curve_fit`` (:class:`jaxyield.CurveFitSpec`)."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _validate as V
from .._runtime import compiled_together, x64
from ..io import check_curve
from ._optim import forward_grad, lbfgs
from .overshoot import _fitted

# the curve fit's post-processing (the fitted curve and the Hessian) runs once: compiled
# without LLVM's optimisation (about 1 s less to compile; results equal to ~1e-14)
POST_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


@dataclasses.dataclass
class CurveFit:
    """A fit of model parameters to a measured stress-strain curve."""

    model: str
    free: tuple
    values: dict             # fitted (free) and fixed parameter values
    std: dict                # 1-sigma uncertainty of each free parameter (same units)
    rel_std: dict            # std / value (the std of log value)
    correlation: np.ndarray  # of the free parameters' logs
    rms_residual: float      # [G]
    r2: float
    iterations: int
    converged: bool
    loss: float
    strain: np.ndarray
    stress: np.ndarray       # the data, (replicates, strain points)
    fitted: np.ndarray       # the model at the data's strains
    wall_s: float
    protocol: str = None     # sgr: the preparation protocol
    method: str = None       # fluidity: "exact" (closed form) or "ode" (diffrax solve)
    warnings: list = dataclasses.field(default_factory=list)  # a sentence per doubt about the fit
    noise: float = None      # the noise level the residuals are compared with [G]
    noise_source: str = None  # "given", "replicates" or "second differences"
    data: dict = None        # where the data came from (CurveData.describe())

    @property
    def ok(self):
        """Converged and nothing to warn about."""
        return self.converged and not self.warnings

    def summary(self):
        extra = {} if self.protocol is None else dict(protocol=self.protocol)
        if self.method is not None:
            extra["method"] = self.method
        return dict(model=self.model, **extra, free=list(self.free), values=self.values, std=self.std, rel_std=self.rel_std,
                    correlation=None if self.correlation is None else self.correlation.tolist(),
                    rms_residual=self.rms_residual, noise=self.noise, noise_source=self.noise_source, r2=self.r2,
                    n_points=int(self.strain.size), n_replicates=int(self.stress.shape[0]),
                    iterations=self.iterations, converged=self.converged, converged_means=CONVERGED_MEANS,
                    warnings=list(self.warnings), ok=self.ok, loss=self.loss, data=self.data, wall_s=self.wall_s)


CONVERGED_MEANS = ("the optimiser's criterion: the gradient of the scaled loss in the unbounded coordinates "
                   "is below 10 gtol and the model's curve solved; it says nothing about the quality of the fit "
                   "(see warnings)")
# a parameter within this fraction of its log range from a bound is reported as on it
BOUND_FRACTION = 1e-3
# a Hessian whose smallest eigenvalue is below this fraction of its largest gives no std
HESSIAN_RCOND = 1e-10
# the rms residual this many times the noise level says the model misses the data's shape
MISFIT_RATIO = 3.0


def fit_curve(strain=None, stress=None, *, data=None, seeds="mean", model="fluidity", free=("tw",), init=None,
              max_iter=200, gtol=1e-9, protocol=None, method=None, noise=None, check_header=True, **fixed):
    """Fit the free parameters of the model's homogeneous curve to a start-up curve by
    least squares (optax L-BFGS on log parameters within the bounds of its registry
    entry's :class:`jaxyield.CurveFitSpec`); returns a :class:`CurveFit`.

    The data: ``strain`` (T,) and ``stress`` (T,) or (R, T) (R replicates at the same
    strains), or ``data``: a file (read by :func:`jaxyield.read_curve` with ``seeds`` and
    ``check_header``: a file written by another model or protocol is refused) or a
    :class:`jaxyield.CurveData`.  Models: fluidity (the homogeneous curve; tw, eta, G, tau0,
    gdot), epm (the master equation; ltilde, eta, tau0, gdot) and sgr (the renewal curve of
    ``protocol``: age (tw, x, ...), cool (alpha, x0, ...) or quench (x0, ...), each with eta,
    tau0, gdot).  method (fluidity only): "exact" (default; the closed form) or "ode" (the
    diffrax solve of the model's vector field, Tsit5 at rtol 1e-12).  fixed: the other
    parameters (gdot is required, free or fixed, unless a jaxyield file's header gives it;
    the rest default to the model's).  init: starting values of free parameters (default:
    tw, the EPM's ltilde or the SGR protocol's annealing, the best of a scan (the spec's
    scan), the others their defaults).

    Uncertainties come from the Hessian of the loss (autodiff): Cov(log theta) = s^2 H^-1,
    s^2 = sum r^2 / (n - k), H of 0.5 sum r^2, over the parameters off their bounds.
    ``warnings`` names every doubt, and ``std`` is None where it is not defined: a
    parameter on its bound, a Hessian that is not positive definite; also a correlation
    beyond 0.999, and residuals more than 3x the noise level (``noise`` [G] given, else
    the replicates' scatter, else estimated from the data's second differences).
    ``converged`` is the optimiser's criterion and nothing more (``CONVERGED_MEANS``)."""
    from ..io import CurveData, read_curve

    m = _fitted(model, protocol, "curve_fit", "fit curve")
    spec = m.curve_fit
    if spec.methods:
        method = V.choice("method", spec.methods[0] if method is None else method, spec.methods)
    elif method is not None:
        raise ValueError(f"method applies to models with curve methods only (got model {model!r})")
    name, protocol, model = m.family, m.variant_value or None, m.name
    bounds = spec.bounds
    free = tuple(free)
    if not free:
        raise ValueError("free must name at least one parameter")
    bad = sorted(set(free) - set(bounds))
    if bad or len(set(free)) != len(free):
        raise ValueError(f"free: unknown or repeated parameter(s) {', '.join(bad) or free} "
                         f"(allowed: {', '.join(bounds)})")
    bad = sorted(set(fixed) - set(bounds))
    if bad:
        raise ValueError(f"unknown parameter(s) {', '.join(bad)} (allowed: {', '.join(bounds)})")
    clash = sorted(set(fixed) & set(free))
    if clash:
        raise ValueError(f"parameter(s) {', '.join(clash)} given both as free and fixed")
    warnings = []
    if data is not None:
        if strain is not None or stress is not None:
            raise ValueError("give the data once: strain and stress, or data")
        if not isinstance(data, CurveData):
            data = read_curve(data, seeds=seeds, model=name, protocol=protocol, check_header=check_header)
        meta = data.meta or {}
        if "gdot" not in fixed and "gdot" not in free and meta.get("gdot") is not None:
            fixed["gdot"] = float(meta["gdot"])
        if meta.get("homogeneous") is False:
            warnings.append("the data are a banded run (its header: homogeneous false); the fit's model is the "
                            "homogeneous curve")
        strain, stress, described = data.strain, data.stress, data.describe()
    elif strain is None or stress is None:
        raise ValueError("give strain and stress, or data (a file or a CurveData)")
    else:
        described = None
    strain, stress = check_curve(strain, stress)
    if strain.size <= len(free):
        raise ValueError(f"need more data points ({strain.size}) than free parameters ({len(free)})")
    values = dict(spec.defaults, **{k: V.number(k, v, lo=0, lo_open=True) for k, v in fixed.items()})
    if "gdot" not in values and "gdot" not in free:
        raise ValueError("gdot must be given (fixed) or named free")
    if noise is not None:
        noise = V.number("noise", noise, lo=0, lo_open=True)
    init = dict(init or {})
    for k, v in init.items():
        if k not in free:
            raise ValueError(f"init names {k!r}, which is not free")
        lo, hi = bounds[k]
        V.number(k, v, lo=lo, hi=hi)
    max_iter = V.integer("max_iter", max_iter, lo=1, hi=100_000)
    t0 = time.perf_counter()
    with x64():
        # starting values: init, else the defaults; a free tw without init starts from the
        # best of a scan of log tw (TW_SCAN) with the others at their starting values
        start = {k: float(init[k]) if k in init else float(spec.defaults.get(k, spec.start.get(k, 1.0)))
                 for k in free}
        if "gdot" in free and "gdot" not in init:
            raise ValueError("init must give gdot when gdot is free")
        scan_name, scan_values = spec.scan
        scan = free.index(scan_name) if (scan_name in free and scan_name not in init) else -1
        lo = np.log([bounds[k][0] for k in free])
        hi = np.log([bounds[k][1] for k in free])
        x0 = np.log([start[k] for k in free])
        z0 = np.log((x0 - lo) / (hi - x0))  # inverse of the sigmoid map
        fx = {k: jnp.float64(v) for k, v in values.items()}
        S, Y = jnp.asarray(strain), jnp.asarray(stress)
        scale = jnp.float64(np.mean(stress**2))
        curve, ckey = spec.curve(strain, method)
        # the solve and the post-processing (its Hessian) compile side by side
        (exe, _), (post, _) = compiled_together(
            (f"fit-curve-{model}", (free, max_iter, gtol, stress.shape, scan, ckey),
             lambda z, s, y, f, sc: _curve_solve(z, s, y, f, free, lo, hi, max_iter, gtol, sc, scan, curve,
                                                 scan_values), (jnp.asarray(z0), S, Y, fx, scale)),
            (f"fit-curve-{model}-post", (free, stress.shape, ckey),
             lambda lg, s, y, f: _curve_post(lg, s, y, f, free, curve), (jnp.asarray(x0), S, Y, fx),
             POST_COMPILER_OPTIONS))
        z, it, loss, ok, gnorm = exe(jnp.asarray(z0), S, Y, fx, scale)
        logs = lo + (hi - lo) * jax.nn.sigmoid(z)
        vals = dict(values, **{k: float(np.exp(v)) for k, v in zip(free, np.asarray(logs))})
        pred, solved, H = (np.asarray(a) for a in post(jnp.asarray(logs), S, Y, fx))
    r = pred[None, :] - stress
    n, k = stress.size, len(free)
    s2 = float(np.sum(r**2)) / max(n - k, 1)
    frac = (np.asarray(logs) - lo) / (hi - lo)
    sd, corr, more = _uncertainties(H, s2, frac, free, vals, bounds)
    warnings += more
    if not bool(solved):
        warnings.append("the model's curve did not solve at the fitted parameters")
    rms = float(np.sqrt(np.mean(r**2)))
    noise, source = (noise, "given") if noise is not None else _noise_level(strain, stress)
    warnings += _judge(rms, noise, source, stress)
    wall = time.perf_counter() - t0
    ss_tot = float(np.sum((stress - stress.mean()) ** 2))
    std = {kk: (None if np.isnan(sd[i]) else float(vals[kk] * sd[i])) for i, kk in enumerate(free)}
    rel = {kk: (None if np.isnan(sd[i]) else float(sd[i])) for i, kk in enumerate(free)}
    return CurveFit(name, free, vals, std, rel, corr, rms,
                    1.0 - float(np.sum(r**2)) / ss_tot if ss_tot > 0 else float("nan"), int(it),
                    bool(ok) and bool(solved), float(loss), strain, stress, pred, wall, protocol, method,
                    warnings, float(noise) if np.isfinite(noise) else None, source, described)


def _uncertainties(H, s2, frac, free, values, bounds):
    """(std of each free parameter's log (NaN where not defined), their correlation (None
    where no std is defined), warnings) from the Hessian H of 0.5 sum r^2 in the logs, the
    residual variance s2 and each parameter's place ``frac`` in its log range (0, 1): a
    parameter within BOUND_FRACTION of a bound has no std, and the others' covariance is
    s2 H^-1 over them, defined where that block of H is positive definite (its smallest
    eigenvalue above HESSIAN_RCOND times its largest).  A std in log above 1 and a
    correlation beyond 0.999 are warned about."""
    k = len(free)
    warnings = []
    on_bound = (frac < BOUND_FRACTION) | (frac > 1 - BOUND_FRACTION)
    for i in np.flatnonzero(on_bound):
        side = "lower" if frac[i] < 0.5 else "upper"
        warnings.append(f"{free[i]} = {values[free[i]]:.4g} is on its {side} bound "
                        f"({bounds[free[i]][0 if side == 'lower' else 1]:g}): the data do not pin it; no std")
    inner = np.flatnonzero(~on_bound)
    sd = np.full(k, np.nan)
    corr = None
    if inner.size:
        Hi = np.asarray(H, np.float64)[np.ix_(inner, inner)]
        Hi = 0.5 * (Hi + Hi.T)
        eig = np.linalg.eigvalsh(Hi) if np.all(np.isfinite(Hi)) else np.full(inner.size, np.nan)
        if not np.all(np.isfinite(eig)) or eig[-1] <= 0 or eig[0] <= HESSIAN_RCOND * eig[-1]:
            warnings.append(f"the loss's Hessian is not positive definite (eigenvalues {eig[0]:.3g} .. {eig[-1]:.3g}"
                            f" in log {', '.join(free[i] for i in inner)}): the parameters are not determined "
                            "separately; no std")
        else:
            cov = s2 * np.linalg.inv(Hi)
            sd[inner] = np.sqrt(np.diag(cov))
            corr = np.full((k, k), np.nan)
            corr[np.ix_(inner, inner)] = cov / np.outer(sd[inner], sd[inner])
            for i in inner:
                if sd[i] > 1.0:
                    warnings.append(f"{free[i]} is barely determined: its std in log is {sd[i]:.3g} (a 1-sigma "
                                    "range wider than a factor e)")
            for a, b in zip(*np.triu_indices(inner.size, 1)):
                c = corr[inner[a], inner[b]]
                if abs(c) > 0.999:
                    warnings.append(f"log {free[inner[a]]} and log {free[inner[b]]} are correlated at {c:.5f}: "
                                    "only a combination of them is determined")
    return sd, corr, warnings


def _judge(rms, noise, source, stress, what=None):
    """The warning (a list of none or one) on a fit's rms residual against the noise level:
    too few points to estimate that level, or the residual over MISFIT_RATIO times it;
    ``what`` names the curve where there are several."""
    pre = "" if what is None else f"{what}: "
    if not np.isfinite(noise):
        return [f"{pre}{stress.size} data points are too few to estimate their noise level, so the fit cannot "
                "be judged against it (give noise)"]
    if rms > MISFIT_RATIO * noise and rms > 1e-12 * float(np.max(np.abs(stress))):
        return [f"{pre}the rms residual {rms:.3g} is {rms / noise:.3g}x the noise level {noise:.3g} "
                f"({source}): the model misses the data's shape"]
    return []


def _noise_level(strain, stress):
    """The data's noise level [stress units] and how it was found: the replicates'
    pooled scatter about their mean, else a robust estimate from each point's distance to
    the line through its neighbours (1.4826 median absolute value, scaled by the
    distance's own variance, 1 + w^2 + (1 - w)^2 times the noise's)."""
    R = stress.shape[0]
    if R > 1:
        dev = stress - stress.mean(axis=0)
        return float(np.sqrt(np.sum(dev**2) / (stress.shape[1] * (R - 1)))), "replicates"
    y = stress[0]
    if y.size < 5:
        return float("inf"), "too few points to estimate"
    h0, h1 = np.diff(strain)[:-1], np.diff(strain)[1:]
    w = h1 / (h0 + h1)
    e = y[1:-1] - (w * y[:-2] + (1 - w) * y[2:])
    return float(1.4826 * np.median(np.abs(e) / np.sqrt(1 + w**2 + (1 - w) ** 2))), "second differences"


def _curve_post(logs, strain, stress, fixed, free, curve):
    """The fitted curve, whether its solve succeeded, and the Hessian of 0.5 sum r^2 in the
    free parameters' logs (forward over forward mode through the solve)."""
    def values(lg):
        return dict(fixed, **{name: jnp.exp(lg[i]) for i, name in enumerate(free)})

    def half_sse(lg):
        return 0.5 * jnp.sum((curve(values(lg), strain)[0][None, :] - stress) ** 2)

    pred, ok = curve(values(logs), strain)
    return pred, ok, jax.jacfwd(jax.jacfwd(half_sse))(logs)


def _curve_solve(z0, strain, stress, fixed, free, lo, hi, max_iter, gtol, scale, scan, curve, scan_values):
    """L-BFGS on z (theta = lo + (hi - lo) sigmoid(z), theta = log value) of
    0.5 mean(r^2) / scale (scale: mean(stress^2), an argument, not baked into the
    compiled code); stops when |grad| <= gtol or after max_iter.  scan >= 0: first set
    z[scan] to the best of scan_values."""
    lo, hi = jnp.asarray(lo), jnp.asarray(hi)

    def model(z, s, f, y, sc):  # everything traced passed in: no closure over the outer trace
        logs = lo + (hi - lo) * jax.nn.sigmoid(z)
        v = dict(f, **{name: jnp.exp(logs[i]) for i, name in enumerate(free)})
        return 0.5 * jnp.mean((curve(v, s)[0][None, :] - y) ** 2) / sc

    # one jitted loss: every call site below (the scan, the optimiser's values and
    # gradients, the line search) reuses its trace instead of tracing the solver anew
    q = forward_grad(jax.jit(model))
    if scan >= 0:
        zs = jnp.log((np.log(scan_values) - lo[scan]) / (hi[scan] - np.log(scan_values)))
        losses = jax.vmap(lambda zz: q(z0.at[scan].set(zz), strain, fixed, stress, scale))(zs)
        z0 = z0.at[scan].set(zs[jnp.argmin(jnp.where(jnp.isfinite(losses), losses, jnp.inf))])
    loss = lambda z: q(z, strain, fixed, stress, scale)
    opt = lbfgs()
    vg = optax.value_and_grad_from_state(loss)

    def cond(c):
        z, state, it, g = c
        return (it < max_iter) & (g > gtol)

    def body(c):
        z, state, it, _ = c
        value, grad = vg(z, state=state)
        upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(z, upd), state, it + 1, optax.tree.norm(grad)

    z, state, it, g = jax.lax.while_loop(cond, body, (z0, opt.init(z0), jnp.int32(0), jnp.float64(jnp.inf)))
    value, grad = jax.value_and_grad(loss)(z)
    gn = jnp.linalg.norm(grad)
    return z, it, value, gn <= gtol * 10, gn
