"""Shared run plumbing: float64 scoping, the compile caches, save grids.

float64.  Importing jaxyield changes no JAX setting.  The high-level entry points
(``run_fluidity``, ``run_epm``, ``jaxyield.run``, the CLI) compute inside
``jax.enable_x64(True)`` whatever the user's global setting; the kernels (``solve_*``),
which a user traces inside their own ``jit``/``vmap``/``grad``, refuse with a ValueError
when float64 is off, because tau spans 1 ... 1e12 and float32 loses the ageing term.

Compilation.  :func:`compiled` keeps one executable per static configuration and
argument shapes in memory, so a second call with new parameter values does not
recompile.  :func:`enable_compilation_cache` turns on JAX's persistent cache on disk
(the CLI and scripts do), so a new process reuses the executables of an earlier one.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

_COMPILED: dict = {}
_COMPILING = threading.RLock()  # tracing flips process-wide settings (_errors_as_nan): one thread at a time


def x64():
    """Context in which JAX computes in float64 (whatever the global setting)."""
    return jax.enable_x64(True)


def require_x64(what="jaxyield kernels"):
    """ValueError unless float64 is on (globally or in a ``jax.enable_x64(True)`` block)."""
    if not jax.config.jax_enable_x64:
        raise ValueError(
            f"{what} compute in float64 (tau spans 1..1e12; float32 loses the ageing term): "
            "call inside `with jax.enable_x64(True):` or set jax_enable_x64 "
            "(run_fluidity, run_epm, jaxyield.run and the CLI do this themselves)")


def compiled(kind, static, fn, *args, out=None, compiler_options=None):
    """Compile ``fn`` once per static configuration and argument shapes; later calls
    with new parameter values reuse it.  Returns (callable, seconds spent tracing,
    lowering and compiling; 0.0 when it came from memory).

    out: a callable rebuilding ``fn``'s result from the tuple of its array leaves (e.g.
    ``lambda leaves: Curves(*leaves)``).  With it, and with the persistent cache on
    (:func:`enable_compilation_cache`), the traced program is also stored on disk with
    ``jax.export``, so a new process skips tracing (seconds for the diffrax solvers) as
    well as compiling.  compiler_options: XLA options for this executable only (see
    jaxyield.epm)."""
    key = _key(kind, static, args)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    with _COMPILING:
        if key in _COMPILED:  # compiled by another thread meanwhile
            return _COMPILED[key], 0.0
        return _compile(key, fn, args, out, compiler_options)


def _compile(key, fn, args, out, compiler_options):
    leaves, treedef = jax.tree_util.tree_flatten(args)
    t = time.perf_counter()
    with _errors_as_nan():
        path = _export_path(key, compiler_options) if out is not None else None
        if path is None:
            exe = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
        else:
            flat = lambda *xs: tuple(jax.tree_util.tree_leaves(fn(*jax.tree_util.tree_unflatten(treedef, xs))))
            exported = _load_exported(path)
            if exported is None:
                try:
                    exported = jax.export.export(jax.jit(flat))(*leaves)
                except (NotImplementedError, ValueError):
                    # a host callback or a custom call (jaxyield._native, whose target a new
                    # process registers only when it traces): no disk copy of the trace
                    exported = None
                else:
                    _store_exported(path, exported)  # best effort: a failure only costs a retrace
            if exported is None:
                exe = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
            else:
                inner = jax.jit(exported.call, compiler_options=compiler_options).lower(*leaves).compile()
                exe = lambda *a: out(inner(*jax.tree_util.tree_leaves(a)))
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t


def _key(kind, static, args):
    leaves, treedef = jax.tree_util.tree_flatten(args)  # the treedef holds static fields
    shapes = tuple((jnp.shape(a), jnp.result_type(a)) for a in leaves)
    return (kind, static, treedef, shapes, bool(jax.config.jax_enable_x64))


def compiled_together(*specs):
    """:func:`compiled` for several (kind, static, fn, args[, compiler_options]) at once:
    each is traced in this thread while the previous one's XLA compilation runs in a
    worker thread (XLA releases the GIL), so the compilations overlap each other and the
    tracing.  Returns [(callable, seconds until it was ready; 0.0 from memory), ...] in
    order."""
    from concurrent.futures import ThreadPoolExecutor

    t0 = time.perf_counter()
    out, jobs = [None] * len(specs), []
    with ThreadPoolExecutor(max_workers=len(specs)) as pool:
        for i, (kind, static, fn, args, *opts) in enumerate(specs):
            key = _key(kind, static, args)
            if key in _COMPILED:
                out[i] = (_COMPILED[key], 0.0)
                continue
            with _errors_as_nan():  # tracing only: the setting is process-wide, so never in two threads
                lowered = jax.jit(fn, compiler_options=opts[0] if opts else None).lower(*args)
            jobs.append((i, key, pool.submit(lambda lw: (lw.compile(), time.perf_counter() - t0), lowered)))
        for i, key, fut in jobs:
            exe, dt = fut.result()
            _COMPILED[key] = exe
            out[i] = (exe, dt)
    return out


@contextlib.contextmanager
def _errors_as_nan():
    """Compile equinox's runtime checks (eqx.error_if inside diffrax, optimistix and
    lineax) as NaN results instead of host callbacks that raise: JAX neither stores an
    executable with a host callback in its persistent cache nor exports it.  A check
    that fires then surfaces as a non-finite value, i.e. status NONFINITE, which every
    run reports anyway.  Scoped to our own traces; the library's setting is restored."""
    try:
        import equinox._errors as errors
    except ImportError:  # pragma: no cover - another equinox layout: just no caching
        yield
        return
    old = getattr(errors, "EQX_ON_ERROR", None)
    if old != "raise":
        yield
        return
    errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        errors.EQX_ON_ERROR = old


def _source_hash():
    """Hash of jaxyield's own source files: an exported program is valid only for them."""
    import hashlib

    h = hashlib.sha256()
    folder = os.path.dirname(os.path.abspath(__file__))
    files = []
    for root, dirs, names in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        files += [os.path.join(root, n) for n in names if n.endswith(".py")]
    for path in sorted(files):
        with open(path, "rb") as fh:
            h.update(os.path.relpath(path, folder).encode() + fh.read())
    return h.hexdigest()


def _export_path(key, compiler_options):
    """File for the exported program of ``key`` in the persistent cache (None if off)."""
    import hashlib

    folder = jax.config.jax_compilation_cache_dir
    if not folder:
        return None
    text = repr((key, sorted((compiler_options or {}).items()), jax.__version__, _source_hash()))
    name = f"{key[0]}-{hashlib.sha256(text.encode()).hexdigest()[:32]}.jaxexport"
    return os.path.join(folder, "jaxyield-exports", name)


def _load_exported(path):
    if not os.path.isfile(path):
        return None
    try:
        with open(path, "rb") as fh:
            return jax.export.deserialize(bytearray(fh.read()))
    except Exception:  # a truncated or stale file: trace again (and overwrite it)
        return None


def _store_exported(path, exported):
    tmp = f"{path}.{os.getpid()}.part"
    try:
        blob = exported.serialize()
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, path)  # atomic: a reader sees the whole file or none
    except Exception as e:  # no flatbuffers, a full disk, ...: run without the disk copy
        import warnings

        warnings.warn(f"jaxyield: traced program not cached on disk ({type(e).__name__}: {e})", stacklevel=3)
        if os.path.exists(tmp):
            os.remove(tmp)


def use_host_devices(n=None):
    """Split the CPU into ``n`` JAX devices (default: one a core) so that a sweep runs its
    chunks' members on all cores (:func:`jaxyield.phase_diagram` shards over local devices).
    Must run before JAX starts its backend (the first computation); afterwards, or where
    XLA_FLAGS already sets a device count, it changes nothing.  Returns the device count
    asked for, or None if it could not act."""
    try:
        from jax._src import xla_bridge

        started = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # pragma: no cover - another jax layout
        started = True
    flags = os.environ.get("XLA_FLAGS", "")
    if started or "xla_force_host_platform_device_count" in flags:
        return None
    n = int(n or os.cpu_count() or 1)
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return n


def default_cache_dir():
    """$JAXYIELD_CACHE_DIR, else $XDG_CACHE_HOME/jaxyield/xla, else ~/.cache/jaxyield/xla."""
    env = os.environ.get("JAXYIELD_CACHE_DIR")
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxyield", "xla")


def enable_compilation_cache(path=None):
    """Turn on JAX's persistent compilation cache in folder ``path`` (default:
    :func:`default_cache_dir`); executables compiled in one process are then loaded, not
    recompiled, by the next.  A process-wide JAX setting, so the library never calls it on
    import: the CLI and the scripts do.  Delete the folder to clear it.  Returns the path."""
    path = os.path.abspath(os.path.expanduser(path or default_cache_dir()))
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


@contextlib.contextmanager
def count_compilations():
    """Count XLA backend compilations (persistent-cache hits excluded) inside the block:
    ``with count_compilations() as n: ...; n[0]``."""
    import jax.monitoring as mon

    box = [0]

    def listen(name, duration, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            box[0] += 1
        elif name == "/jax/compilation_cache/cache_retrieval_time_sec":
            box[0] -= 1  # a cache hit reports a backend "compile" of the loaded executable too

    mon.register_event_duration_secs_listener(listen)
    try:
        yield box
    finally:
        mon.unregister_event_duration_listener(listen)


# ------------------------------------------------------------------------ save grids

def padded_length(t, capacity):
    """The least of capacity, 2 capacity - 1, 4 capacity - 3, ... (that is (capacity - 1) 2^j
    + 1) that holds t points: the few grid lengths a kernel is compiled for."""
    cap = int(capacity)
    while cap < t:
        cap = 2 * cap - 1
    return cap


MAX_SAVES = 2_000_000  # saved points of one curve


def save_grid(strain_max, dstrain, capacity):
    """Saved strains 0, dstrain, ..., n*dstrain >= strain_max, padded to a fixed length by
    repeating the last value, so runs with other windows reuse one compiled kernel.
    The length is ``capacity`` (or capacity*2^j, the least that holds the window).
    Returns (strain (L,) numpy float64, number of real points T)."""
    if not strain_max >= 2.0 * dstrain * (1.0 - 1e-9):
        raise ValueError(f"strain_max must be at least two save spacings, 2 dstrain = {2.0 * dstrain:g} "
                         f"(got {strain_max:g})")
    n = max(2, int(math.ceil(strain_max / dstrain - 1e-9)))
    if n > MAX_SAVES:
        raise ValueError(f"strain_max/dstrain must be <= {MAX_SAVES:.0e} saved points (got {n:.3g}): shorten the "
                         "window or save less often")
    t = n + 1
    cap = padded_length(t, capacity)
    strain = np.full(cap, n * dstrain)
    strain[:t] = np.linspace(0.0, n * dstrain, t)
    return strain, t


def check_strain(strain, name="strain"):
    """Check a concrete save grid: 1-D, finite, starting at 0, uniformly spaced, then
    possibly padded by repeats of its last value (what :func:`save_grid` makes).
    Returns the number of real points, or None for a traced array (not checkable)."""
    try:
        s = np.asarray(strain, dtype=np.float64)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None
    if s.ndim != 1 or s.shape[0] < 2:
        raise ValueError(f"{name} must be a 1-D array of at least 2 saved strains (got shape {s.shape})")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} must be finite")
    if s[0] != 0.0:
        raise ValueError(f"{name} must start at 0 (got {s[0]!r})")
    if np.any(np.diff(s) < 0):
        raise ValueError(f"{name} must be non-decreasing")
    t = int(np.searchsorted(s, s[-1], side="left")) + 1  # real points: up to the first maximum
    d = np.diff(s[:t])
    if t < 2:
        raise ValueError(f"{name} must increase from 0")
    if np.any(s[t:] != s[-1]) or np.max(np.abs(d - d[0])) > 1e-9 * max(s[-1], d[0]):
        raise ValueError(f"{name} must be uniformly spaced from 0 (spacing varies from {d.min():.6g} "
                         f"to {d.max():.6g}); only repeats of the last value may follow")
    return t


def as_f64(x):
    """Converter for parameter fields: float64 arrays that keep their full value whatever
    the x64 setting (numpy when JAX's float64 is off, so nothing is rounded to float32
    before a run enters its float64 scope); tracers pass through unchanged."""
    if isinstance(x, jax.core.Tracer):
        return x
    if jax.config.jax_enable_x64:
        return jnp.asarray(x, dtype=jnp.float64)
    return np.asarray(x, dtype=np.float64)
