"""A lineax solver for the Jacobians of force-balanced 1-D two-field models.

The method-of-lines state is an array ``y`` of shape (2, N): row 0 the stress field
sigma_i, row 1 a structural field (tau_i for the fluidity model).  Force balance makes
every shear rate depend on the mean stress, so any implicit-stage operator
``I - c J`` has the structure

    M = S + u w^T,    w = (1/N on the sigma entries, 0 on the tau entries),

where S couples sigma_i only to sigma_i and tau_i (diagonal blocks) and tau_i to its
neighbours (tridiagonal), and u is an arbitrary vector.  The solver recovers S and u
from five matrix-vector products (whatever the operator's type: diffrax hands over
Jacobian operators with no tags), factorises once (the Schur complement of the sigma
block and Sherman-Morrison's S^{-1} u), and then solves by block elimination in O(N)
per right-hand side instead of the dense O(N^3).  On the CPU (float64) the factorisation
and the solve run in the native kernels of :mod:`jaxyield._native` (``struct_solve.cc``:
LU factors of the Schur complement kept for the step); elsewhere in XLA.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.lax as lax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx


class _State(eqx.Module):
    dss: jnp.ndarray  # d(row sigma_i)/d(sigma_i), rank-one part removed
    dst: jnp.ndarray  # d(row sigma_i)/d(tau_i)
    dts: jnp.ndarray  # d(row tau_i)/d(sigma_i), rank-one part removed
    lo: jnp.ndarray  # d(row tau_i)/d(tau_{i-1}); lo[0] unused (0)
    di: jnp.ndarray  # d(row tau_i)/d(tau_i)
    up: jnp.ndarray  # d(row tau_i)/d(tau_{i+1}); up[-1] unused (0)
    u: jnp.ndarray  # (2, N) column of the rank-one term
    w: jnp.ndarray  # (2, N) row of the rank-one term


def _probe_vectors(n, dtype):
    """The five probes (2, N) that recover S and u: a zero-mean sigma probe with no zero
    entry (w^T v = 0, so M v = S v), the all-ones sigma probe (adds u), and three colours
    of tau entries (they separate the tridiagonal's columns).  Returns (V (5, 2, N), z, masks)."""
    zero = jnp.zeros((n,), dtype)
    z = jnp.ones((n,), dtype).at[-1].set(-(n - 1.0))
    idx = jnp.arange(n)
    masks = [(idx % 3 == c).astype(dtype) for c in range(3)]
    vs = [jnp.stack([z, zero]), jnp.stack([jnp.ones((n,), dtype), zero])] + [jnp.stack([zero, m]) for m in masks]
    return jnp.stack(vs), z, masks


def _from_probes(out, z, masks) -> _State:
    """The structure of M from its products with the probes of :func:`_probe_vectors`."""
    n = z.shape[0]
    dss, dts = out[0, 0] / z, out[0, 1] / z
    u = out[1] - jnp.stack([dss, dts])
    dst, lo, di, up = (jnp.zeros((n,), z.dtype) for _ in range(4))
    for c, mask in enumerate(masks):
        o = out[2 + c]
        dst = dst + o[0] * mask
        di = di + o[1] * mask
        lo = lo + o[1] * jnp.roll(mask, 1).at[0].set(0.0)
        up = up + o[1] * jnp.roll(mask, -1).at[-1].set(0.0)
    w = jnp.stack([jnp.ones((n,), z.dtype) / n, jnp.zeros((n,), z.dtype)])
    return _State(dss, dst, dts, lo, di, up, u, w)


def _probe(operator) -> _State:
    """S and u of a (2, N) operator from five matrix-vector products, traced as one
    vmapped product (five separate ones made the traced program five times larger)."""
    struct = operator.in_structure()
    (two, n) = struct.shape
    V, z, masks = _probe_vectors(n, struct.dtype)
    return _from_probes(jax.vmap(operator.mv)(V), z, masks)


def _probe_pair(operator):
    """(M11, M12) of a tuple-structured stage operator [[M11, M12], [0, I]] from six
    products (one vmapped product).  Both blocks are multiples of the drift Jacobian J:
    an implicit stage of MultiTerm(ODETerm, ControlTerm) solves for the stage's drift f
    and diffusion g with y = y0 + a (h f + dW g), so M11 = I - a h J and M12 = -a dW J
    = k (M11 - I) with k = dW/h.  Five products give M11; one more, of M12 with the sum
    of the probes, gives k (0 where M11 = I: then M12 = 0 too)."""
    first = operator.in_structure()[0]
    (two, n) = first.shape
    V, z, masks = _probe_vectors(n, first.dtype)
    v = jnp.sum(V, axis=0)
    a = jnp.concatenate([V, jnp.zeros_like(v)[None]])   # (v, 0): M11 v in the first output block
    b = jnp.concatenate([jnp.zeros_like(V), v[None]])   # (0, v): M12 v
    out = jax.vmap(lambda x, y: operator.mv((x, y))[0])(a, b)
    m11 = _from_probes(out[:5], z, masks)
    d = jnp.sum(out[:5], axis=0) - v   # (M11 - I) v
    dd = jnp.sum(d * d)
    k = jnp.where(dd > 0, jnp.sum(out[5] * d) / jnp.where(dd > 0, dd, 1.0), 0.0)
    m12 = _State(k * (m11.dss - 1.0), k * m11.dst, k * m11.dts, k * m11.lo, k * (m11.di - 1.0),
                 k * m11.up, k * m11.u, m11.w)
    return m11, m12


class _Factored(eqx.Module):
    """M = S + u w^T with the parts of its solve that do not depend on the right-hand
    side computed once: the Schur complement's diagonal, and S^{-1} u with 1 + w^T S^{-1} u
    for Sherman-Morrison (a chord iteration then costs one tridiagonal solve).  lu: the
    Schur complement's LU factors for the native solve (:func:`_native_lu`), else None."""

    s: _State
    ratio: jnp.ndarray  # dts / dss
    schur: jnp.ndarray  # di - dts dst / dss: the tau block once sigma is eliminated
    su: jnp.ndarray  # S^{-1} u, (2, N)
    den: jnp.ndarray  # 1 + w^T S^{-1} u
    lu: Any = None


def _native_lu(dtype):
    """Whether this process solves the stages with the native kernels of
    :mod:`jaxyield._native` (float64 on the CPU; elsewhere, and with JAXYIELD_NATIVE=0,
    LAPACK's or the accelerator's tridiagonal solve inside XLA)."""
    from . import _native

    return dtype == jnp.float64 and _native.available()


def _on_cpu(native, other, *args):
    """``native(*args)`` where the program runs on the CPU, ``other(*args)`` elsewhere (a
    program lowered for an accelerator holds no CPU custom call)."""
    return lax.platform_dependent(*args, cpu=native, default=other)


def _solve_s(s: _State, ratio, schur, r):
    """Solve S x = r for r of shape (2, N)."""
    rs, rt = r[0], r[1]
    xt = lax.linalg.tridiagonal_solve(s.lo, schur, s.up, (rt - ratio * rs)[:, None])[:, 0]
    return jnp.stack([(rs - s.dst * xt) / s.dss, xt])


def _factor(s: _State) -> _Factored:
    ratio = s.dts / s.dss
    schur = s.di - ratio * s.dst
    if _native_lu(schur.dtype):
        from . import _native

        n = schur.shape[-1]
        lu = _on_cpu(_native.struct_factor, lambda lo, d, up: jnp.zeros((5, n), d.dtype), s.lo, schur, s.up)
        zero, one = jnp.zeros_like(s.u), jnp.ones((), schur.dtype)
        su = _on_cpu(lambda lu, u: _native.struct_solve(lu, ratio, s.dss, s.dst, s.w, zero, one, u),
                     lambda lu, u: _solve_s(s, ratio, schur, u), lu, s.u)
        return _Factored(s, ratio, schur, su, 1.0 + jnp.sum(s.w * su), lu)
    su = _solve_s(s, ratio, schur, s.u)
    return _Factored(s, ratio, schur, su, 1.0 + jnp.sum(s.w * su))


def _identity(struct):
    """(I factorised, 0) for (2, N) vectors ``struct``, without products."""
    (two, n) = struct.shape
    one, zero = jnp.ones((n,), struct.dtype), jnp.zeros((n,), struct.dtype)
    w, u = jnp.stack([one / n, zero]), jnp.zeros((2, n), struct.dtype)
    eye = _State(one, zero, zero, zero, one, zero, u, w)
    nil = _State(zero, zero, zero, zero, zero, zero, u, w)
    # the identity's LU factors: no multipliers, 1 / diagonal = 1, no interchanges
    lu = jnp.stack([zero, one, zero, zero, zero]) if _native_lu(struct.dtype) else None
    return _Factored(eye, zero, one, u, jnp.ones((), struct.dtype), lu), nil


def _solve_m_xla(f: _Factored, r):
    x = _solve_s(f.s, f.ratio, f.schur, r)
    return x - (jnp.sum(f.s.w * x) / f.den) * f.su


def _solve_m(f: _Factored, r):
    """Solve (S + u w^T) x = r by Sherman-Morrison."""
    if f.lu is None:
        return _solve_m_xla(f, r)
    from . import _native

    return _on_cpu(lambda r: _native.struct_solve(f.lu, f.ratio, f.s.dss, f.s.dst, f.s.w, f.su, f.den, r),
                   lambda r: _solve_m_xla(f, r), r)


def _transpose_state(s: _State) -> _State:
    # S^T swaps the off-diagonal blocks and the tridiagonal's bands; u <-> w.
    lo_t = jnp.roll(s.up, 1).at[0].set(0.0)
    up_t = jnp.roll(s.lo, -1).at[-1].set(0.0)
    return _State(s.dss, s.dts, s.dst, lo_t, s.di, up_t, s.w, s.u)


def _apply(s: _State, v):
    """M v for M = S + u w^T described by ``s`` (v of shape (2, N))."""
    tri = s.di * v[1] + s.lo * jnp.roll(v[1], 1) + s.up * jnp.roll(v[1], -1)
    sv = jnp.stack([s.dss * v[0] + s.dst * v[1], s.dts * v[0] + tri])
    return sv + s.u * jnp.sum(s.w * v)


class _PairState(eqx.Module):
    """A (drift, diffusion) stage pair, as implicit Runge-Kutta methods hand over for
    MultiTerm(ODETerm, ControlTerm) with additive noise: M = [[M11, M12], [0, I]],
    where M12 is proportional to the drift Jacobian and so has the same structure."""

    m11: _Factored
    m12: _State
    transposed: bool = eqx.field(static=True)


class StructuredSolver(lx.AbstractLinearSolver):
    """O(N) solver for (diagonal blocks + tridiagonal + mean-coupling) operators.

    Also accepts the tuple-structured operators of implicit Runge-Kutta stages on
    MultiTerm(ODETerm, ControlTerm) when the noise is additive (diffusion independent
    of the state): then M = [[M11, M12], [0, I]] and only M11 needs the structure.
    Exact (not iterative); the tests check it against a dense LU.  ``identity``: a boolean
    (array) saying the operator is the identity, whose state then costs no products.
    """

    identity: Any = None

    def init(self, operator, options: dict[str, Any]):
        del options
        pair = isinstance(operator.in_structure(), tuple)
        if pair:
            probe = lambda: (lambda m11, m12: (_factor(m11), m12))(*_probe_pair(operator))
            eye = lambda: _identity(operator.in_structure()[0])
        else:
            probe = lambda: (_factor(_probe(operator)), None)
            eye = lambda: (_identity(operator.in_structure())[0], None)
        m11, m12 = probe() if self.identity is None else lax.cond(self.identity, eye, probe)
        return _PairState(m11, m12, False) if pair else m11

    def compute(self, state, vector, options):
        del options
        if isinstance(state, _PairState):
            r1, r2 = vector
            if not state.transposed:  # x2 = r2, M11 x1 = r1 - M12 r2
                x1 = _solve_m(state.m11, r1 - _apply(state.m12, r2))
                return (x1, r2), lx.RESULTS.successful, {}
            # transposed: M11^T x1 = r1, x2 = r2 - M12^T x1
            x1 = _solve_m(state.m11, r1)
            return (x1, r2 - _apply(state.m12, x1)), lx.RESULTS.successful, {}
        return _solve_m(state, vector), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        if isinstance(state, _PairState):
            return _PairState(_factor(_transpose_state(state.m11.s)), _transpose_state(state.m12),
                              not state.transposed), options
        return _factor(_transpose_state(state.s)), options

    def conj(self, state, options):
        return state, options  # real operators only

    def assume_full_rank(self):
        return True


class StageChord(optx.Chord):
    """Chord iterations that start from the state handed over in ``options["init_state"]``.

    diffrax's ESDIRK solvers (Kvaerno5) compute the Jacobian state once a step, at the
    second stage, and pass it to every later stage's root find that way; optimistix's
    Chord ignores the option and linearises and factorises again at every stage (for
    :class:`StructuredSolver`: six Jacobian products and a factorisation each time).  Without the
    option this is Chord itself, except that an operator known to be the identity (a stage
    coefficient of 0) is not probed."""

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        state = options.get("init_state") if options else None
        if state is not None:
            return state
        diagonal = _stage_diagonal(args)
        if diagonal is not None and isinstance(self.linear_solver, StructuredSolver):
            # diffrax also linearises at every step's start, where the stage coefficient is 0
            # and the operator the identity (for an ESDIRK step a placeholder, replaced at
            # the second stage): its state then costs no products
            self = eqx.tree_at(lambda c: c.linear_solver, self, StructuredSolver(identity=diagonal == 0))
        return super().init(fn, y, args, options, f_struct, aux_struct, tags)


def _stage_diagonal(args):
    """The stage's diagonal coefficient in diffrax's implicit-stage arguments (stage index,
    coefficient, ...), or None where ``args`` is not laid out so."""
    if isinstance(args, tuple) and len(args) > 2 and eqx.is_array(args[1]) and jnp.ndim(args[1]) == 0 \
            and jnp.issubdtype(args[1].dtype, jnp.floating):
        return args[1]
    return None
