"""Observables: pure functions of a run's saved curves.

All take the saved strain grid ``strain`` (shape (T,), or broadcastable to the curves)
and curves whose last axis is that grid, so they broadcast over leading (seed, batch)
axes.  Stresses are in units of G, strains are dimensionless.

Every function works on JAX arrays (jit, vmap and grad pass through) and on numpy
arrays, which it evaluates with numpy (no JAX dispatch or compilation for results that
are already on the host).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*arrays):
    """numpy when every argument is a numpy array or a Python number, else jax.numpy."""
    return jnp if any(isinstance(a, jax.Array) or isinstance(a, jax.core.Tracer) for a in arrays) else np


def peak_stress(stress):
    """Maximum of Sigma(gamma) over the run."""
    return _xp(stress).max(stress, axis=-1)


def _take(xp, a, j):
    return xp.take_along_axis(a, j[..., None], axis=-1)[..., 0]


def strain_at_peak(strain, stress):
    """Strain at the stress maximum, refined by a parabola through the three saved
    points around it (exact for a locally quadratic peak)."""
    xp = _xp(strain, stress)
    strain = xp.broadcast_to(strain, stress.shape)
    i = xp.clip(xp.argmax(stress, axis=-1), 1, stress.shape[-1] - 2)
    s0, s1, s2 = _take(xp, stress, i - 1), _take(xp, stress, i), _take(xp, stress, i + 1)
    h = strain[..., 1] - strain[..., 0]
    denom = s0 - 2.0 * s1 + s2
    shift = xp.where(denom < 0, 0.5 * (s0 - s2) / xp.where(denom < 0, denom, -1.0), 0.0)
    return _take(xp, strain, i) + xp.clip(shift, -1.0, 1.0) * h


def peak_stress_refined(stress):
    """Maximum of a sampled curve refined by a parabola through the three points around
    it (smooth in the parameters while the argmax stays put, hence differentiable).
    Global maximum: for weak annealing (ltilde >~ 0.2) at slow shear the later maxima of
    the EPM's persistent oscillation exceed the first one, so pass a truncated curve for
    the first.  Last axis: strain."""
    xp = _xp(stress)
    i = xp.clip(xp.argmax(stress, axis=-1), 1, stress.shape[-1] - 2)
    s0, s1, s2 = _take(xp, stress, i - 1), _take(xp, stress, i), _take(xp, stress, i + 1)
    den = s0 - 2.0 * s1 + s2
    safe = xp.where(den < 0.0, den, -1.0)
    return xp.where(den < 0.0, s1 - (s2 - s0) ** 2 / (8.0 * safe), s1)


def first_peak(strain, stress):
    """(peak, strain at peak, found) of the first local maximum of a curve sampled on a
    uniform grid: the first point above both neighbours (the first downcrossing of
    d Sigma/d gamma), refined by the parabola through it and its neighbours.  Smooth in
    the curve's values while that point stays the same one, so gradients through it are
    the peak's (to the parabola's O(h^3)).  found False (and the curve's last value) when
    the curve has no interior local maximum.  1-D curves (vmap for batches)."""
    xp = _xp(strain, stress)
    d = stress[1:] - stress[:-1]
    is_max = (d[:-1] > 0) & (d[1:] <= 0)
    found = xp.any(is_max)
    i = xp.where(found, xp.argmax(is_max) + 1, stress.shape[-1] - 2)
    s0, s1, s2 = stress[i - 1], stress[i], stress[i + 1]
    den = s0 - 2.0 * s1 + s2
    safe = xp.where(den < 0.0, den, -1.0)
    shift = xp.where(den < 0.0, xp.clip(0.5 * (s0 - s2) / safe, -1.0, 1.0), 0.0)
    peak = xp.where(den < 0.0, s1 - 0.25 * (s0 - s2) * shift, s1)
    h = strain[1] - strain[0]
    return (xp.where(found, peak, stress[-1]), xp.where(found, strain[i] + shift * h, strain[-1]), found)


def steady_stress(stress, tail=0.1):
    """Steady-state stress: mean of Sigma over the last ``tail`` fraction of the saved
    points.  Averaging over a window (rather than taking the last point) keeps
    persistent oscillations or noise from biasing the estimate."""
    n = stress.shape[-1]
    k = max(1, int(round(tail * n)))
    return _xp(stress).mean(stress[..., n - k:], axis=-1)


def hann_mean(strain, stress, start):
    """Hann-weighted mean of a curve over strain >= start.  This is how a steady state is
    read off a persistently oscillating curve: the raised-cosine window suppresses an
    oscillation of N periods in the window as ~ 1/N^3 (a plain mean: 1/N)."""
    xp = _xp(strain, stress)
    x = (strain - start) / (strain[-1] - start)
    w = xp.where(x >= 0.0, xp.sin(xp.pi * xp.clip(x, 0.0, 1.0)) ** 2, 0.0)
    return xp.sum(w * stress, axis=-1) / xp.sum(w)


def overshoot(stress, tail=0.1):
    """Overshoot height: peak stress minus steady-state stress."""
    return peak_stress(stress) - steady_stress(stress, tail)


def stress_slope(strain, stress):
    """d Sigma / d gamma between consecutive saved points (shape (..., T-1))."""
    xp = _xp(strain, stress)
    return xp.diff(stress, axis=-1) / xp.diff(strain, axis=-1)


def s_max(strain, stress):
    """S_max: the steepest stress drop, max over the run of -dSigma/dgamma; 0 if Sigma
    never falls.  Evaluated on the saved strain grid."""
    xp = _xp(strain, stress)
    return xp.maximum(xp.max(-stress_slope(strain, stress), axis=-1), 0.0)


def drop_in_one_save(strain, stress):
    """The share of the stress drop (the peak to the lowest stress after it) that falls in
    the one save interval where S_max is read; 0 if Sigma never falls.  Near 1 the drop
    is narrower than the save grid: S_max and B_max (both read at saves) are then lower
    bounds set by the readout, and a finer ``dstrain`` resolves them.  A drop resolved by
    n saves gives about 1/n."""
    xp = _xp(strain, stress)
    strain = xp.broadcast_to(strain, stress.shape)
    fall = -xp.diff(stress, axis=-1)
    j = xp.argmax(fall / xp.diff(strain, axis=-1), axis=-1)
    ip = xp.argmax(stress, axis=-1)
    after = xp.arange(stress.shape[-1]) >= ip[..., None]
    total = peak_stress(stress) - xp.min(xp.where(after, stress, xp.inf), axis=-1)
    one = _take(xp, fall, j)
    return xp.where((total > 0) & (one > 0), xp.clip(one / xp.where(total > 0, total, 1.0), 0.0, 1.0), 0.0)


def b_max(banding):
    """B_max: maximum over the run of a degree-of-banding curve B(gamma)."""
    return _xp(banding).max(banding, axis=-1)


def banding_range(gdot_profile, gdot_mean):
    """Fluidity-model degree of banding: (gdot_max - gdot_min) / gdot_mean, reduced
    over the last (y) axis."""
    xp = _xp(gdot_profile, gdot_mean)
    return (xp.max(gdot_profile, axis=-1) - xp.min(gdot_profile, axis=-1)) / gdot_mean


def banding_variance(gdot_profile, gdot_mean):
    """EPM degree of banding: variance of gdot across streamlines / gdot_mean**2."""
    return _xp(gdot_profile, gdot_mean).var(gdot_profile, axis=-1) / gdot_mean**2


def banding_std(gdot_profile, gdot_mean):
    """SGR degree of banding: standard deviation of gdot over y / gdot_mean."""
    return _xp(gdot_profile, gdot_mean).std(gdot_profile, axis=-1) / gdot_mean


def summarize(strain, stress, banding, tail=0.1, steady=None):
    """All scalar observables of one curve (or a batch of curves) as a dict.  ``steady``:
    the exact long-time stress where it is known (a deterministic homogeneous curve whose
    window ends before it settles); it then replaces the tail mean in steady_stress and
    overshoot.  Default: the mean over the last ``tail`` of the window."""
    pk = peak_stress(stress)
    ss = steady_stress(stress, tail) if steady is None else _xp(stress).broadcast_to(steady, pk.shape)
    return dict(
        peak_stress=pk,
        strain_at_peak=strain_at_peak(strain, stress),
        steady_stress=ss,
        overshoot=pk - ss,
        S_max=s_max(strain, stress),
        B_max=b_max(banding),
        drop_in_one_save=drop_in_one_save(strain, stress),
    )
