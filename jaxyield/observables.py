"""Observables: pure functions of a run's saved curves.

All take the saved strain grid ``strain`` (shape (T,), or broadcastable to the curves)
and curves whose last axis is that grid, so they broadcast over leading (seed, batch)
axes.  Stresses are in units of
G, strains are dimensionless.
"""

from __future__ import annotations

import jax.numpy as jnp


def peak_stress(stress):
    """Maximum of Sigma(gamma) over the run."""
    return jnp.max(stress, axis=-1)


def strain_at_peak(strain, stress):
    """Strain at the stress maximum, refined by a parabola through the three saved
    points around it (exact for a locally quadratic peak)."""
    strain = jnp.broadcast_to(strain, stress.shape)
    i = jnp.clip(jnp.argmax(stress, axis=-1), 1, stress.shape[-1] - 2)
    take = lambda a, j: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]
    s0, s1, s2 = take(stress, i - 1), take(stress, i), take(stress, i + 1)
    h = strain[..., 1] - strain[..., 0]
    denom = s0 - 2.0 * s1 + s2
    shift = jnp.where(denom < 0, 0.5 * (s0 - s2) / jnp.where(denom < 0, denom, -1.0), 0.0)
    return take(strain, i) + jnp.clip(shift, -1.0, 1.0) * h


def steady_stress(stress, tail=0.1):
    """Steady-state stress: mean of Sigma over the last ``tail`` fraction of the saved
    points.  Averaging over a window (rather than taking the last point) keeps
    persistent oscillations or noise from biasing the estimate."""
    n = stress.shape[-1]
    k = max(1, int(round(tail * n)))
    return jnp.mean(stress[..., n - k :], axis=-1)


def overshoot(stress, tail=0.1):
    """Overshoot height: peak stress minus steady-state stress."""
    return peak_stress(stress) - steady_stress(stress, tail)


def stress_slope(strain, stress):
    """d Sigma / d gamma between consecutive saved points (shape (..., T-1))."""
    return jnp.diff(stress, axis=-1) / jnp.diff(strain, axis=-1)


def s_max(strain, stress):
    """S_max: the steepest stress drop, max over the run of -dSigma/dgamma; 0 if Sigma
    never falls.  Evaluated on the saved strain grid."""
    return jnp.maximum(jnp.max(-stress_slope(strain, stress), axis=-1), 0.0)


def b_max(banding):
    """B_max: maximum over the run of a degree-of-banding curve B(gamma)."""
    return jnp.max(banding, axis=-1)


def banding_range(gdot_profile, gdot_mean):
    """Fluidity-model degree of banding: (gdot_max - gdot_min) / gdot_mean, reduced
    over the last (y) axis."""
    return (jnp.max(gdot_profile, axis=-1) - jnp.min(gdot_profile, axis=-1)) / gdot_mean


def banding_variance(gdot_profile, gdot_mean):
    """EPM degree of banding: variance of gdot across streamlines / gdot_mean**2."""
    return jnp.var(gdot_profile, axis=-1) / gdot_mean**2


def banding_std(gdot_profile, gdot_mean):
    """SGR degree of banding: standard deviation of gdot over y / gdot_mean."""
    return jnp.std(gdot_profile, axis=-1) / gdot_mean


def summarize(strain, stress, banding, tail=0.1):
    """All scalar observables of one curve (or a batch of curves) as a dict."""
    return dict(
        peak_stress=peak_stress(stress),
        strain_at_peak=strain_at_peak(strain, stress),
        steady_stress=steady_stress(stress, tail),
        overshoot=overshoot(stress, tail),
        S_max=s_max(strain, stress),
        B_max=b_max(banding),
    )
