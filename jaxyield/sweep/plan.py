"""A sweep's inputs: the value lists, the validated :class:`Plan` (model, grid and every
setting) and what a sweep records per member."""

from __future__ import annotations

import os

import numpy as np

from .. import _validate as V
from ..models import check_applies, get_model


# format 3: chunks are named and tagged by the settings; the peak is the first maximum
# (refined), the homogeneous steady states of every model are exact, and the flags
# peak_found / steady_settled are stored
FORMAT = "jaxyield-phase-diagram/3"
MAX_POINTS = 100_000  # grid points of one sweep (each is planned in Python before any run)
OBSERVABLES = ("peak_stress", "strain_at_peak", "steady_stress", "overshoot", "S_max", "B_max",
               "drop_in_one_save", "max_stress", "peak_found", "steady_settled")
UNITS = dict(peak_stress="G", strain_at_peak="1", steady_stress="G", overshoot="G", S_max="G",
             B_max="1", drop_in_one_save="1", max_stress="G", peak_found="1", steady_settled="1")
LONG_NAMES = dict(
    peak_stress="peak stress (the curve's first maximum)", strain_at_peak="strain at the peak",
    steady_stress="steady stress (homogeneous: the exact long-time limit; banded: the mean over the window's tail)",
    overshoot="overshoot height (peak - steady)", S_max="steepest stress drop max(-dSigma/dgamma)",
    B_max="largest degree of banding over the run",
    drop_in_one_save="share of the stress drop in the save interval of S_max (near 1: S_max, B_max are lower "
                     "bounds set by the save grid)",
    max_stress="largest stress over the window (the peak unless a later maximum exceeds it)",
    peak_found="1 where the window holds the whole peak (the curve falls past it), else 0",
    steady_settled="1 where the steady stress is exact or read off a settled tail, else 0 (window too short)")


# --------------------------------------------------------------------------- inputs

def _fmt(v):
    return f"{float(v):.12g}"


def _key(g, a, s=0):
    """A member's name in the store: gdot, annealing value (12 digits) and seed index;
    homogeneous records are seed 0 of their point."""
    return f"{_fmt(g)}|{_fmt(a)}|{int(s)}"


def parse_values(name, text):
    """Parse ``a:b:n`` (n log-spaced values from a to b) or ``v1,v2,...`` into a float
    array (ValueError naming ``name`` on malformed input)."""
    text = str(text).strip()
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"--{name} must be a:b:n (n log-spaced values) or a list v1,v2,... (got {text!r})")
        a = V.number(f"{name} start", parts[0], lo=0, lo_open=True)
        b = V.number(f"{name} end", parts[1], lo=0, lo_open=True)
        n = V.integer(f"{name} count n in a:b:n", parts[2], lo=1, hi=10_000)
        if n == 1 and a != b:
            raise ValueError(f"--{name} a:b:1 needs a == b (got {text!r})")
        return np.geomspace(a, b, n)
    items = [t for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError(f"--{name} must list at least one value (got {text!r})")
    return _values(name, items)


def _widen(v):
    """A float32 (or float16) value as the float64 of its shortest decimal (float32 0.01 is
    0.01, not 0.009999999776): a grid given in single precision names the same points."""
    if isinstance(v, np.floating) and v.dtype.itemsize < 8 and np.isfinite(v):
        return float(str(v))
    return v


def _values(name, values):
    if isinstance(values, str):  # "a:b:n" or "v1,v2"
        return parse_values(name, values)
    if hasattr(values, "dtype"):  # numpy or JAX arrays: keep their element type for _widen
        values = list(np.atleast_1d(np.asarray(values))) if np.ndim(values) <= 1 else values
    arr = np.atleast_1d(np.asarray(values, dtype=object))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D list of numbers (got {values!r})")
    out = np.array([V.number(name, _widen(v), lo=0, lo_open=True) for v in arr], dtype=np.float64)
    if len({_fmt(v) for v in out}) != out.size:
        raise ValueError(f"{name} must not repeat a value (got {list(out)})")
    return out


def _same(a, b):
    """Whether two option values are the same setting (numbers compared as floats)."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str):
        return a == b
    try:
        return _fmt(a) == _fmt(b)
    except (TypeError, ValueError):
        return a == b


def _option_value(opt, value):
    if opt.kind == "int":
        return V.integer(opt.name, value, lo=0)
    if opt.kind == "flag":
        return bool(value)
    if opt.kind == "str":
        return str(value)
    return V.number(opt.name, value)


def default_memory_budget():
    """Half the memory available now [bytes] (4 GB where the system does not say)."""
    try:
        return 0.5 * os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 4e9


class Plan:
    """A validated sweep: the model, the grid and every setting (``settings`` is the
    manifest's comparable part)."""

    def __init__(self, model, gdot, annealing_values, *, seeds, seed, method, streamlines,
                 strain_max, dstrain, physical, options, curves):
        self.model = model
        self.annealing = model.annealing
        self.gdot = gdot
        self.values = annealing_values
        self.seeds, self.seed, self.method, self.streamlines = seeds, seed, method, streamlines
        self.dstrain, self.options, self.curves = dstrain, options, curves
        # every point's parameters, validated now (one line for a bad value)
        self.params = [[model.params(g, a, **physical) for a in annealing_values] for g in gdot]
        p0 = self.params[0][0]
        # default: every field that params() takes back as a keyword
        import inspect

        takes = set(list(inspect.signature(model.params).parameters)[2:])
        self.physical = (model.settings(p0) if model.settings is not None else
                         {f: float(getattr(p0, f)) for f in _fields(p0) if f in takes})
        model.check(p0, method, streamlines, options)
        # an option given at its default is the option not given: one store for both
        defaults = {o.name: o.default for o in model.options if o.default is not None}
        given = {k: v for k, v in options.items() if not (k in defaults and _same(v, defaults[k]))}
        options = {k: v for k, v in model.resolve(p0, method, given).items() if k not in model.recorded_options}
        # a recorded option runs as given (None: each process resolves its own default)
        self.options = dict(options, **{k: given[k] for k in model.recorded_options if k in given})
        if strain_max is None:
            self.strain_max = np.array([[round(model.default_strain_max(p), 9) for p in row] for row in self.params])
        else:
            self.strain_max = np.full((gdot.size, annealing_values.size), float(strain_max))
        self.strain_max_setting = strain_max
        from .._runtime import save_grid

        # the save-grid length that holds the widest window (one for the whole sweep)
        self.capacity = save_grid(self.strain_max.max(), dstrain, model.capacity)[0].shape[0]

    @property
    def settings(self):
        return dict(format=FORMAT, model=self.model.name, annealing=self.annealing, method=self.method,
                    streamlines=self.streamlines, seeds=self.seeds, seed=self.seed, dstrain=self.dstrain,
                    strain_max=self.strain_max_setting, curves=self.curves, physical=self.physical,
                    options={k: v for k, v in sorted(self.options.items())
                             if k not in self.model.recorded_options})



def _fields(module):
    import dataclasses

    return [f.name for f in dataclasses.fields(module)]


def make_plan(model, gdot, *, seeds=1, seed=0, method=None, streamlines=None, strain_max=None,
              dstrain=None, curves=False, **kw):
    """Validate a sweep's arguments (ValueError naming the bad one) into a :class:`Plan`."""
    m = get_model(model, kw)
    if m.annealing not in kw:
        raise ValueError(f"phase_diagram({m.name!r}, ...) needs the annealing values {m.annealing}=[...]")
    values = _values(m.annealing, kw.pop(m.annealing))
    gdot = _values("gdot", gdot)
    if gdot.size * values.size > MAX_POINTS:
        raise ValueError(f"a phase diagram holds at most {MAX_POINTS} points (gdot x {m.annealing}; got "
                         f"{gdot.size} x {values.size}); split it into several stores")
    seeds = V.integer("seeds", seeds, lo=1, hi=100_000)
    seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
    method = m.methods[0] if method is None else V.choice("method", method, m.methods)
    check_applies(m, kw, method=method, homogeneous=False)
    if "grid" in kw:  # the fluidity model's alias
        g = kw.pop("grid")
        if streamlines is not None and g is not None and int(g) != int(streamlines):
            raise ValueError(f"streamlines and its alias grid disagree ({streamlines} vs {g})")
        streamlines = g if streamlines is None else streamlines
    streamlines = V.integer("streamlines", m.streamlines[method] if streamlines is None else streamlines,
                            lo=1, hi=100_000)
    dstrain = V.number("dstrain", m.dstrain if dstrain is None else dstrain, lo=0, lo_open=True, hi=1.0)
    if strain_max is not None:
        strain_max = V.number("strain_max", strain_max, lo=0, lo_open=True)
    import inspect

    names = list(inspect.signature(m.params).parameters)[2:]  # eta, l0, ..., G, tau0
    physical = {k: kw.pop(k) for k in names if k in kw and kw[k] is not None}
    known = {o.name: o for o in m.options if o.name not in m.physical and o.name not in ("dstrain", "grid")}
    unknown = sorted(set(kw) - set(known))
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(unknown)} for model {m.name!r}; allowed: "
                         + ", ".join([m.annealing, "gdot", "seeds", "seed", "method", "streamlines",
                                      "strain_max", "dstrain", *names, *sorted(known)]))
    options = {k: _option_value(known[k], v) for k, v in kw.items() if v is not None}
    if strain_max is not None and strain_max / dstrain > 2_000_000:
        raise ValueError(f"strain_max/dstrain must be <= 2e6 saved points (got {strain_max / dstrain:.3g})")
    return Plan(m, gdot, values, seeds=seeds, seed=seed, method=method, streamlines=streamlines,
                strain_max=strain_max, dstrain=dstrain, physical=physical, options=options, curves=bool(curves))
