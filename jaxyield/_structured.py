"""A lineax solver for the Jacobians of force-balanced 1-D two-field models.

The method-of-lines state is an array ``y`` of shape (2, N): row 0 the stress field
sigma_i, row 1 a structural field (tau_i for the fluidity model).  Force balance makes
every shear rate depend on the mean stress, so any implicit-stage operator
``I - c J`` has the structure

    M = S + u w^T,    w = (1/N on the sigma entries, 0 on the tau entries),

where S couples sigma_i only to sigma_i and tau_i (diagonal blocks) and tau_i to its
neighbours (tridiagonal), and u is an arbitrary vector.  The solver recovers S and u
from five matrix-vector products (whatever the operator's type: diffrax hands over
Jacobian operators with no tags) and solves by block elimination plus
Sherman-Morrison, in O(N) per solve instead of the dense O(N^3).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.lax as lax
import jax.numpy as jnp
import lineax as lx


class _State(eqx.Module):
    dss: jnp.ndarray  # d(row sigma_i)/d(sigma_i), rank-one part removed
    dst: jnp.ndarray  # d(row sigma_i)/d(tau_i)
    dts: jnp.ndarray  # d(row tau_i)/d(sigma_i), rank-one part removed
    lo: jnp.ndarray  # d(row tau_i)/d(tau_{i-1}); lo[0] unused (0)
    di: jnp.ndarray  # d(row tau_i)/d(tau_i)
    up: jnp.ndarray  # d(row tau_i)/d(tau_{i+1}); up[-1] unused (0)
    u: jnp.ndarray  # (2, N) column of the rank-one term
    w: jnp.ndarray  # (2, N) row of the rank-one term


def _probe(operator) -> _State:
    (two, n) = operator.in_structure().shape
    dtype = operator.in_structure().dtype
    zero = jnp.zeros((n,), dtype)
    # A zero-mean probe with no zero entry: w^T v = 0, so M v = S v.
    z = jnp.ones((n,), dtype).at[-1].set(-(n - 1.0))
    out = operator.mv(jnp.stack([z, zero]))
    dss, dts = out[0] / z, out[1] / z
    ones = jnp.ones((n,), dtype)
    u = operator.mv(jnp.stack([ones, zero])) - jnp.stack([dss, dts])
    idx = jnp.arange(n)
    dst = jnp.zeros((n,), dtype)
    lo = jnp.zeros((n,), dtype)
    di = jnp.zeros((n,), dtype)
    up = jnp.zeros((n,), dtype)
    for c in range(3):  # three colours separate the tridiagonal's columns
        mask = (idx % 3 == c).astype(dtype)
        o = operator.mv(jnp.stack([zero, mask]))
        dst = dst + o[0] * mask
        di = di + o[1] * mask
        lo = lo + o[1] * jnp.roll(mask, 1).at[0].set(0.0)
        up = up + o[1] * jnp.roll(mask, -1).at[-1].set(0.0)
    w = jnp.stack([ones / n, zero])
    return _State(dss, dst, dts, lo, di, up, u, w)


def _solve_s(s: _State, r):
    """Solve S x = r for r of shape (2, N, k)."""
    rs, rt = r[0], r[1]
    ratio = (s.dts / s.dss)[:, None]
    diag = s.di - s.dts * s.dst / s.dss
    xt = lax.linalg.tridiagonal_solve(
        s.lo, diag, s.up, rt - ratio * rs
    )
    xs = (rs - s.dst[:, None] * xt) / s.dss[:, None]
    return jnp.stack([xs, xt])


class StructuredSolver(lx.AbstractLinearSolver):
    """O(N) solver for (diagonal blocks + tridiagonal + mean-coupling) operators.

    Exact (not iterative) for operators with that sparsity; the test suite checks it
    against a dense LU of the materialised Jacobian.
    """

    def init(self, operator, options: dict[str, Any]):
        del options
        return _probe(operator)

    def compute(self, state: _State, vector, options):
        del options
        rhs = jnp.stack([vector, state.u], axis=-1)  # (2, N, 2)
        sol = _solve_s(state, rhs)
        a, b = sol[..., 0], sol[..., 1]
        coef = jnp.sum(state.w * a) / (1.0 + jnp.sum(state.w * b))
        return a - coef * b, lx.RESULTS.successful, {}

    def transpose(self, state: _State, options):
        # S^T swaps the off-diagonal blocks and the tridiagonal's bands; u <-> w.
        lo_t = jnp.roll(state.up, 1).at[0].set(0.0)
        up_t = jnp.roll(state.lo, -1).at[-1].set(0.0)
        return (
            _State(state.dss, state.dts, state.dst, lo_t, state.di, up_t, state.w, state.u),
            options,
        )

    def conj(self, state: _State, options):
        return state, options  # real operators only

    def assume_full_rank(self):
        return True
