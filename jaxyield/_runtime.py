"""Shared run plumbing: the result container, the compile cache and the float64 check."""

from __future__ import annotations

import time
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import observables as obs


class RunResult(eqx.Module):
    """Curves of one state point over K seeds plus bookkeeping.

    params: the model's parameter Module; strain (T,); stress, banding: (K, T);
    n_steps (K,); ok (K,); wall_s: computation time including compilation; compile_s:
    the compilation part; config: static settings.  Subclasses name the model, the
    parameters reported by :meth:`summary` and the steady-state window ``tail``.
    """

    params: eqx.Module
    strain: jax.Array
    stress: jax.Array
    banding: jax.Array
    n_steps: jax.Array
    ok: jax.Array
    wall_s: float = eqx.field(static=True)
    compile_s: float = eqx.field(static=True)
    config: dict = eqx.field(static=True)

    model: ClassVar[str] = ""
    reported: ClassVar[tuple] = ()
    tail: ClassVar[float] = 0.1

    def observables(self, tail=None):
        """Per-seed scalar observables, each an array of shape (K,)."""
        return obs.summarize(self.strain, self.stress, self.banding,
                             self.tail if tail is None else tail)

    def summary(self):
        """JSON-ready dict: means over seeds (and std of S_max, B_max when K > 1)."""
        o = {k: np.asarray(v) for k, v in self.observables().items()}
        k = int(self.stress.shape[0])
        out = dict(model=self.model, **{n: float(getattr(self.params, n)) for n in self.reported},
                   **self.config)
        for name, v in o.items():
            out[name] = float(np.mean(v))
        if k > 1:
            out["S_max_std"] = float(np.std(o["S_max"], ddof=1))
            out["B_max_std"] = float(np.std(o["B_max"], ddof=1))
        out.update(n_seeds=k, n_steps=int(np.max(self.n_steps)), ok=bool(np.all(self.ok)),
                   wall_s=self.wall_s, compile_s=self.compile_s)
        return out


_COMPILED: dict = {}


def compiled(kind, static, fn, *args, compiler_options=None):
    """Compile ``fn`` once per static configuration and argument shapes; later calls
    with new parameter values reuse it.  Returns (executable, seconds spent compiling).
    compiler_options: XLA options for this executable only (see jaxyield.epm)."""
    shapes = tuple(jax.tree_util.tree_map(lambda a: (jnp.shape(a), jnp.result_type(a)),
                                          jax.tree_util.tree_leaves(args)))
    key = (kind, static, shapes)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t = time.perf_counter()
    exe = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t


def require_x64():
    if not jax.config.jax_enable_x64:
        raise ValueError("dtype must be float64 for banded runs (tau spans 1..1e12 and "
                         "float32 loses the ageing term); enable jax_enable_x64")
