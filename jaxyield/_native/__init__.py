"""Native (C++) kernels called from jitted code through XLA's FFI, on the CPU.

The yield queues of the fast ensemble stepper (phase 2 of a step): the thermal queue
(``thermal_queue.cc``, SGR ageing; :func:`thermal_queue`) and the athermal one
(``athermal_queue.cc``, the EPM and SGR at x = 0; :func:`athermal_queue`) with the athermal
watch-list rebuild (``athermal_rebuild.cc``); and the fluidity model's implicit-stage solve
(``struct_solve.cc``; :func:`struct_factor`, :func:`struct_solve`, called by
jaxyield._structured where a program runs on the CPU).  They are
compiled when the package is built (``pip install .``, ``make venv``; see setup.py) into
the extension module ``jaxyield._native._kernels``, so a wheel carries them and nothing is
compiled at run time.

The fast method runs them by default (``queue="auto"``) where they are usable: installed,
on the CPU, and not turned off by ``JAXYIELD_NATIVE=0`` at run time.  Elsewhere "auto"
takes the pure-XLA queue, which has the same step settings and the same law (other random
streams); :func:`available` says which, :func:`why_unavailable` why not.  A package
installed without the kernels (``JAXYIELD_NATIVE=0`` at install) says so once, when this
module is first imported.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import warnings

import jax
import jax.numpy as jnp

TARGET = "jaxyield_thermal_queue"
ATHERMAL_TARGET = "jaxyield_athermal_queue"
REBUILD_TARGETS = {name: f"jaxyield_{name}" for name in ("write_back", "near_scan", "near_fill")}
STRUCT_TARGETS = {name: f"jaxyield_{name}" for name in ("struct_factor", "struct_solve")}

_kernels = _MISSING = None
if importlib.util.find_spec(f"{__name__}._kernels") is None:
    _MISSING = ("jaxyield is installed without its native kernel (JAXYIELD_NATIVE=0 at install); "
                "the fast method runs the XLA yield queue")
else:
    try:
        _kernels = importlib.import_module(f"{__name__}._kernels")
    except ImportError as e:  # built, but not loadable here (another platform's build)
        _MISSING = f"jaxyield's native kernel does not load here ({str(e).splitlines()[0]}); reinstall jaxyield"
if _MISSING is not None:
    warnings.warn(_MISSING, stacklevel=2)


def installed():
    """Whether the package was installed with its native kernel."""
    return _kernels is not None


def build_info():
    """Where the kernel module is and the jaxlib it was compiled against (None without it)."""
    if _kernels is None:
        return None
    return dict(path=_kernels.__file__, jaxlib=_kernels.jaxlib_version)


def _reason():
    """Why the kernel cannot run in this process now (None when it can)."""
    if os.environ.get("JAXYIELD_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return "turned off by JAXYIELD_NATIVE=0"
    if _kernels is None:
        return _MISSING
    backend = jax.default_backend()
    if backend != "cpu":
        return f"it runs on the CPU and the default backend is {backend}"
    return None


@functools.lru_cache(maxsize=None)
def _register():
    jax.ffi.register_ffi_target(TARGET, _kernels.thermal_queue, platform="cpu")
    jax.ffi.register_ffi_target(ATHERMAL_TARGET, _kernels.athermal_queue, platform="cpu")
    for name, target in {**REBUILD_TARGETS, **STRUCT_TARGETS}.items():
        jax.ffi.register_ffi_target(target, getattr(_kernels, name), platform="cpu")


def available():
    """Whether the native yield queues can be used here."""
    if _reason() is not None:
        return False
    _register()
    return True


def why_unavailable():
    """Why :func:`available` is False (None when it is True)."""
    return _reason()

def thermal_queue(l_rel, clock, slot, wi, wl, wc, wq, wthr, wlen, thr, qpos, qty, qlen,
                  ge, gd, gref, margin, h, tau0, x, k, xg, w, decay_rate, t_left, seed):
    """Phase 2 of a thermal fast step (see jaxyield._ensemble_fast.step): every queued yield
    and the yields it causes, in time order.  Element arrays as in FastState (float32 l_rel,
    clock, trap depths; int32 slot, wi, wlen); qpos/qty: the step's first yields (W
    positions and instants [tau0]) in ascending position, qlen of them (the kernel sorts
    them by instant); per streamline ge (strain at the step end), gd (rate),
    gref (strain at the last rebuild), margin; scalars h (step) and tau0 [tau0], x, k, xg,
    w, decay_rate = G/eta [1/tau0], t_left (time to the horizon); seed uint32[2].
    Returns (l_rel, clock, slot, wi, wl, wc, wq, wthr, wlen, jumps (n, 2) float64 (plain,
    decayed to the step end), stats int32[3]: (overflow (0/1), yields processed, argument
    buffers XLA did not alias and the kernel copied))."""
    if not available():
        raise RuntimeError(f"the native thermal queue is unavailable: {why_unavailable()}")
    n = ge.shape[0]
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    rowpar = jnp.stack([f32(ge), f32(gd), f32(gref), f32(margin)])
    par = jnp.stack([f32(v) for v in (h, tau0, x, k, xg, w, decay_rate, t_left)])
    mut = (l_rel, clock, slot, wi, wl, wc, wq, wthr, jnp.asarray(wlen, jnp.int32).reshape(1))
    out_types = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in mut] + [
        jax.ShapeDtypeStruct((n, 2), jnp.float64), jax.ShapeDtypeStruct((3,), jnp.int32)]
    call = jax.ffi.ffi_call(TARGET, out_types, input_output_aliases={i: i for i in range(len(mut))},
                            vmap_method="sequential")
    out = call(*mut, thr, qpos, qty, jnp.asarray(qlen, jnp.int32).reshape(1), rowpar, par,
               jnp.asarray(seed).astype(jnp.uint32))
    (*arrays, wlen_o, jumps, stats) = out
    return (*arrays, wlen_o[0], jumps, stats)


def athermal_queue(l_rel, clock, slot, wi, wl, wc, wthr, wlen, thr,
                   ge, gd, gref, margin, h, tau0, w, decay_rate, k, xg, seed):
    """Phases 1 and 2 of an athermal fast step (see jaxyield._ensemble_fast.step): the
    list's yields along the unkicked paths, then every queued yield and the yields it
    causes, in queue order.  Element arrays as in FastState
    (float32 l_rel, clock; int32 slot, wi, wlen); thr / wthr: per element / per list entry
    (then a reborn element draws the threshold sqrt(2 xg Exp(1) / k), SGR's TrapLaw), or
    both the one uniform threshold (the EPM); per streamline ge (strain at the step
    end), gd (rate), gref (strain at the last rebuild), margin; scalars h (step) and tau0
    [tau0], w, decay_rate = G/eta [1/tau0]; seed uint32[2].  Returns (l_rel, slot, wi, wl,
    wc, wthr, wlen, jumps (n, 2) float64 (plain, decayed to the step end), stats int32[3]:
    (overflow (0/1), yields processed, argument buffers XLA did not alias and the kernel
    copied))."""
    if not available():
        raise RuntimeError(f"the native athermal queue is unavailable: {why_unavailable()}")
    n = ge.shape[0]
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    rowpar = jnp.stack([f32(ge), f32(gd), f32(gref), f32(margin)])
    par = jnp.stack([f32(v) for v in (h, tau0, w, decay_rate, k, xg)])
    mut = (l_rel, slot, wi, wl, wc, jnp.atleast_1d(wthr), jnp.asarray(wlen, jnp.int32).reshape(1))
    out_types = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in mut] + [
        jax.ShapeDtypeStruct((n, 2), jnp.float64), jax.ShapeDtypeStruct((3,), jnp.int32)]
    call = jax.ffi.ffi_call(ATHERMAL_TARGET, out_types, input_output_aliases={i: i for i in range(len(mut))},
                            vmap_method="sequential")
    out = call(*mut, clock, jnp.atleast_1d(thr), rowpar, par, jnp.asarray(seed).astype(jnp.uint32))
    l_rel, slot, wi, wl, wc, wthr_o, wlen_o, jumps, stats = out
    return l_rel, slot, wi, wl, wc, wthr_o.reshape(jnp.shape(wthr)), wlen_o[0], jumps, stats


def _call(name, mut, out_types, *args):
    if not available():
        raise RuntimeError(f"the native athermal rebuild is unavailable: {why_unavailable()}")
    types = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in mut] + list(out_types)
    call = jax.ffi.ffi_call(REBUILD_TARGETS[name], types, input_output_aliases={i: i for i in range(len(mut))},
                            vmap_method="sequential")
    return call(*mut, *args)


def write_back(l_rel, clock, slot, thr, wi, wl, wc, wthr, wlen):
    """The watch list's entries [0, wlen) written back into the element arrays (l_rel,
    clock, and thr where thresholds are per element) and their slots set to -1 (see
    jaxyield._ensemble_fast.rebuild).  Returns (l_rel, clock, slot, thr)."""
    l_rel, clock, slot, thr_o = _call("write_back", (l_rel, clock, slot, jnp.atleast_1d(thr)), (),
                                      wi, wl, wc, jnp.atleast_1d(wthr), jnp.asarray(wlen, jnp.int32).reshape(1))
    return l_rel, clock, slot, thr_o.reshape(jnp.shape(thr))


def near_scan(l_rel, thr, gf32, fold, g32, ceil):
    """One pass over the elements (flat, n streamlines of l_rel.size / n): where ``fold``
    (a bool), l_rel += gf32 per streamline first and lsum its float64 sums; then each
    streamline's count of elements at distance d = thr - |l_rel + g32| < ceil from
    threshold (int32 (n,)), their indices in index order (int32, the first ncand of a
    buffer of l_rel.size) and ncand.  Returns (l_rel, lsum, counts, cand, ncand)."""
    s, n = l_rel.shape[0], g32.shape[0]
    par = jnp.stack([jnp.asarray(ceil, jnp.float32), jnp.asarray(fold, jnp.float32)])
    return _call("near_scan", (l_rel,), (jax.ShapeDtypeStruct((n,), jnp.float64),
                                         jax.ShapeDtypeStruct((n,), jnp.int32),
                                         jax.ShapeDtypeStruct((s,), jnp.int32),
                                         jax.ShapeDtypeStruct((1,), jnp.int32)),
                 jnp.atleast_1d(thr), gf32.astype(jnp.float32), g32.astype(jnp.float32), par)


def near_fill(slot, wi, wl, wc, wthr, l_rel, clock, thr, cand, ncand, g32, margin32):
    """The new watch list: the candidates of :func:`near_scan` with d < their streamline's
    margin (float32 (n,)), in index order, with their l_rel, clock and threshold, and
    their slots.  Returns (slot, wi, wl, wc, wthr, wlen)."""
    slot, wi, wl, wc, wthr_o, wlen = _call(
        "near_fill", (slot, wi, wl, wc, jnp.atleast_1d(wthr)), (jax.ShapeDtypeStruct((1,), jnp.int32),),
        l_rel, clock, jnp.atleast_1d(thr), cand, ncand, g32.astype(jnp.float32), margin32.astype(jnp.float32))
    return slot, wi, wl, wc, wthr_o.reshape(jnp.shape(wthr)), wlen[0]


def struct_factor(lo, di, up):
    """LU factors with partial pivoting (float64 (..., 5, N)) of the tridiagonal matrices
    with sub-diagonal lo (lo[..., 0] unused), diagonal di and super-diagonal up (up[..., -1]
    unused), float64 (..., N); leading dimensions are batch members."""
    call = jax.ffi.ffi_call(STRUCT_TARGETS["struct_factor"],
                            jax.ShapeDtypeStruct(di.shape[:-1] + (5, di.shape[-1]), jnp.float64),
                            vmap_method="broadcast_all")
    return call(lo, di, up)


def struct_solve(fac, ratio, dss, dst, w, su, den, r):
    """x (float64 (..., 2, N)) with (S + u w^T) x = r, S the (sigma, tau) operator of
    jaxyield._structured: sigma rows diagonal (dss, dst), tau rows dts sigma + a
    tridiagonal whose Schur complement has the factors ``fac`` of :func:`struct_factor`;
    ratio = dts / dss, su = S^-1 u and den = 1 + w^T S^-1 u (su = 0: x = S^-1 r)."""
    call = jax.ffi.ffi_call(STRUCT_TARGETS["struct_solve"], jax.ShapeDtypeStruct(r.shape, jnp.float64),
                            vmap_method="broadcast_all")
    return call(fac, ratio, dss, dst, w, su, den, r)
