"""The fast stepper's clocks along a step's linear paths: the time above threshold
(athermal) and the integrated hazard of a thermal law, and the instants they run out."""

from __future__ import annotations


import jax.numpy as jnp



def _above_time(x0, x1, dur, lc):
    """Time a linear path from x0 to x1 (taking ``dur``) spends at |x| > lc."""
    ad = jnp.maximum(jnp.abs(x1 - x0), 1e-30)
    up = jnp.clip((jnp.maximum(x0, x1) - lc) / ad, 0.0, 1.0)
    lo = jnp.clip((-lc - jnp.minimum(x0, x1)) / ad, 0.0, 1.0)
    return dur * (up + lo)


def _entry_time(x0, x1, dur, lc):
    """First time the linear path is at |x| > lc (dur if never)."""
    d = x1 - x0
    sd = jnp.where(d == 0, 1.0, d)
    f = jnp.where(d > 0, (lc - x0) / sd, jnp.where(d < 0, (x0 + lc) / (-sd), 1.0))
    return dur * jnp.where(jnp.abs(x0) > lc, 0.0, jnp.clip(f, 0.0, 1.0))


def _mean_exp(a, b):
    """(e^b - e^a)/(b - a): the mean of exp over an exponent linear from a to b."""
    d = jnp.abs(b - a)
    return jnp.exp(jnp.maximum(a, b)) * jnp.where(d > 1e-4, -jnp.expm1(-d) / jnp.maximum(d, 1e-4), 1.0 - 0.5 * d)


def _thermal_hazard(law, x0, x1, dur, E):
    """tau0 x the integrated hazard of a thermal law along the linear path x0 -> x1 (taking
    ``dur``): time at |l| >= threshold counts fully, the rest with its log rate taken linear
    in time between the ends (exact to k dl^2/(8x) in the exponent, dl the path's length)."""
    up = _above_time(x0, x1, dur, law.threshold(E))
    return up + (dur - up) * _mean_exp(law.log_rate(x0, E), law.log_rate(x1, E))


def _grow_time(c, dur, a, b):
    """First t in [0, dur] with int_0^t exp(a + (b - a) s/dur) ds = c (dur if never)."""
    z = c * jnp.exp(-a)
    sl = (b - a) / jnp.maximum(dur, 1e-30)
    q = sl * z
    t = jnp.where(jnp.abs(q) < 1e-4, z * (1.0 - 0.5 * q),
                  jnp.log1p(jnp.maximum(q, -1.0)) / jnp.where(sl == 0, 1.0, sl))
    return jnp.where(jnp.isfinite(t) & (q > -1.0), jnp.clip(t, 0.0, dur), dur)


def _thermal_hit(law, x0, x1, dur, E, c):
    """The instant in [0, dur] at which the hazard along the path (see _thermal_hazard)
    reaches c [time] (about dur or later if it does not): the path's pieces at and below
    the threshold taken in time order."""
    a, b = law.log_rate(x0, E), law.log_rate(x1, E)
    up = _above_time(x0, x1, dur, law.threshold(E))
    low = dur - up
    low_hazard = low * _mean_exp(a, b)
    from_up = jnp.where(c <= up, c, up + _grow_time(c - up, low, 0.0, b))
    from_low = jnp.where(c <= low_hazard, _grow_time(c, low, a, b), low + (c - low_hazard))
    return jnp.where(a >= 0, from_up, from_low)
