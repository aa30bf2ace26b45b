"""Phase diagrams: one call over (gdot values) x (annealing values) x (seeds), any model.

    ds = jaxyield.phase_diagram("fluidity", gdot=[1e-3, 1e-2], tw=[1e4, 1e8], seeds=4,
                                streamlines=100, store="out/pd")
    ds.S_max.mean("seed").plot()          # failed seeds are NaN: never averaged in

How it runs.  The (point, seed) members are flattened, ordered by a predicted cost (the
model's ``cost``: the strain window, for SGR ageing scaled by the thermal hops slow shear
brings) and cut into chunks of one fixed size, set
by a memory budget, so that every chunk reuses one compiled kernel.  A chunk is one
``jit`` of the model's kernel ``vmap``ped over its members.  With several local devices,
lockstep models (the fluidity solver) ``shard_map`` a chunk over a 1-D mesh of them;
member i of a chunk goes to device i mod D, so the devices get members of similar cost
and wait only for members like themselves.  Models whose members run one after another
whatever the batch (the EPM and SGR fast steppers) instead cut chunks of one device's
share, and each device (one thread each) takes the next chunk as soon as it is free, so
no device waits for a slower member on another.  With a ``dask.distributed`` client the
chunks become Dask tasks on its workers; without one everything runs in this process.

The store (``store=DIR``): ``DIR/manifest.json`` (model, every parameter and setting,
code version), created in one step, and ``DIR/chunks/*.npz``, one file per finished chunk
(observables per member, optionally curves), each written atomically (a temp file, then
a rename), in the calling process as chunks finish, and named and tagged by a digest of
the settings.  Plain numpy and JSON (no pickle: opening a store runs no code);
:func:`load` assembles it into an ``xarray.Dataset``.  A rerun with the same settings
skips the members already in the store (members are named by their gdot, annealing value
and seed index, so a rerun may also add points); other settings are refused, also when
two runs start on one new folder at once.  A kill loses at most the chunks in flight; an
unreadable chunk is skipped with a :class:`StoreWarning` and recomputed by a resume.

We keep chunk files rather than zarr: zarr would be one more dependency, a region write
into one shared array is not atomic against a kill, and member-keyed files let a rerun
with another chunk size or an extended grid reuse what is there.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
import warnings

import numpy as np

from . import _validate as V
from . import observables as obs
from .models import check_applies, get_model

__all__ = ["phase_diagram", "load", "parse_values", "run_chunk", "SweepStore", "StoreWarning", "crossover",
           "fit_crossover"]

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
        options = {k: v for k, v in model.resolve(p0, method, options).items()
                   if not (k in defaults and _same(v, defaults[k]))}
        self.options = options
        if strain_max is None:
            self.strain_max = np.array([[round(model.default_strain_max(p), 9) for p in row] for row in self.params])
        else:
            self.strain_max = np.full((gdot.size, annealing_values.size), float(strain_max))
        self.strain_max_setting = strain_max
        from ._runtime import save_grid

        # the save-grid length that holds the widest window (one for the whole sweep)
        self.capacity = save_grid(self.strain_max.max(), dstrain, model.capacity)[0].shape[0]

    @property
    def settings(self):
        return dict(format=FORMAT, model=self.model.name, annealing=self.annealing, method=self.method,
                    streamlines=self.streamlines, seeds=self.seeds, seed=self.seed, dstrain=self.dstrain,
                    strain_max=self.strain_max_setting, curves=self.curves, physical=self.physical,
                    options=dict(sorted(self.options.items())))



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


# --------------------------------------------------------------------------- the store

def _digest(keys):
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()[:20]


class StoreWarning(UserWarning):
    """A phase-diagram store holds a file that cannot be read (it is skipped)."""


def _read_json(path, what):
    """The JSON object in ``path`` (ValueError naming the file where it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            stored = json.loads(fh.read().decode())
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"{path}: unreadable {what} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                         "restore it or delete the folder") from None
    if not isinstance(stored, dict) or not isinstance(stored.get("settings"), dict):
        raise ValueError(f"{path}: not a jaxyield {what} (no settings)")
    return stored


class SweepStore:
    """A phase-diagram results folder: ``manifest.json`` and
    ``chunks/<kind>-<settings tag>-<members digest>.npz``.

    The manifest is created in one step (two processes starting at once on one folder:
    one creates it, the other compares against it), and opening a store with other
    settings raises ValueError naming the differences.  Chunk names and contents carry a
    tag of the settings, so a chunk is only ever read under the settings it was made
    with.  Processes with the same settings may share a store."""

    def __init__(self, directory, settings, *, create=True):
        from .checkpoint import _create_exclusive, _normal

        self.directory = str(directory)
        self.chunks = os.path.join(self.directory, "chunks")
        path = os.path.join(self.directory, "manifest.json")
        settings = _normal(settings)
        if not os.path.exists(path):
            if not create:
                raise ValueError(f"{self.directory} is not a phase-diagram store (no manifest.json)")
            from ._version import __version__
            from ._runtime import _source_hash

            _make_dirs(self.chunks)
            manifest = dict(settings=settings, jaxyield_version=__version__, code=_source_hash()[:12],
                            created=time.strftime("%Y-%m-%dT%H:%M:%S"))
            _create_exclusive(path, json.dumps(manifest, indent=1, sort_keys=True).encode())
        stored = _read_json(path, "phase-diagram manifest")
        old = stored["settings"]
        if old != settings:
            raise ValueError(f"store {self.directory} holds results made with other settings ({_diff(old, settings)}); "
                             "use another folder or delete it")
        self.manifest = stored
        self.tag = _digest([json.dumps(settings, sort_keys=True)])[:12]
        _make_dirs(self.chunks)

    @classmethod
    def open(cls, directory):
        path = os.path.join(str(directory), "manifest.json")
        if not os.path.isfile(path):
            raise ValueError(f"{directory} is not a phase-diagram store (no manifest.json)")
        return cls(directory, _read_json(path, "phase-diagram manifest")["settings"], create=False)

    def save(self, kind, arrays):
        """Write one chunk's records atomically; the name is the settings tag and a digest
        of its member keys."""
        from .checkpoint import _atomic_write

        name = f"{kind}-{self.tag}-{_digest(list(arrays['key']))}.npz"
        payload = {k: np.asarray(v) for k, v in arrays.items()}
        payload["settings_tag"] = np.asarray(self.tag)
        _atomic_write(os.path.join(self.chunks, name), lambda fh: np.savez(fh, **payload))

    def records(self, kind, set_aside=False):
        """All saved records of ``kind`` ("banded" or "homogeneous") merged: dict of arrays.
        A chunk that cannot be read is skipped with a :class:`StoreWarning` naming it (its
        members count as not run); set_aside=True also moves it to ``chunks/unreadable/``
        (a resume, which computes those members again)."""
        prefix = f"{kind}-{self.tag}-"
        files = sorted(f for f in os.listdir(self.chunks) if f.startswith(prefix) and f.endswith(".npz"))
        parts = []
        for f in files:
            path = os.path.join(self.chunks, f)
            try:
                part = _read_chunk(path, self.tag)
            except _Unreadable as e:
                again = "; its runs are computed again" if set_aside else "; a rerun of the sweep computes its runs again"
                warnings.warn(f"skipping unreadable chunk {path} ({e}){again}", StoreWarning, stacklevel=2)
                if set_aside:
                    bad = os.path.join(self.chunks, "unreadable")
                    os.makedirs(bad, exist_ok=True)
                    with contextlib.suppress(OSError):
                        os.replace(path, os.path.join(bad, f))
                continue
            parts.append(part)
        return _merge(parts)


class _Unreadable(Exception):
    pass


_RECORD_KEYS = ("key", "gdot", "annealing", "seed", "status")


def _read_chunk(path, tag):
    """The records of one chunk file (_Unreadable: truncated, not an npz, other settings or
    members of unequal length)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            part = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise _Unreadable(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'cannot be read'}") from None
    got = str(part.pop("settings_tag", ""))
    if got != tag:
        raise _Unreadable(f"made with other settings (tag {got or 'none'}, the store's {tag})")
    missing = [k for k in _RECORD_KEYS if k not in part]
    if missing:
        raise _Unreadable(f"no {', '.join(missing)} records")
    n = len(part["key"])
    if any(np.ndim(v) == 0 or len(v) != n for v in part.values()):
        raise _Unreadable("records of unequal length")
    return part


def _make_dirs(path):
    """os.makedirs, with a one-line ValueError where the path cannot be a folder."""
    try:
        os.makedirs(path, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"cannot create the results folder {path}: a file is in the way") from None
    except PermissionError:
        raise ValueError(f"cannot create the results folder {path}: permission denied") from None
    except OSError as e:
        raise ValueError(f"cannot create the results folder {path}: {e.strerror or e}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"results folder {path} is not writable")


def _diff(old, new):
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<missing>"), new.get(k, "<missing>")
        if a != b:
            if isinstance(a, dict) and isinstance(b, dict):
                out.append(_diff(a, b))
            else:
                out.append(f"{k}: stored {a!r}, now {b!r}")
    return "; ".join(out)


def _merge(parts):
    """Concatenate record dicts along members; curves of different lengths are NaN-padded."""
    if not parts:
        return {}
    out = {}
    # an observable added since a chunk was written (drop_in_one_save) is NaN there
    keys = list(parts[0]) + sorted(set().union(*parts) - set(parts[0]))
    for k in keys:
        if not all(k in p for p in parts):
            if k not in OBSERVABLES:
                raise ValueError(f"phase-diagram store: chunk records disagree on {k!r}")
            arrs = [p[k] if k in p else np.full(len(p["key"]), np.nan) for p in parts]
            out[k] = np.concatenate(arrs)
            continue
        arrs = [p[k] for p in parts]
        if arrs[0].ndim == 2:
            t = max(a.shape[1] for a in arrs)
            arrs = [np.pad(a, ((0, 0), (0, t - a.shape[1])), constant_values=np.nan) for a in arrs]
        out[k] = np.concatenate(arrs)
    return out


# --------------------------------------------------------------------------- chunks

def _devices(n=None):
    import jax

    devs = jax.local_devices()
    return devs if n is None else devs[:n]


def _batched(model, spec, n_dev):
    """The banded kernel vmapped over members, shard_mapped over ``n_dev`` devices."""
    import jax

    method, n, opts = spec["method"], spec["streamlines"], spec["options"]
    fn = jax.vmap(lambda p, k, s: model.solve(p, k, s, method=method, streamlines=n, **opts))
    if n_dev > 1:
        from jax.sharding import PartitionSpec as P

        mesh = jax.make_mesh((n_dev,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,),
                             devices=_devices(n_dev))
        # check_vma=False: diffrax's loops carry values the varying-axis check rejects
        fn = jax.shard_map(fn, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"), check_vma=False)
    return fn


def run_chunk(spec):
    """Run one chunk of a sweep and return its records (a dict of numpy arrays).  ``spec``
    is plain data (a Dask task's whole input): model, kind ("banded"/"homogeneous"),
    settings and the members [(gdot, annealing value, seed index, strain_max), ...]."""
    import jax

    from ._runtime import enable_compilation_cache

    if spec.get("cache_dir"):
        enable_compilation_cache(spec["cache_dir"])
    model = get_model(spec["model"])
    members = [tuple(m) for m in spec["members"]]
    n_real = len(members)
    homogeneous = spec["kind"] == "homogeneous"
    n_dev = 1 if homogeneous else min(spec.get("devices") or len(jax.local_devices()), len(jax.local_devices()))
    device = spec.get("device")  # one local device (its index) for the whole chunk, else the default
    if device is not None:
        n_dev = 1
        with jax.default_device(jax.local_devices()[device]):
            return _run_chunk(spec, model, members, n_real, homogeneous, n_dev, device)
    return _run_chunk(spec, model, members, n_real, homogeneous, n_dev, None)


def _run_chunk(spec, model, members, n_real, homogeneous, n_dev, device):
    import jax
    import jax.numpy as jnp

    from ._runtime import compiled, save_grid, x64
    from .results import Curves

    size = -(-max(spec["size"], n_real) // n_dev) * n_dev
    members = members + [members[-1]] * (size - n_real)  # padding: results dropped
    t0 = time.perf_counter()
    with x64():
        ps = [model.params(g, a, **spec["physical"]) for g, a, _, _ in members]
        params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
        grids = [save_grid(sm, spec["dstrain"], spec["capacity"]) for *_, sm in members]
        strain = np.stack([g for g, _ in grids])
        t_real = [t for _, t in grids]
        out = lambda leaves: Curves(*leaves)
        if homogeneous:
            hopt = model.homogeneous_options(max(sm for *_, sm in members))
            fn = jax.vmap(lambda p, s: model.solve_homogeneous(p, s, **hopt))
            exe, comp = compiled("sweep-hom-" + model.name, tuple(sorted(hopt.items())), fn, params, strain, out=out)
            curves = exe(params, strain)
        else:
            base = np.asarray(jax.random.split(jax.random.PRNGKey(spec["seed"]), spec["seeds"]))
            keys = jnp.asarray(base[[s for _, _, s, _ in members]])
            fn = _batched(model, spec, n_dev)
            static = (spec["method"], spec["streamlines"], tuple(sorted(spec["options"].items())), n_dev)
            if device is not None:  # committed to that device, so the executable is compiled for it
                dev = jax.local_devices()[device]
                params, keys, strain = jax.device_put((params, keys, jnp.asarray(strain)), dev)
                static = static + (("device", device),)
            exe, comp = compiled("sweep-" + model.name, static, fn, params, keys, strain,
                                 out=out if n_dev == 1 else None,
                                 compiler_options=model.compiler_options(spec["method"]))
            curves = exe(params, keys, strain)
        curves = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(curves))
        steady = [model.steady(q) for q in ps[:n_real]] if homogeneous and model.steady else None
    wall = time.perf_counter() - t0
    return _records(model, spec, members[:n_real], curves, t_real, wall, comp, steady)


def _records(model, spec, members, curves, t_real, wall, comp, steady=None):
    """Per-member observables (numpy, on the member's own window) and status; ``steady``
    (one float a member): the exact long-time stresses of deterministic curves."""
    from .results import Status, window_status

    n = len(members)
    rec = {k: np.empty(n) for k in OBSERVABLES}
    status = np.asarray(curves.status[:n], np.int32).copy()
    t_max = max(t_real[:n])
    if spec.get("curves"):
        rec["strain"] = np.full((n, t_max), np.nan)
        rec["stress"] = np.full((n, t_max), np.nan)
        rec["banding"] = np.full((n, t_max), np.nan)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for i in range(n):
            t = t_real[i]
            strain, stress, band = curves.strain[i, :t], curves.stress[i, :t], curves.banding[i, :t]
            o = obs.summarize(strain, stress, band, model.tail, None if steady is None else steady[i])
            for k in OBSERVABLES:
                rec[k][i] = float(o[k])
            if status[i] == Status.OK and not all(np.isfinite(rec[k][i]) for k in OBSERVABLES):
                status[i] = Status.NONFINITE
            status[i] = window_status(status[i:i + 1], strain, stress[None], model.tail)[0]
            if spec.get("curves"):
                rec["strain"][i, :t], rec["stress"][i, :t], rec["banding"][i, :t] = strain, stress, band
    g, a, s, sm = (np.array(c) for c in zip(*members))
    rec.update(gdot=g.astype(float), annealing=a.astype(float), seed=s.astype(np.int64),
               strain_max=sm.astype(float), status=status, n_steps=np.asarray(curves.n_steps[:n], np.int64),
               key=np.array([_key(x, y, z) for x, y, z, _ in members]),
               wall_s=np.full(n, wall / n), compile_s=np.full(n, comp / n))
    return rec


# --------------------------------------------------------------------------- the sweep

def _chunks(order, size):
    return [order[i:i + size] for i in range(0, len(order), size)]


def _progress_bar(total, enabled, desc):
    if enabled is None:
        enabled = _interactive()
    if not enabled:
        return None
    try:
        import ipywidgets  # noqa: F401

        from tqdm.auto import tqdm
    except ImportError:
        from tqdm import tqdm
    return tqdm(total=total, unit="point", desc=desc, file=sys.stderr, smoothing=0.1,
                bar_format="{l_bar}{bar}| {n:.1f}/{total} points [{elapsed}<{remaining}, {rate_fmt}]{postfix}")


def _interactive():
    if "ipykernel" in sys.modules:
        return True
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _address(client):
    try:
        return str(client.scheduler.address)
    except AttributeError:  # pragma: no cover - another client layout
        return "dask"


def _client(client, workers):
    """(client, owned cluster or None) from a Client, a scheduler address, or a worker count."""
    if client is None and workers is None:
        return None, None
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - the optional extra
        raise ValueError("client/workers need dask[distributed]: pip install 'jaxyield[dask]'") from None
    if client is not None and workers is not None:
        raise ValueError("give either client (a scheduler) or workers (a local cluster), not both")
    if isinstance(client, str):
        return Client(client, set_as_default=False), None
    if client is not None:
        return client, None
    workers = V.integer("workers", workers, lo=1, hi=1024)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    return Client(cluster, set_as_default=False), cluster


def phase_diagram(model, gdot, *, seeds=1, seed=0, method=None, streamlines=None, strain_max=None,
                  dstrain=None, store=None, memory_budget=None, chunk_size=None, client=None,
                  workers=None, devices=None, progress=None, order="cost", curves=False,
                  banded=True, pairs=None, **kw):
    """Run ``model`` over every (gdot, annealing value, seed) and return an ``xarray.Dataset``.

    gdot: imposed mean shear rates [1/tau0] (a list, or a string "a:b:n" of n log-spaced
    values or "v1,v2,..."); the annealing values, given the same way, are passed by the
    model's name for them (``tw=[...]`` for the fluidity model, ``ltilde=[...]`` for the
    EPM); seeds: realisations per point (seed index k uses the k-th of
    ``jax.random.split(PRNGKey(seed), seeds)``, as :func:`jaxyield.run` does, so a point
    here equals ``run(model, g, a, seeds=seeds, seed=seed)``); other keywords: the model's
    physical parameters (``eta``, ``l0``, ...) and solver options, shared by every point.
    strain_max: one window for all points (default: the model's per point).

    store: a folder to keep results in as chunks finish (resumable, see module doc).
    memory_budget [bytes] (default half the available memory) and chunk_size (members a
    chunk, rounded up to a multiple of the devices) set the chunks; devices: how many
    local devices to use (default all); client: a ``dask.distributed.Client`` or scheduler
    address, or workers=K for a local cluster of K processes; progress: a tqdm bar
    (default: on in a terminal or Jupyter); order: "cost" (group members of similar
    predicted cost) or "grid" (as given); curves: keep every curve in the Dataset;
    banded=False: the homogeneous curves only (deterministic, cheap: e.g. a finer grid for
    the overshoot contours); pairs: run only these (gdot, annealing value) cells of the
    grid, all in the same chunks (e.g. a panel whose annealing changes with gdot); the
    others stay "not run" (status -1, NaN).

    Dataset: dims (gdot, <annealing>, seed); the observables, ``status`` and ``n_steps``
    per member (observables NaN where status is not OK), ``n_failed`` per point, the
    homogeneous curve's observables per point (``overshoot_hom`` ...), parameters,
    settings and code version in ``attrs`` (with ``wall_s`` and ``compile_s``: seconds,
    the second the tracing and compiling inside the first)."""
    from ._runtime import x64

    with x64():
        plan = make_plan(model, gdot, seeds=seeds, seed=seed, method=method, streamlines=streamlines,
                         strain_max=strain_max, dstrain=dstrain, curves=curves, **kw)
    V.choice("order", order, ("cost", "grid"))
    budget = default_memory_budget() if memory_budget is None else V.number("memory_budget", memory_budget, lo=0, lo_open=True)
    if chunk_size is not None:
        chunk_size = V.integer("chunk_size", chunk_size, lo=1)
    if devices is not None:
        devices = V.integer("devices", devices, lo=1, hi=len(_devices()))
    cells = _cells(plan, pairs)
    st = SweepStore(store, plan.settings) if store is not None else None
    cl, cluster = _client(client, workers)
    t0 = time.perf_counter()
    try:
        counts = _execute(plan, st, budget, chunk_size, cl, devices, progress, order, bool(banded), cells)
    finally:
        if cluster is not None:
            cl.close()
            cluster.close()
    ds = _dataset(plan, counts.pop("records"), counts.pop("hom_records"), st)
    ds.attrs.update(wall_s=time.perf_counter() - t0, **counts)
    return ds


def _run_on_devices(specs, n_dev, finished):
    """Run the chunks ``specs`` one a local device, in order, each device taking the next
    as soon as it is free (one thread a device; XLA releases the GIL while it computes);
    finished(records) is called in this thread as chunks complete.  Ctrl-C: no new chunk
    starts, those running finish and are passed to ``finished``, then KeyboardInterrupt
    (a second Ctrl-C stops at once).  An error in a chunk stops the others the same way
    and is raised."""
    import queue
    import threading

    todo, done = queue.SimpleQueue(), queue.SimpleQueue()
    for spec in specs:
        todo.put(spec)
    stop = threading.Event()

    def worker(d):
        try:
            while not stop.is_set():
                try:
                    spec = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    done.put((None, run_chunk(dict(spec, device=d))))
                except BaseException as e:  # handed to the calling thread
                    done.put((e, None))
                    return
        finally:
            done.put(None)  # this device is done

    threads = [threading.Thread(target=worker, args=(d,), daemon=True, name=f"jaxyield-device-{d}")
               for d in range(n_dev)]
    for t in threads:
        t.start()
    error, left = None, n_dev

    def drain(block):
        nonlocal error, left
        while left:
            try:  # a timeout, so that Ctrl-C is seen
                msg = done.get(timeout=0.2) if block else done.get_nowait()
            except queue.Empty:
                if block:
                    continue
                return
            if msg is None:
                left -= 1
            elif msg[0] is not None:
                stop.set()
                error = error or msg[0]
            else:
                finished(msg[1])

    try:
        drain(block=True)
    except KeyboardInterrupt as e:
        stop.set()
        print("Ctrl-C: stopping after the chunks running now (press again to stop now)", file=sys.stderr, flush=True)
        for t in threads:
            t.join()
        drain(block=False)
        raise e
    finally:
        stop.set()  # whatever went wrong here: no new chunks
    if error is not None:
        raise error


def _spec(plan, kind, members, size, n_dev):
    import jax

    return dict(model=plan.model.name, kind=kind, method=plan.method, streamlines=plan.streamlines,
                options=plan.options, physical=plan.physical, dstrain=plan.dstrain, capacity=plan.capacity,
                seed=plan.seed, seeds=plan.seeds, curves=plan.curves, size=size, devices=n_dev,
                members=[(float(g), float(a), int(s), float(sm)) for g, a, s, sm in members],
                cache_dir=jax.config.jax_compilation_cache_dir or None)


def chunk_size_for(plan, budget, n_dev, chunk_size=None):
    """Members a chunk: ``chunk_size``, else as many as the memory budget allows (state
    paid once per device included), at most a point's seeds a device for lockstep models
    (similar members share a lockstep batch) and one a device otherwise; a multiple of
    the devices."""
    per, fixed = plan.model.member_bytes(plan.method, plan.streamlines, plan.options, plan.capacity)
    fit = int((budget - n_dev * fixed) // max(per, 1))
    if fit < 1:
        raise ValueError(f"memory_budget {budget:.3g} bytes is too small for one run of this size "
                         f"(needs {per + fixed:.3g} bytes)")
    if chunk_size is None:
        chunk_size = n_dev * (plan.seeds if plan.model.lockstep(plan.method) else 1)
    size = min(chunk_size, fit)
    return max(n_dev, (size // n_dev) * n_dev) if fit >= n_dev else size


def _cells(plan, pairs):
    """The (i, j) grid cells to run: all, or those of ``pairs`` (ValueError for a pair that
    is not a cell of the grid)."""
    every = [(i, j) for i in range(plan.gdot.size) for j in range(plan.values.size)]
    if pairs is None:
        return every
    gi = {_fmt(g): i for i, g in enumerate(plan.gdot)}
    ai = {_fmt(a): j for j, a in enumerate(plan.values)}
    try:
        pairs = [(float(g), float(a)) for g, a in pairs]
    except (TypeError, ValueError):
        raise ValueError(f"pairs must be (gdot, {plan.annealing}) number pairs") from None
    out = []
    for g, a in pairs:
        i, j = gi.get(_fmt(g)), ai.get(_fmt(a))
        if i is None or j is None:
            raise ValueError(f"pairs: ({g:g}, {a:g}) is not a cell of the grid (gdot and {plan.annealing} "
                             "must list both values)")
        if (i, j) not in out:
            out.append((i, j))
    if not out:
        raise ValueError("pairs must hold at least one (gdot, annealing) pair")
    return sorted(out)


def _execute(plan, st, budget, chunk_size, client, devices, progress, order, banded, points):
    """Run what the store lacks of the grid cells ``points`` (:func:`_cells`); returns
    counts and all records."""
    gl, al = plan.gdot, plan.values
    n_dev = devices or len(_devices())
    size = chunk_size_for(plan, budget, n_dev, chunk_size)  # refuses a budget too small, first
    # homogeneous curves first: deterministic, cheap, one call
    have_h = st.records("homogeneous", set_aside=True) if st is not None else {}
    done_h = set(have_h.get("key", []))
    todo_h = [(gl[i], al[j], 0, plan.strain_max[i, j]) for i, j in points
              if _key(gl[i], al[j], 0) not in done_h]
    if todo_h:
        # padded to a power of two: a resumed or extended sweep reuses the compiled solve
        size_h = 1 << (len(todo_h) - 1).bit_length()
        rec = run_chunk(_spec(plan, "homogeneous", todo_h, size_h, 1))
        if st is not None:
            st.save("homogeneous", rec)
        have_h = _merge([have_h, rec]) if have_h else rec

    have = st.records("banded", set_aside=True) if st is not None else {}
    done = set(have.get("key", []))
    todo = []
    for i, j in points:
        g, a = gl[i], al[j]
        cost = plan.model.cost(plan.params[i][j], plan.strain_max[i, j])
        for s in range(plan.seeds if banded else 0):
            if _key(g, a, s) not in done:
                todo.append((cost, (g, a, s, plan.strain_max[i, j])))
    if order == "cost":  # most expensive first, so the cheap tail fills idle workers
        todo.sort(key=lambda c: -c[0])
    # several local devices and runs that do not go in lockstep: chunks of one device's
    # share, each device taking the next as soon as it is free (shard_mapped chunks would
    # make each device wait for the slowest member of its chunk on the others)
    pool = client is None and n_dev > 1 and not plan.model.lockstep(plan.method)
    per = max(1, size // n_dev) if pool else size
    chunks = _chunks([m for _, m in todo], per)
    specs = [_spec(plan, "banded", c, per, 1 if pool else n_dev) for c in chunks]
    n_points = len(points)
    bar = _progress_bar(n_points, progress if banded else False, f"{plan.model.name} phase diagram")
    if bar is not None:
        bar.update((plan.seeds * n_points - len(todo)) / plan.seeds)
    new = []

    def finished(rec):
        if st is not None:
            st.save("banded", rec)
        new.append(rec)
        if bar is not None:
            bar.update(len(rec["key"]) / plan.seeds)

    from .checkpoint import deferred_interrupt

    try:
        if pool:
            _run_on_devices(specs, n_dev, finished)
        elif client is None:
            for spec in specs:
                with deferred_interrupt(None):  # Ctrl-C: this chunk is finished and saved first
                    finished(run_chunk(spec))
        else:
            from dask.distributed import as_completed

            futures = client.map(run_chunk, specs, pure=False)
            for fut in as_completed(futures, loop=client.loop):
                finished(fut.result())
    finally:
        if bar is not None:
            bar.close()
    records = _merge(([have] if have else []) + new)
    compile_s = float(sum(np.sum(r["compile_s"]) for r in new) + (np.sum(rec["compile_s"]) if todo_h else 0.0))
    return dict(records=records, compile_s=compile_s, hom_records=have_h, n_computed=int(len(todo)), n_reused=int(plan.seeds * n_points * banded - len(todo)),
                n_chunks=len(specs), chunk_size=size, devices=n_dev,
                scheduler="in-process" if client is None else _address(client))


# --------------------------------------------------------------------------- assembly

def _dataset(plan, rec, hom, st):
    """The records of the plan's grid as an xarray.Dataset."""
    import xarray as xr

    from ._version import __version__
    from .results import Status

    G, A, K = plan.gdot.size, plan.values.size, plan.seeds
    ann = plan.annealing
    gi = {_fmt(g): i for i, g in enumerate(plan.gdot)}
    ai = {_fmt(a): j for j, a in enumerate(plan.values)}
    data = {k: np.full((G, A, K), np.nan) for k in OBSERVABLES}
    status = np.full((G, A, K), -1, np.int32)
    steps = np.zeros((G, A, K), np.int64)
    wall = np.zeros((G, A, K))
    idx = _index(rec, gi, ai, K)
    with_curves = plan.curves and "stress" in rec
    if with_curves:
        T = rec["stress"].shape[1]
        curves = {k: np.full((G, A, K, T), np.nan) for k in ("stress", "banding")}
        strain_c = np.full((G, A, T), np.nan)
    for r, (i, j, s) in idx:
        status[i, j, s] = rec["status"][r]
        steps[i, j, s] = rec["n_steps"][r]
        wall[i, j, s] = rec["wall_s"][r]
        if rec["status"][r] in (Status.OK, Status.WINDOW):  # failed members stay NaN: never averaged in
            for k in OBSERVABLES:
                # a store written before the observable existed: NaN; an unresolved peak:
                # NaN for what is read at it
                if k in rec and (rec["status"][r] == Status.OK or k not in obs.PEAK_OBSERVABLES):
                    data[k][i, j, s] = rec[k][r]
        if with_curves:
            curves["stress"][i, j, s] = rec["stress"][r]
            curves["banding"][i, j, s] = rec["banding"][r]
            strain_c[i, j] = rec["strain"][r]
    dims = ("gdot", ann, "seed")
    vars_ = {k: (dims, data[k], dict(units=UNITS[k], long_name=LONG_NAMES[k])) for k in OBSERVABLES}
    vars_["status"] = (dims, status, dict(long_name="status code (-1: not run)",
                                          flag_values=[int(s) for s in Status],
                                          flag_meanings=" ".join(s.name for s in Status)))
    vars_["n_steps"] = (dims, steps, dict(long_name="stepper steps"))
    vars_["wall_s"] = (dims, wall, dict(units="s", long_name="wall time of the member's chunk share"))
    vars_["n_failed"] = (("gdot", ann), (status > Status.OK).sum(-1).astype(np.int64),
                         dict(long_name="seeds that ran and did not finish OK"))
    vars_["n_done"] = (("gdot", ann), (status >= Status.OK).sum(-1).astype(np.int64),
                       dict(long_name="seeds run (OK or failed)"))
    vars_["strain_max"] = (("gdot", ann), plan.strain_max, dict(long_name="strain window"))
    hdata = {k: np.full((G, A), np.nan) for k in OBSERVABLES if k != "B_max"}
    hstat = np.full((G, A), -1, np.int32)
    for r, (i, j, _) in _index(hom, gi, ai, 1):
        hstat[i, j] = hom["status"][r]
        if hom["status"][r] in (Status.OK, Status.WINDOW):
            for k in hdata:
                if k in hom and (hom["status"][r] == Status.OK or k not in obs.PEAK_OBSERVABLES):
                    hdata[k][i, j] = hom[k][r]
    for k, v in hdata.items():
        vars_[k + "_hom"] = (("gdot", ann), v, dict(units=UNITS[k], long_name=LONG_NAMES[k] + ", homogeneous flow"))
    vars_["status_hom"] = (("gdot", ann), hstat, dict(long_name="status of the homogeneous run"))
    if plan.curves and "stress" in hom:
        T = hom["stress"].shape[1]
        hs, hg = np.full((G, A, T), np.nan), np.full((G, A, T), np.nan)
        for r, (i, j, _) in _index(hom, gi, ai, 1):
            hs[i, j], hg[i, j] = hom["stress"][r], hom["strain"][r]
        vars_["stress_hom"] = (("gdot", ann, "step_hom"), hs, dict(units="G", long_name="Sigma, homogeneous flow"))
        vars_["strain_hom"] = (("gdot", ann, "step_hom"), hg, dict(long_name="mean strain of stress_hom"))
    coords = {"gdot": ("gdot", plan.gdot, dict(units="1/tau0", long_name="imposed mean shear rate")),
              ann: (ann, plan.values, dict(units=plan.model.annealing_units, long_name=plan.model.annealing_help)),
              "seed": ("seed", np.arange(K))}
    if with_curves:
        vars_["stress"] = (dims + ("step",), curves["stress"], dict(units="G", long_name="total shear stress Sigma"))
        vars_["banding"] = (dims + ("step",), curves["banding"], dict(long_name="degree of banding B"))
        vars_["strain"] = (("gdot", ann, "step"), strain_c, dict(long_name="mean strain gdot*t"))
    s = plan.settings
    attrs = dict(model=plan.model.name, annealing=ann, method=plan.method, streamlines=plan.streamlines,
                 seeds=K, seed=plan.seed, dstrain=plan.dstrain, tail=plan.model.tail,
                 banding_measure=plan.model.banding_name,
                 strain_max_setting="model default per point" if s["strain_max"] is None else s["strain_max"],
                 jaxyield_version=__version__, settings=json.dumps(s, sort_keys=True),
                 **plan.physical, **{f"option_{k}": v for k, v in plan.options.items()})
    if st is not None:
        attrs.update(store=os.path.abspath(st.directory), code=st.manifest.get("code", ""))
    return xr.Dataset(vars_, coords=coords, attrs=attrs)


def _index(rec, gi, ai, K):
    """(record row, (i, j, seed)) for the records that belong to the grid."""
    out = []
    for r in range(len(rec.get("key", []))):
        i, j = gi.get(_fmt(rec["gdot"][r])), ai.get(_fmt(rec["annealing"][r]))
        s = int(rec["seed"][r])
        if i is not None and j is not None and s < K:
            out.append((r, (i, j, s)))
    return out


def load(directory):
    """The ``xarray.Dataset`` of a phase-diagram store (plain files: nothing is executed),
    over every point it holds."""
    st = SweepStore.open(directory)
    s = st.manifest["settings"]
    rec, hom = st.records("banded"), st.records("homogeneous")
    if not hom:
        raise ValueError(f"store {directory} holds no finished results yet")
    model = get_model(s["model"])
    gdot = np.unique(np.concatenate([hom["gdot"], rec.get("gdot", np.empty(0))]))
    values = np.unique(np.concatenate([hom["annealing"], rec.get("annealing", np.empty(0))]))
    from ._runtime import x64

    with x64():
        plan = make_plan(model, gdot, seeds=s["seeds"], seed=s["seed"], method=s["method"],
                         streamlines=s["streamlines"], strain_max=s["strain_max"], dstrain=s["dstrain"],
                         curves=s["curves"], **{model.annealing: values}, **s["physical"], **s["options"])
    # the windows as run (a default window per point)
    hk = {_key(g, a): sm for g, a, sm in zip(hom["gdot"], hom["annealing"], hom["strain_max"])}
    plan.strain_max = np.array([[hk.get(_key(g, a), np.nan) for a in values] for g in gdot])
    ds = _dataset(plan, rec, hom, st)
    ds.attrs.update(n_computed=0, n_reused=int(len(rec.get("key", []))))
    return ds


# --------------------------------------------------------------------------- analysis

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
