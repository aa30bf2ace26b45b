"""The default path runs on an accelerator without code changes: every program a default
run compiles, as ``queue="auto"`` chooses it off the CPU, exports for CUDA (jax.export
lowers for a platform this machine does not have) and holds no host callback; the native
queue, a CPU-only custom call, does not export (so the check can fail)."""

import re

import jax
import pytest

import jaxyield as jy
import jaxyield._native as native
from jaxyield import _runtime

TARGET = re.compile(r'custom_call\s*@([\w.$-]+)|call_target_name\s*=\s*"([^"]+)"')


def _targets(mlir):
    """The custom-call targets of a lowered module (its text also names source locations,
    so only the calls' own targets are read)."""
    return {a or b for a, b in TARGET.findall(mlir)}

# each model's default method, banded, at a tiny size and a short window (the fluidity
# model's banded solver takes 45 s to compile: in make test-slow)
RUNS = [pytest.param("fluidity", 1e-2, 1e4, dict(streamlines=8), marks=pytest.mark.slow),
        ("epm", 1e-2, 0.1, dict(streamlines=4, elements=200)),
        ("sgr", 1e-2, 1e4, dict(protocol="age", streamlines=4, elements=200))]


@pytest.fixture
def programs(monkeypatch):
    """The (kind, fn, args) of every program compiled while the fixture is active, from an
    empty in-process cache (and empty JAX trace caches: a library function traced earlier in
    the process under other settings would otherwise be reused as it was)."""
    jax.clear_caches()
    seen = []
    compile_ = _runtime._compile

    def spy(key, fn, args, out, opts):
        seen.append((key[0], fn, args))
        return compile_(key, fn, args, out, opts)

    monkeypatch.setattr(_runtime, "_compile", spy)
    monkeypatch.setattr(_runtime, "_COMPILED", {})
    return seen


def _export_for_cuda(fn, args):
    """The program as a default run traces it (float64, equinox's checks as NaN results:
    see jaxyield._runtime), lowered for CUDA."""
    with _runtime.x64(), _runtime._errors_as_nan():
        return jax.export.export(jax.jit(fn), platforms=["cuda"])(*args).mlir_module()


@pytest.mark.parametrize("name, gdot, annealing, kw", RUNS, ids=["fluidity", "epm", "sgr"])
def test_default_path_exports_for_cuda_without_host_callbacks(programs, monkeypatch, name, gdot, annealing, kw):
    monkeypatch.setattr(native, "available", lambda: False)  # what "auto" sees off the CPU
    r = jy.run(name, gdot, annealing, strain_max=1.0, **kw)
    assert r.config.get("queue") in (None, "xla")
    assert programs, "no program was compiled"
    seen = set()
    for kind, fn, args in programs:
        targets = _targets(_export_for_cuda(fn, args))
        assert not [t for t in targets if "callback" in t], (kind, targets)
        seen |= targets
    if name == "fluidity":  # the banded solve's tridiagonal systems: the reader sees a target
        assert "cusparse_gtsv2_ffi" in seen, seen


def test_the_native_queue_is_cpu_only(programs):
    """The check's negative control: the native thermal queue's program does not export
    for CUDA (its FFI target is registered for the CPU alone)."""
    if not native.available():
        pytest.skip(f"the native kernel is not available here: {native.why_unavailable()}")
    jy.run("sgr", 1e-2, 1e4, protocol="age", queue="native", strain_max=1.0, streamlines=4, elements=200)
    kinds = [(kind, fn, args) for kind, fn, args in programs if kind.startswith("sgr")]
    assert kinds
    with pytest.raises(Exception):
        for _, fn, args in kinds:
            _export_for_cuda(fn, args)
