"""Argument checks run in Python before tracing: one clear ValueError per bad input.
:func:`param` also lets traced values through (under jit, vmap, grad), checked at run
time by ``equinox.error_if``."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp


def number(name, value, *, lo=None, hi=None, lo_open=False, hi_open=False):
    """Return ``value`` as a float, or raise ValueError naming ``name`` and the range."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number (got {value!r})") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite (got {value!r})")
    bad = (
        (lo is not None and (x <= lo if lo_open else x < lo))
        or (hi is not None and (x >= hi if hi_open else x > hi))
    )
    if bad:
        raise ValueError(f"{name} must be in {_range(lo, hi, lo_open, hi_open)} (got {value!r})")
    return x


def _range(lo, hi, lo_open, hi_open):
    def fmt(v):
        return "its bound" if traced(v) else f"{v:g}"

    left = "" if lo is None else ("(" if lo_open else "[") + fmt(lo)
    right = "" if hi is None else fmt(hi) + (")" if hi_open else "]")
    return f"{left or '(-inf'}, {right or 'inf)'}"


def traced(value):
    """Whether ``value`` is a JAX tracer (inside jit, vmap or grad)."""
    return isinstance(value, jax.core.Tracer)


def param(name, value, *, lo=None, hi=None, lo_open=False, hi_open=False):
    """A model parameter: :func:`number` for a concrete value; a traced one (or a traced
    bound) passes through as a float array, with the range checked when it runs
    (``equinox.error_if``: an error naming ``name`` and the range, never a silent NaN)."""
    if not (traced(value) or traced(lo) or traced(hi)):
        return number(name, value, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open)
    x = jnp.asarray(value, dtype=float)
    bad = ~jnp.isfinite(x)
    if lo is not None:
        bad = bad | ((x <= lo) if lo_open else (x < lo))
    if hi is not None:
        bad = bad | ((x >= hi) if hi_open else (x > hi))
    return eqx.error_if(x, bad, f"{name} must be finite and in {_range(lo, hi, lo_open, hi_open)}")


def integer(name, value, *, lo=1, hi=None):
    """Return ``value`` as an int in [lo, hi], or raise ValueError."""
    if isinstance(value, bool) or not _isnum(value) or not float(value).is_integer():
        raise ValueError(f"{name} must be an integer (got {value!r})")
    n = int(value)
    if n < lo or (hi is not None and n > hi):
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng} (got {value!r})")
    return n


def choice(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(str, allowed))} (got {value!r})")
    return value


def _isnum(v):
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False
