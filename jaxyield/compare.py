"""Statistics of an ensemble against a reference, shared by the benchmarks and the tests:
seed means and standard errors, z-scores of two sets of seeds, the seed scatter of a curve
smoothed over strain, and a curve's error in units of that scatter.  Plain numpy."""

from __future__ import annotations

import numpy as np


def seed_std(x, axis=0):
    """Sample standard deviation over seeds (ddof 1; 0 for a single seed)."""
    x = np.asarray(x, float)
    if x.shape[axis] < 2:
        return np.zeros_like(np.mean(x, axis=axis))
    return np.std(x, axis=axis, ddof=1)


def seed_stats(x, axis=0):
    """(mean, std, standard error of the mean) over seeds."""
    x = np.asarray(x, float)
    sd = seed_std(x, axis)
    return np.mean(x, axis=axis), sd, sd / np.sqrt(x.shape[axis])


def z_score(a, b, floor=0.0):
    """|mean(a) - mean(b)| / combined standard error (with ``floor`` added in quadrature),
    per column of the (seeds, ...) arrays a and b (independent seeds)."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    se = np.sqrt(a.var(0, ddof=1) / a.shape[0] + b.var(0, ddof=1) / b.shape[0] + floor**2)
    return np.abs(a.mean(0) - b.mean(0)) / np.maximum(se, 1e-12)


def smoothed_std(std, half):
    """RMS of a pointwise seed std over +-``half`` saved points (fewer at the ends): with
    few seeds the pointwise std is itself noisy and near 0 wherever the seeds' curves
    cross, which would make a max over strain of errors in its units meaningless."""
    std = np.asarray(std, float)
    c = np.concatenate([[0.0], np.cumsum(std**2)])
    i = np.arange(std.size)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, std.size)
    return np.sqrt((c[hi] - c[lo]) / (hi - lo))


def curve_errors(curve, ref, scale, strain):
    """|curve - ref| / scale at every saved strain (scale: the reference's seed std, e.g.
    smoothed): (rms, max, strain of the max)."""
    n = min(np.size(curve), np.size(ref), np.size(scale))
    e = np.abs(np.asarray(curve, float)[:n] - np.asarray(ref, float)[:n]) / np.asarray(scale, float)[:n]
    i = int(np.argmax(e))
    return float(np.sqrt(np.mean(e**2))), float(e[i]), float(np.asarray(strain)[i])


def drop_strain(strain, stress):
    """Strain of the steepest stress drop (the midpoint of the saved interval of the most
    negative d Sigma / d gamma), per seed for stress (..., T)."""
    strain, stress = np.asarray(strain, float), np.asarray(stress, float)
    i = np.argmin(np.diff(stress, axis=-1) / np.diff(strain), axis=-1)
    return 0.5 * (strain[i] + strain[i + 1])
