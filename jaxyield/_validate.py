"""Argument checks run in Python before tracing: one clear ValueError per bad input."""

from __future__ import annotations

import math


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
        left = "" if lo is None else ("(" if lo_open else "[") + f"{lo:g}"
        right = "" if hi is None else f"{hi:g}" + (")" if hi_open else "]")
        rng = f"{left or '(-inf'}, {right or 'inf)'}"
        raise ValueError(f"{name} must be in {rng} (got {value!r})")
    return x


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
