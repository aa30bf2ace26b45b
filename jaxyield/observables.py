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


# "The peak" of a stress-strain curve, everywhere in the package (sweeps, runs, fits,
# stability): the FIRST maximum, i.e. the largest stress before the curve first falls more
# than PEAK_RTOL (relative) below its running maximum.  On a deterministic curve this is its
# first local maximum; on an ensemble's noisy curve, fluctuations smaller than PEAK_RTOL do
# not count as a fall.  The first maximum does not depend on the window once the window holds
# it (the EPM's homogeneous curves oscillate forever, and for weak annealing their later
# maxima exceed the first).  The global maximum is :func:`max_stress`.
PEAK_RTOL = 1e-3


def _take(xp, a, j):
    return xp.take_along_axis(a, j[..., None], axis=-1)[..., 0]


def _cummax(xp, a):
    if xp is np:
        return np.maximum.accumulate(a, axis=-1)
    return jax.lax.cummax(a, axis=a.ndim - 1)


def peak_index(stress, rtol=PEAK_RTOL):
    """(i, found): the saved index of the peak (the first maximum, see PEAK_RTOL) and
    whether the curve falls more than ``rtol`` below it inside the window (False: the
    window holds no complete peak, and i is that of the global maximum, often the last
    point).  Last axis: strain."""
    xp = _xp(stress)
    s = jax.lax.stop_gradient(stress) if xp is jnp else stress
    run = _cummax(xp, s)
    fell = s < run - rtol * xp.abs(run)
    found = xp.any(fell, axis=-1)
    n = s.shape[-1]
    j = xp.where(found, xp.argmax(fell, axis=-1), n)
    before = xp.arange(n) < j[..., None]
    return xp.argmax(xp.where(before, s, -xp.inf), axis=-1), found


def _refine(xp, stress, i):
    """(value, shift in grid steps) of the parabola through the points i-1, i, i+1, where
    the curve is smooth there: the second differences at i-1, i and i+1 all negative and
    within a factor 2 of each other.  A peak that ends in a drop within one save (a brittle
    failure) or a kink is not a parabola, and takes its sampled value (as at the window's
    ends)."""
    n = stress.shape[-1]
    if n < 5:
        return _take(xp, stress, i), xp.zeros(i.shape)
    k = xp.clip(i, 2, n - 3)
    s = [_take(xp, stress, k + d) for d in (-2, -1, 0, 1, 2)]
    den = s[1] - 2.0 * s[2] + s[3]
    left, right = s[0] - 2.0 * s[1] + s[2], s[2] - 2.0 * s[3] + s[4]
    hi = xp.maximum(xp.maximum(den, left), right)
    lo = xp.minimum(xp.minimum(den, left), right)
    ok = (hi < 0.0) & (lo >= 2.0 * hi) & (k == i)
    safe = xp.where(ok, den, -1.0)
    shift = xp.where(ok, xp.clip(0.5 * (s[1] - s[3]) / safe, -1.0, 1.0), 0.0)
    return xp.where(ok, s[2] - 0.25 * (s[1] - s[3]) * shift, _take(xp, stress, i)), shift


def peak(strain, stress, rtol=PEAK_RTOL):
    """(peak stress [G], strain at the peak, found) of curves sampled on a uniform strain
    grid: the first maximum (see PEAK_RTOL), refined by the parabola through it and its two
    neighbours where the curve is smooth there (exact for a locally quadratic peak; smooth
    in the curve's values while the peak's point stays the same one, so gradients through
    it are the peak's).  found: the
    curve falls past the peak inside the window.  Broadcasts over leading axes."""
    xp = _xp(strain, stress)
    i, found = peak_index(stress, rtol)
    value, shift = _refine(xp, stress, i)
    strain = xp.broadcast_to(strain, stress.shape)
    h = strain[..., 1] - strain[..., 0]
    return value, _take(xp, strain, i) + shift * h, found


def first_peak(strain, stress, rtol=PEAK_RTOL):
    """:func:`peak` (the one definition of a curve's peak), under the name fits use."""
    return peak(strain, stress, rtol)


def peak_stress(stress, rtol=PEAK_RTOL):
    """The peak stress [G]: the curve's first maximum, refined (see :func:`peak`)."""
    xp = _xp(stress)
    return _refine(xp, stress, peak_index(stress, rtol)[0])[0]


def strain_at_peak(strain, stress, rtol=PEAK_RTOL):
    """Strain at the peak (the first maximum, see :func:`peak`), refined by a parabola."""
    return peak(strain, stress, rtol)[1]


def max_stress(stress):
    """The global maximum of Sigma(gamma) over the window (the saved values, unrefined).
    It differs from :func:`peak_stress` where a later maximum exceeds the first."""
    return _xp(stress).max(stress, axis=-1)


def peak_stress_refined(stress):
    """:func:`peak_stress` (kept under the name of earlier versions)."""
    return peak_stress(stress)


def steady_stress(stress, tail=0.1):
    """Measured steady-state stress [G]: mean of Sigma over the last ``tail`` fraction of
    the saved points.  Averaging over a window (rather than taking the last point) keeps
    noise and weak oscillations from biasing it; :func:`steady_settled` says whether the
    window's tail is flat enough to be read as the steady state."""
    n = stress.shape[-1]
    k = max(1, int(round(tail * n)))
    return _xp(stress).mean(stress[..., n - k:], axis=-1)


def steady_drift(stress, tail=0.1):
    """Mean of Sigma over the second half of the tail window minus that over its first half
    [G]: how much the curve still moves where its steady state is read."""
    n = stress.shape[-1]
    k = max(2, int(round(tail * n)))
    xp = _xp(stress)
    h = k // 2
    return xp.mean(stress[..., n - h:], axis=-1) - xp.mean(stress[..., n - k:n - h], axis=-1)


# a tail whose halves differ by more than this share of the overshoot (or, for tiny
# overshoots, of SETTLE_ABS_RTOL of the stress) has not settled: the window is too short
SETTLE_RTOL = 0.05
SETTLE_ABS_RTOL = 2e-3


def steady_settled(stress, tail=0.1, rtol=PEAK_RTOL):
    """True where the measured steady state can be trusted: the tail's drift
    (:func:`steady_drift`) is at most SETTLE_RTOL of the overshoot it is subtracted from,
    or SETTLE_ABS_RTOL of the steady stress, whichever is larger.  False flags a window too
    short for the curve to settle (lengthen strain_max)."""
    xp = _xp(stress)
    ss = steady_stress(stress, tail)
    over = peak_stress(stress, rtol) - ss
    bound = xp.maximum(SETTLE_RTOL * xp.abs(over), SETTLE_ABS_RTOL * xp.abs(ss))
    return xp.abs(steady_drift(stress, tail)) <= bound


def hann_mean(strain, stress, start):
    """Hann-weighted mean of a curve over strain >= start.  This is how a steady state is
    read off a persistently oscillating curve: the raised-cosine window suppresses an
    oscillation of N periods in the window as ~ 1/N^3 (a plain mean: 1/N)."""
    xp = _xp(strain, stress)
    x = (strain - start) / (strain[-1] - start)
    w = xp.where(x >= 0.0, xp.sin(xp.pi * xp.clip(x, 0.0, 1.0)) ** 2, 0.0)
    return xp.sum(w * stress, axis=-1) / xp.sum(w)


def overshoot(stress, tail=0.1, steady=None):
    """Overshoot height [G]: peak stress (the first maximum) minus the steady-state stress,
    ``steady`` where it is known exactly, else the measured :func:`steady_stress`."""
    ss = steady_stress(stress, tail) if steady is None else steady
    return peak_stress(stress) - ss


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
    ip = peak_index(stress)[0]
    after = xp.arange(stress.shape[-1]) >= ip[..., None]
    total = _take(xp, stress, ip) - xp.min(xp.where(after, stress, xp.inf), axis=-1)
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


# the rise to the peak must span at least this many save intervals for the peak to count
# as resolved (a coarser save grid can step over the whole overshoot)
MIN_RISE_SAVES = 10
# the observables that are read at or after the peak: undefined where the window does not
# resolve it (see :func:`peak_resolved`)
PEAK_OBSERVABLES = ("peak_stress", "strain_at_peak", "overshoot", "S_max", "B_max", "drop_in_one_save",
                    "peak_found")


def peak_resolved(stress, tail=0.1, rtol=PEAK_RTOL):
    """True where the saved curve resolves its peak: the rise to it spans at least
    MIN_RISE_SAVES saves, and either the curve falls past it inside the window or, where it
    never falls (a curve without an overshoot), its tail has settled
    (:func:`steady_settled`).  False: the window ends on a rising curve, or the saves are
    too coarse to see the peak; peak, overshoot, S_max and B_max are then not the curve's."""
    xp = _xp(stress)
    i, found = peak_index(stress, rtol)
    return (i >= MIN_RISE_SAVES) & (found | steady_settled(stress, tail, rtol))


def summarize(strain, stress, banding, tail=0.1, steady=None):
    """All scalar observables of one curve (or a batch of curves) as a dict.  ``steady``:
    the exact long-time stress where it is known (a deterministic homogeneous curve, whose
    window may end long before it settles); it then replaces the measured tail mean in
    steady_stress and overshoot, and steady_settled is True.  peak_found: the window holds
    the whole peak (the curve falls past it); steady_settled: the steady state is exact or
    its tail is flat (:func:`steady_settled`)."""
    xp = _xp(strain, stress)
    pk, at, found = peak(strain, stress)
    if steady is None:
        ss, settled = steady_stress(stress, tail), steady_settled(stress, tail)
    else:
        ss = xp.broadcast_to(xp.asarray(steady, dtype=pk.dtype), pk.shape)
        settled = xp.ones(pk.shape, bool)
    return dict(
        peak_stress=pk,
        strain_at_peak=at,
        steady_stress=ss,
        overshoot=pk - ss,
        S_max=s_max(strain, stress),
        B_max=b_max(banding),
        drop_in_one_save=drop_in_one_save(strain, stress),
        max_stress=max_stress(stress),
        peak_found=found,
        steady_settled=settled,
    )
