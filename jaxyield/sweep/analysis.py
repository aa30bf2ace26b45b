"""What a phase diagram is read for: the brittle-ductile crossover line."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np



def crossover(ds, level=10.0, var="B_max", seeds=None):
    """Ductile -> brittle crossover per shear rate: the annealing value where the seed mean
    of log10(``var``) first reaches log10(``level``) going from weak to strong annealing,
    interpolated linearly in (log annealing, log var).  Returns a numpy array over
    ``ds.gdot`` (NaN where a row does not cross inside the grid).  seeds: optional (G, A, S)
    index array picking the seeds to average (the bootstrap uses it)."""
    ann = ds.attrs["annealing"]
    a = ds[ann].values
    order = np.argsort(a)
    la = np.log10(a[order])
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.log10(ds[var].values[:, order, :])
    if seeds is not None:
        v = np.take_along_axis(v, seeds[:, order, :], axis=-1)
    with np.errstate(invalid="ignore"), _quiet_nanmean():
        row = np.nanmean(np.where(np.isfinite(v), v, np.nan), axis=-1)
    target = np.log10(level)
    out = np.full(row.shape[0], np.nan)
    for i, r in enumerate(row):
        hit = np.nonzero(r >= target)[0]
        if hit.size == 0 or hit[0] == 0 or not np.isfinite(r[hit[0] - 1]):
            continue
        j = hit[0]
        f = (target - r[j - 1]) / (r[j] - r[j - 1])
        out[i] = 10.0 ** (la[j - 1] + f * (la[j] - la[j - 1]))
    return out


@contextlib.contextmanager
def _quiet_nanmean():
    """Silence numpy's warnings for all-NaN slices (rows with no good seed stay NaN)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def fit_crossover(ds, level=10.0, var="B_max", gdot_max=1e-2, gdot_min=0.0, n_boot=1000, seed=0):
    """Fit the crossover line gdot = 10^m / a* (a*: :func:`crossover`, e.g. t_w) over the
    rows with gdot_min <= gdot <= gdot_max (slow rows near the diffusive cutoff bend the
    line: exclude them with gdot_min): m = mean of log10(gdot a*), with its uncertainty from a
    bootstrap over seeds (each point's seeds resampled with replacement); also the free
    slope of log10 gdot against log10 a*.  Returns a dict (JSON-ready)."""
    g = ds.gdot.values
    use = (g <= gdot_max) & (g >= gdot_min)
    S = ds.sizes["seed"]
    rng = np.random.default_rng(seed)

    def fit(star):
        ok = use & np.isfinite(star)
        if ok.sum() == 0:
            return np.nan, np.nan
        m = float(np.mean(np.log10(g[ok] * star[ok])))
        slope = float(np.polyfit(np.log10(star[ok]), np.log10(g[ok]), 1)[0]) if ok.sum() >= 2 else np.nan
        return m, slope

    star = crossover(ds, level, var)
    m, slope = fit(star)
    boot = []
    for _ in range(n_boot if S > 1 else 0):
        idx = rng.integers(0, S, size=ds[var].shape)
        boot.append(fit(crossover(ds, level, var, seeds=idx)))
    boot = np.array(boot) if boot else np.full((1, 2), np.nan)
    with _quiet_nanmean():
        std = np.nanstd(boot, axis=0, ddof=1) if len(boot) > 1 else np.array([np.nan, np.nan])
    return dict(level=level, var=var, gdot_min=gdot_min, gdot_max=gdot_max, m=m, m_std=float(std[0]), slope=slope,
                slope_std=float(std[1]), n_rows=int((use & np.isfinite(star)).sum()), n_boot=len(boot),
                gdot=g.tolist(), crossover=[None if not np.isfinite(x) else float(x) for x in star])
