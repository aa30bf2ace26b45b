"""Native (C++) kernels called from jitted code through XLA's FFI, on the CPU.

One kernel so far: the thermal yield queue of the fast ensemble stepper
(``thermal_queue.cc``; what it computes: :func:`thermal_queue`).  It is compiled on first
use with the machine's C++ compiler (``$CXX``, else ``g++``/``c++``) against the FFI
headers that jaxlib ships, into a cache folder (``$JAXYIELD_NATIVE_DIR``, else
``~/.cache/jaxyield``), named by a hash of the source, the jaxlib version and the
compiler, so a rebuild happens only when one of them changes.  ``make venv`` builds it.

SGR ageing uses it by default (``queue="auto"``: where it builds, see
jaxyield.sgr.fast_config), or on request (``queue="native"``).  Where no compiler is found
or the build fails, :func:`available` is False (the reason: :func:`why_unavailable`) and
"auto" falls back to the pure-XLA queue, which gives the same law (other random streams).  ``JAXYIELD_NATIVE=0`` turns the kernel off.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

SOURCE = Path(__file__).with_name("thermal_queue.cc")
TARGET = "jaxyield_thermal_queue"
_reason = None


def _compiler():
    for c in (os.environ.get("CXX"), "g++", "c++", "clang++"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def _cache_dir():
    d = os.environ.get("JAXYIELD_NATIVE_DIR")
    return Path(d) if d else Path.home() / ".cache" / "jaxyield"


def build(verbose=False):
    """Compile the kernel library if it is not in the cache yet; its path.  Raises
    RuntimeError (with the compiler's message) when it cannot be built."""
    import jaxlib

    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX, or install g++)")
    flags = ["-O2", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC"]
    src = SOURCE.read_bytes()
    tag = hashlib.sha256(b" ".join([src, jaxlib.__version__.encode(), cxx.encode(), *map(str.encode, flags)]))
    out = _cache_dir() / f"thermal_queue-{tag.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, *flags, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        os.unlink(tmp)
        raise RuntimeError(f"building {SOURCE.name} failed: {r.stderr.strip()[-2000:]}")
    os.replace(tmp, out)  # atomic: concurrent builders (test workers) each write their own tmp
    if verbose:
        print(f"built {out}")
    return out


@functools.lru_cache(maxsize=None)
def _load():
    """Build (if needed), load and register the kernel; True when it is usable."""
    global _reason
    if os.environ.get("JAXYIELD_NATIVE", "1") == "0":
        _reason = "turned off by JAXYIELD_NATIVE=0"
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(build()))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.JyThermalQueue), platform="cpu")
    except (RuntimeError, OSError, AttributeError) as e:
        _reason = str(e).splitlines()[0]
        return False
    return True


def available():
    """Whether the native thermal queue can be used here."""
    return _load()


def why_unavailable():
    """Why :func:`available` is False (None when it is True)."""
    _load()
    return _reason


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
