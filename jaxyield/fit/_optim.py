"""The pieces every fit shares: forward-mode gradients handed to reverse mode, the optax
L-BFGS the fits run, and the first peak of a curve on a grid as a fitted quantity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from ..observables import first_peak


def forward_grad(fn):
    """fn(theta, *args) -> scalar, forward-mode differentiable in theta (a scalar or 1-D
    array), as a function that reverse mode (jax.grad, optax) differentiates through its
    forward-mode gradient: one solve with len(theta) tangents, instead of a reverse pass
    through the adaptive solver.  No gradient flows to args."""

    @jax.custom_vjp
    def f(theta, *args):
        return fn(theta, *args)

    def fwd(theta, *args):
        flat = jnp.reshape(theta, (-1,))
        basis = jnp.eye(flat.shape[0], dtype=flat.dtype)
        g = lambda x: fn(jnp.reshape(x, jnp.shape(theta)), *args)
        value, jac = jax.vmap(lambda e: jax.jvp(g, (flat,), (e,)), out_axes=(None, 0))(basis)
        return value, (jnp.reshape(jac, jnp.shape(theta)), args)

    def bwd(res, ct):
        jac, args = res
        return (ct * jac,) + tuple(jax.tree_util.tree_map(jnp.zeros_like, args))

    f.defvjp(fwd, bwd)
    return f


def lbfgs():
    """optax L-BFGS with a backtracking (Armijo) line search: as few iterations as the
    default zoom search on these fits, and a third less compilation (one call site of the
    loss's value and gradient in the search instead of two)."""
    return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=20,
                                                                        store_grad=True))


def peak_quantity(strain, sig, ss, over):
    """(first peak - over * ss, found) of a curve on a grid: found when it has a first
    peak standing above the steady stress ss by more than round-off (always, for over = 0)."""
    peak, _, found = first_peak(strain, sig)
    found = found & (peak - ss > 1e-9 * ss)
    return peak - over * ss, found | (over == 0)
