"""A counter-based PRNG for the draws inside the fast stepper's loops: Threefry-2x32 with
its 20 rounds written out, so that XLA fuses a whole draw into one kernel.

Why not JAX's own keys: XLA:CPU lowers JAX's threefry to a rolled loop of five trips
(about 22 small operations each), so each draw of a few hundred numbers costs ~110 tiny
kernels, as much as the rest of a yield-queue chunk (measured; docs/models/sgr.md).  JAX's
Philox keys are unrolled but fail to lower under ``shard_map`` on the CPU (the phase
diagrams' multi-device path).  Here the same hash is plain uint32 arithmetic, registered
with :func:`jax.extend.random.define_prng_impl`, so ``jax.random.exponential``,
``randint``, ``split`` and ``fold_in`` take its keys as usual, under jit, vmap and
shard_map.

Streams (our own layout): ``random_bits`` hashes the counters 0, 1, ... (both output words
used); ``split`` hashes the counters of 2 words a new key; ``fold_in(k, d)`` hashes the
pair (d, 0xF01D1A7E) with k.  The hash is checked against JAX's ``threefry_2x32`` in the
tests.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import define_prng_impl

_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)
_FOLD = np.uint32(0xF01D1A7E)


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 (20 rounds) of the counter pair (x0, x1) under key (k0, k1); uint32
    arrays broadcast together.  Returns the two output words."""
    u = lambda v: jnp.asarray(v, jnp.uint32)
    k0, k1, x0, x1 = u(k0), u(k1), u(x0), u(x1)
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROT[i % 2]:
            x0 = x0 + x1
            x1 = (x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))
            x1 = x1 ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def _words(key, n):
    """n uint32 words of the stream of ``key`` (uint32[2])."""
    half = -(-n // 2)
    c = jnp.arange(half, dtype=jnp.uint32)
    y0, y1 = threefry2x32(key[0], key[1], c, jnp.zeros_like(c))
    return jnp.concatenate([y0, y1])[:n]


def _seed(seed):
    s = jnp.asarray(seed)
    hi = (s >> 32).astype(jnp.uint32) if s.dtype.itemsize == 8 else jnp.zeros((), jnp.uint32)
    return jnp.stack([hi, s.astype(jnp.uint32)])


def _split(key, shape):
    n = math.prod(shape)
    return _words(key, 2 * n).reshape(*shape, 2)


def _fold_in(key, data):
    y0, y1 = threefry2x32(key[0], key[1], jnp.asarray(data).astype(jnp.uint32), _FOLD)
    return jnp.stack([y0, y1])


def _random_bits(key, bit_width, shape):
    n = math.prod(shape)
    if bit_width == 64:
        w = _words(key, 2 * n).astype(jnp.uint64)
        return ((w[:n] << np.uint64(32)) | w[n:]).reshape(shape)
    w = _words(key, n).reshape(shape)
    dtype = {8: jnp.uint8, 16: jnp.uint16, 32: jnp.uint32}[bit_width]
    return w.astype(dtype)  # the low bits


IMPL = define_prng_impl(key_shape=(2,), seed=_seed, split=_split, random_bits=_random_bits,
                        fold_in=_fold_in, name="jaxyield_threefry_unrolled", tag="jyt")


def key(words):
    """Raw key words (uint32[2], e.g. from ``jax.random.PRNGKey``) as a key of this PRNG."""
    return jax.random.wrap_key_data(words, impl=IMPL)


def split(words, num=2):
    """``num`` raw key words split from ``words`` with this PRNG."""
    return tuple(jax.random.key_data(jax.random.split(key(words), num)))


def randint(k, shape, n):
    """Integers uniform on [0, n) (int32, n < 2^31) from one 32-bit word each by the
    multiply-shift map floor(u n / 2^32): each value's probability is within n / 2^32 of
    1/n (2e-5 relative at n = 80000).  jax.random.randint draws two words and takes a
    remainder: 15 us for a chunk's 768 integers on one core, against about 2.5 us for the
    chunk's other draws together (measured).  Needs x64."""
    if not jax.config.jax_enable_x64:
        raise ValueError("randint needs jax_enable_x64 (the fast ensemble stepper runs in float64)")
    u = jax.random.bits(k, shape, jnp.uint32).astype(jnp.uint64)
    return ((u * np.uint64(n)) >> np.uint64(32)).astype(jnp.int32)
