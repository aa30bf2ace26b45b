"""A Brownian path for adaptive SDE solvers that costs a few fused operations a query.

:class:`DyadicBrownianPath` is Levy's construction of Brownian motion on [t0, t1]: W(t1)
is drawn first, then the value at the midpoint of every dyadic interval from its two end
values plus an independent bridge normal, down to ``depth`` levels (interval
(t1 - t0) / 2**depth), and the path is linear inside the finest intervals.  Every value
is a deterministic function of t (the normal of interval j at level l comes from level
l's key folded with j), so a rejected and retried step sees the same path, which is what an
adaptive step-size controller needs.

diffrax's :class:`~diffrax.VirtualBrownianTree` gives the same guarantee, but by a
``while_loop`` that splits keys one level at a time; vmapped over a batch of members on
the CPU that loop costs about a millisecond a query, more than the rest of a fluidity
step.  Here the levels' intervals come from t directly, their normals are drawn in one
vectorised call and the levels are summed in closed form: a query is a few fused
operations.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

MAX_DEPTH = 30  # interval indices stay within int32


class DyadicBrownianPath(dfx.AbstractPath):
    """Standard Brownian motion W on [t0, t1] with W(t0) = 0, exact at the dyadic
    points of ``depth`` levels and linear between them (``shape``: each value's shape).
    ``evaluate(ta, tb)`` is W(tb) - W(ta); ``evaluate(ta)`` is W(ta)."""

    t0: jax.Array
    t1: jax.Array
    keys: jax.Array  # (depth + 1, ...) one key a level
    shape: tuple = eqx.field(static=True)
    depth: int = eqx.field(static=True)

    def __init__(self, t0, t1, key, *, depth, shape=()):
        depth = int(depth)
        if not 1 <= depth <= MAX_DEPTH:
            raise ValueError(f"depth must be in 1..{MAX_DEPTH} (got {depth})")
        self.t0 = jnp.asarray(t0)
        self.t1 = jnp.asarray(t1)
        self.keys = jax.random.split(key, depth + 1)
        self.shape = tuple(shape)
        self.depth = depth

    def _value(self, t):
        # Levy's construction summed in closed form (Schauder functions): W(t1) times s,
        # plus at each level the bridge normal of the interval holding s times its hat
        # function, sqrt(span 2^-(l+1)) (1 - |2 f - 1|), f the position of s in it.
        d = self.depth
        span = self.t1 - self.t0
        s = jnp.clip((t - self.t0) / span, 0.0, 1.0)
        dtype = s.dtype
        level = jnp.arange(1, d + 1)
        scale = 2.0 ** (level - 1).astype(dtype)  # intervals at the level above
        x = s * scale
        parent = jnp.minimum(jnp.floor(x), scale - 1.0)
        hat = 1.0 - jnp.abs(2.0 * (x - parent) - 1.0)
        draw = lambda k, j: jax.random.normal(jax.random.fold_in(k, j), self.shape, dtype)
        z = jax.vmap(draw)(self.keys[1:], parent.astype(jnp.int32))
        sigma = 0.5 * jnp.sqrt(span / scale)  # sqrt(span 2^-(l+1))
        hat = hat.reshape(hat.shape + (1,) * len(self.shape))
        sigma = sigma.reshape(hat.shape)
        top = s * jnp.sqrt(span) * jax.random.normal(self.keys[0], self.shape, dtype)
        return top + jnp.sum(sigma * hat * z, axis=0)

    def evaluate(self, t0, t1=None, left=True):
        del left  # continuous path
        if t1 is None:
            return self._value(t0)
        return self._value(t1) - self._value(t0)
