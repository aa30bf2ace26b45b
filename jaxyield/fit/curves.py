"""Several start-up curves fitted at once: material parameters shared by every curve, and
parameters of each curve's own (its annealing state), as an experimentalist records
start-up at several shear rates and sample ages.  Least squares over all curves (optax
L-BFGS on log parameters), uncertainties from the Hessian of the loss, the same warnings
as :func:`jaxyield.fit_curve`."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _validate as V
from .._runtime import x64
from ..io import CurveData, check_curve, read_curve
from ._optim import forward_grad, lbfgs
from .curve import CONVERGED_MEANS, _judge, _noise_level, _uncertainties
from .overshoot import _fitted

_COMPILED = {}


@dataclasses.dataclass
class CurvesFit:
    """A joint fit of several curves: ``values`` the shared parameters (free and fixed),
    ``per_curve`` one dict a curve (its own free parameters and its fixed ones, gdot
    among them); ``std`` name -> 1-sigma (None where not defined), names of a curve's
    own parameters as ``tw[0]``, ``tw[1]``, ...; ``fitted`` the model at each curve's
    strains."""

    model: str
    protocol: str
    method: str
    free: tuple
    per_curve_free: tuple
    values: dict
    per_curve: list
    std: dict
    rel_std: dict
    correlation: np.ndarray
    names: tuple             # the fitted parameters in the order of correlation
    rms_residual: list       # per curve [G]
    noise: list              # per curve [G]
    noise_source: list
    iterations: int
    converged: bool
    loss: float
    warnings: list
    strain: list
    stress: list
    fitted: list
    wall_s: float

    @property
    def ok(self):
        return self.converged and not self.warnings

    def summary(self):
        return dict(model=self.model, protocol=self.protocol, method=self.method, free=list(self.free),
                    per_curve_free=list(self.per_curve_free), values=self.values, per_curve=self.per_curve,
                    std=self.std, rel_std=self.rel_std, names=list(self.names),
                    correlation=None if self.correlation is None else self.correlation.tolist(),
                    rms_residual=self.rms_residual, noise=self.noise, noise_source=self.noise_source,
                    n_curves=len(self.strain), n_points=[int(s.size) for s in self.strain],
                    iterations=self.iterations, converged=self.converged, converged_means=CONVERGED_MEANS,
                    warnings=list(self.warnings), ok=self.ok, loss=self.loss, wall_s=self.wall_s)


def _curve_data(i, c, name, protocol):
    """(strain, stress (R, T), the curve's fixed values, header meta) of one entry."""
    c = dict(c)
    if "data" in c:
        d = c.pop("data")
        if not isinstance(d, CurveData):
            d = read_curve(d, seeds=c.pop("seeds", "mean"), model=name, protocol=protocol,
                           check_header=c.pop("check_header", True))
        strain, stress, meta = d.strain, d.stress, d.meta or {}
    else:
        try:
            strain, stress = c.pop("strain"), c.pop("stress")
        except KeyError:
            raise ValueError(f"curves[{i}] must give strain and stress, or data") from None
        meta = {}
        strain, stress = check_curve(strain, stress, f"curves[{i}]")
    if "gdot" not in c and meta.get("gdot") is not None:
        c["gdot"] = float(meta["gdot"])
    return strain, stress, c


def fit_curves(curves, *, model="fluidity", free=("tw",), per_curve=(), protocol=None, method=None, init=None,
               max_iter=500, gtol=1e-9):
    """Fit the model's homogeneous curve to several curves at once.  ``curves``: a list of
    dicts, each the data (``strain`` and ``stress``, or ``data``: a file or a
    :class:`jaxyield.CurveData`, with ``seeds``) and that curve's fixed values (``gdot``,
    required unless its file's header gives it; any other parameter known for that curve);
    parameters given in every curve's dict alike may be given in each.  ``free``: the
    fitted parameters; ``per_curve``: those among them each curve has its own of (an
    annealing state: tw, ltilde, x0, ...), the rest shared (material: G, eta, tau0, x).
    ``init``: starting values (name -> value; a per-curve one: a value or a list).  The
    loss is 0.5 sum over every curve's points of r^2 / mean(stress^2); uncertainties and
    warnings as :func:`jaxyield.fit_curve`'s.  Returns a :class:`CurvesFit`."""
    m = _fitted(model, protocol, "curve_fit", "fit curves")
    spec = m.curve_fit
    method = V.choice("method", spec.methods[0] if method is None else method, spec.methods) if spec.methods \
        else None
    if not isinstance(curves, (list, tuple)) or not curves:
        raise ValueError("curves must be a non-empty list of dicts (the data and each curve's fixed values)")
    name, protocol = m.family, m.variant_value or None
    bounds = spec.bounds
    free, per_curve = tuple(free), tuple(per_curve)
    if not free or len(set(free)) != len(free) or set(free) - set(bounds):
        raise ValueError(f"free must name distinct parameters among {', '.join(bounds)} (got {free!r})")
    if set(per_curve) - set(free):
        raise ValueError(f"per_curve must name free parameters (got {per_curve!r}, free {free!r})")
    shared = tuple(k for k in free if k not in per_curve)
    data = [_curve_data(i, c, name, protocol) for i, c in enumerate(curves)]
    n_c = len(data)
    fixed_c = []
    for i, (_, _, c) in enumerate(data):
        bad = sorted(set(c) - set(bounds))
        if bad:
            raise ValueError(f"curves[{i}]: unknown parameter(s) {', '.join(bad)} (allowed: {', '.join(bounds)})")
        clash = sorted(set(c) & set(free))
        if clash:
            raise ValueError(f"curves[{i}]: {', '.join(clash)} is free (fitted), not fixed")
        if "gdot" not in c and "gdot" not in free:
            raise ValueError(f"curves[{i}] needs gdot (its shear rate), or name gdot free")
        fixed_c.append(dict(spec.defaults, **{k: V.number(f"curves[{i}] {k}", v, lo=0, lo_open=True)
                                               for k, v in c.items()}))
    names = shared + tuple(f"{k}[{i}]" for i in range(n_c) for k in per_curve)
    n_pts = sum(d[1].size for d in data)
    if n_pts <= len(names):
        raise ValueError(f"need more data points ({n_pts}) than fitted parameters ({len(names)})")
    init = dict(init or {})
    scan_name, scan_values = spec.scan
    scan = scan_name if (scan_name in free and scan_name not in init) else None
    start = {}
    for k in free:
        v = init.pop(k, spec.defaults.get(k, spec.start.get(k, 1.0)))
        vs = list(v) if isinstance(v, (list, tuple, np.ndarray)) else [v] * (n_c if k in per_curve else 1)
        if len(vs) != (n_c if k in per_curve else 1):
            raise ValueError(f"init {k}: {'one value a curve' if k in per_curve else 'one value'} (got {v!r})")
        for j, x in enumerate(vs):
            V.number(f"init {k}", x, lo=bounds[k][0], hi=bounds[k][1])
            start[k if k in shared else f"{k}[{j}]"] = float(x)
    if init:
        raise ValueError(f"init names {', '.join(init)}, which is not free")
    max_iter = V.integer("max_iter", max_iter, lo=1, hi=100_000)
    base = [n.split("[")[0] for n in names]
    lo = np.log([bounds[b][0] for b in base])
    hi = np.log([bounds[b][1] for b in base])
    x0 = np.log([start[n] for n in names])
    z0 = np.log((x0 - lo) / (hi - x0))
    t0 = time.perf_counter()
    with x64():
        fns = [spec.curve(d[0], method) for d in data]
        static = (m.name, method, free, per_curve, tuple(d[1].shape for d in data), tuple(f[1] for f in fns),
                  max_iter, gtol, scan)
        exe = _COMPILED.get(static)
        if exe is None:
            exe = _COMPILED[static] = _build(tuple(f[0] for f in fns), names, shared, per_curve, n_c, lo, hi,
                                             max_iter, gtol, scan, scan_values)
        S = tuple(jnp.asarray(d[0]) for d in data)
        Y = tuple(jnp.asarray(d[1]) for d in data)
        F = tuple({k: jnp.float64(v) for k, v in f.items()} for f in fixed_c)
        scale = jnp.float64(np.sum([np.sum(d[1] ** 2) for d in data]) / n_pts)
        z, it, loss, ok, preds, solved, H = exe(jnp.asarray(z0), S, Y, F, scale)
        logs = np.asarray(lo + (hi - lo) * jax.nn.sigmoid(z))
        preds = [np.asarray(p) for p in preds]
        H = np.asarray(H)
    vals = {n: float(np.exp(v)) for n, v in zip(names, logs)}
    r = [p[None, :] - d[1] for p, d in zip(preds, data)]
    ssr = float(sum(np.sum(x**2) for x in r))
    s2 = ssr / max(n_pts - len(names), 1)
    frac = (logs - lo) / (hi - lo)
    warnings = []
    sd, corr, more = _uncertainties(H, s2, frac, names, vals, {n: bounds[b] for n, b in zip(names, base)})
    warnings += more
    if not bool(np.all(np.asarray(solved))):
        warnings.append("the model's curve did not solve at the fitted parameters for every curve")
    rms, noise, source = [], [], []
    for i, (x, d) in enumerate(zip(r, data)):
        rm = float(np.sqrt(np.mean(x**2)))
        nz, src = _noise_level(d[0], d[1])
        rms.append(rm), noise.append(nz), source.append(src)
        warnings += _judge(rm, nz, src, d[1], f"curve {i}")
    values = dict(spec.defaults, **{k: vals[k] for k in shared})
    per = [dict({k: fixed_c[i][k] for k in data[i][2]}, **{k: vals[f"{k}[{i}]"] for k in per_curve})
           for i in range(n_c)]
    std = {n: (None if np.isnan(sd[j]) else float(vals[n] * sd[j])) for j, n in enumerate(names)}
    rel = {n: (None if np.isnan(sd[j]) else float(sd[j])) for j, n in enumerate(names)}
    return CurvesFit(name, protocol, method, free, per_curve, values, per, std, rel, corr, names, rms, noise, source,
                     int(it), bool(ok) and bool(np.all(np.asarray(solved))), float(loss), warnings,
                     [d[0] for d in data], [d[1] for d in data], preds, time.perf_counter() - t0)


def _build(curves, names, shared, per_curve, n_c, lo, hi, max_iter, gtol, scan_name, scan_values):
    """The jitted joint fit: (z0, strains, stresses, fixed values, scale) -> (z, iterations,
    loss, converged, fitted curves, solved flags, Hessian of 0.5 sum r^2 in the logs).  A
    free scanned parameter starts from the best of scan_values (each curve's own, for a
    per-curve one)."""
    L, U = jnp.asarray(lo), jnp.asarray(hi)
    idx = {n: i for i, n in enumerate(names)}

    def values(logs, i, f):
        v = dict(f)
        v.update({k: jnp.exp(logs[idx[k]]) for k in shared})
        v.update({k: jnp.exp(logs[idx[f"{k}[{i}]"]]) for k in per_curve})
        return v

    def half_sse_logs(logs, S, Y, F):
        return sum(0.5 * jnp.sum((curves[i](values(logs, i, F[i]), S[i])[0][None, :] - Y[i]) ** 2) for i in range(n_c))

    def loss_z(z, S, Y, F, sc, n):
        return half_sse_logs(L + (U - L) * jax.nn.sigmoid(z), S, Y, F) / (sc * n)

    def run(z0, S, Y, F, sc):
        n = sum(y.size for y in Y)
        q = forward_grad(jax.jit(loss_z))
        loss = lambda z: q(z, S, Y, F, sc, n)
        if scan_name is not None:
            sv = np.log(scan_values)
            targets = [scan_name] if scan_name in shared else [f"{scan_name}[{i}]" for i in range(n_c)]
            for t in targets:
                j = idx[t]
                zs = jnp.log((sv - lo[j]) / (hi[j] - sv))
                ls = jax.vmap(lambda zz: loss(z0.at[j].set(zz)))(zs)
                z0 = z0.at[j].set(zs[jnp.argmin(jnp.where(jnp.isfinite(ls), ls, jnp.inf))])
        opt = lbfgs()
        vg = optax.value_and_grad_from_state(loss)

        def body(c):
            z, state, it, _ = c
            value, grad = vg(z, state=state)
            upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss)
            return optax.apply_updates(z, upd), state, it + 1, optax.tree.norm(grad)

        z, state, it, g = jax.lax.while_loop(lambda c: (c[2] < max_iter) & (c[3] > gtol), body,
                                             (z0, opt.init(z0), jnp.int32(0), jnp.float64(jnp.inf)))
        value, grad = jax.value_and_grad(loss)(z)
        logs = L + (U - L) * jax.nn.sigmoid(z)
        outs = [curves[i](values(logs, i, F[i]), S[i]) for i in range(n_c)]
        H = jax.jacfwd(jax.jacfwd(lambda lg: half_sse_logs(lg, S, Y, F)))(logs)
        return (z, it, value, jnp.linalg.norm(grad) <= gtol * 10, tuple(o[0] for o in outs),
                jnp.stack([jnp.all(o[1]) for o in outs]), H)

    return jax.jit(run)
