"""The fast stepper's state (:class:`FastState`), its start and its readout: the
streamline rates of force balance and the observables (see :mod:`jaxyield._ensemble_fast`)."""

from __future__ import annotations


import equinox as eqx
import jax
import jax.numpy as jnp

from . import observables as obs
from ._flow import force_balance, total_stress


BIG = 3.0e38  # clock of an element already queued to yield in this step


class FastState(eqx.Module):
    """Element arrays (flat, index n*M + j), authoritative for elements outside W:
    l_rel f32 (l minus the streamline's strain gamma), clock f32 [tau0]; slot int32 (W
    position, -1 outside); owner int32 (scratch for de-duplicating kick targets).  The
    watch list, stored contiguously (first wlen entries): wi (element index), wl, wc (its
    l_rel and clock, authoritative while it is in W).  Per streamline (float64): gamma
    (strain since the last fold), gref (gamma at the last rebuild), lsum (sum of l_rel).
    margin of the list; the yield queue qpos (W positions) / qty (instants in the step);
    h_prev and the last step's stress jumps per streamline, plain and decayed.  thr / wthr:
    the yield thresholds of the elements / of the W entries (float32), or one scalar for
    all (a uniform law: then nothing per element is stored); a thermal law stores trap
    depths E there.  t_left: time to the thermal horizon [tau0] (inf for athermal laws);
    wq: for a thermal law, the instant in the step a W entry is queued to yield at (a
    queue entry whose instant no longer matches was cancelled by a kick).  jrate (N,):
    the predicted stress-jump rate of each streamline [G/tau0] (an average of the last
    steps' jumps, see ``predict`` in :func:`solve`); jpred (N,): the jumps the last step
    predicted [G].  cpos / cty: a thermal law's second queue (yields added by a step's
    chunks, unsorted, instant inf where taken; length 1 for athermal laws)."""

    l_rel: jax.Array
    clock: jax.Array
    slot: jax.Array
    owner: jax.Array
    wi: jax.Array
    wl: jax.Array
    wc: jax.Array
    wlen: jax.Array
    margin: jax.Array
    gamma: jax.Array
    gref: jax.Array
    lsum: jax.Array
    qpos: jax.Array
    qty: jax.Array
    h_prev: jax.Array
    jump: jax.Array
    jump_w: jax.Array
    key: jax.Array
    thr: jax.Array
    wthr: jax.Array
    t_left: jax.Array
    wq: jax.Array
    jrate: jax.Array
    jpred: jax.Array
    cpos: jax.Array
    cty: jax.Array


def _at(a, i):
    """Threshold(s) at flat positions i (a uniform threshold is a scalar)."""
    return a if a.ndim == 0 else a[i]


def _block(a, start, size):
    return a if a.ndim == 0 else jax.lax.dynamic_slice(a, (start,), (size,))


def _put(a, i, v):
    """a with entries i set to v (out-of-range i dropped); a scalar stays as it is."""
    return a if a.ndim == 0 else a.at[i].set(v, mode="drop")


def _rates(p, st, m, homogeneous, h, predict=False):
    """Streamline rates of an implicit step of length h (h = 0: explicit); with
    ``predict``, the step's stress jumps are taken as h * jrate, implicitly with the rest."""
    sig = p.G * (st.lsum / m + st.gamma)
    if homogeneous:
        return jnp.full_like(sig, p.gdot)
    if predict:
        sig = sig + h * st.jrate
    return force_balance(sig, p.gdot, p.eta, p.G * h)


def readout(p, st, m, homogeneous, predict=False):
    """(Sigma, B): B = var_n(gdot_n)/gdot^2 with the continuous-time rates (see module):
    the implicit rates of the last step, with each of its stress jumps counted at its
    exact decay instead of the implicit weight (and, with ``predict``, the predicted
    jumps of the next step of the same length in the implicit part)."""
    sig = p.G * (st.lsum / m + st.gamma)
    total = total_stress(sig, p.gdot, p.eta)
    if homogeneous:
        return total, jnp.zeros(())
    h = st.h_prev
    jw = st.jump_w - jnp.mean(st.jump_w)
    j = st.jump - jnp.mean(st.jump)
    if predict:
        sig = sig + h * st.jrate
    gd = force_balance(sig, p.gdot, p.eta, p.G * h) - (jw / p.eta - j / (p.eta + p.G * h))
    return total, obs.banding_variance(gd, p.gdot)


def init(p, law, key, n, m, *, pad):
    """The law's start (l and thresholds), fresh Exp(1) clocks, an empty watch list
    (margin 0 forces a rebuild before the first step)."""
    k_l, k_c, k_run = jax.random.split(key, 3)
    s = n * m
    c = s + pad
    l0, thr = law.start(k_l, n, m)
    wthr = thr if thr.ndim == 0 else jnp.zeros((c,), jnp.float32)
    clock = jax.random.exponential(k_c, (s,), dtype=jnp.float32)
    zc = lambda: jnp.zeros((c,), jnp.float32)
    return FastState(
        l_rel=l0, clock=clock, slot=jnp.full((s,), -1, jnp.int32),
        owner=jnp.zeros((s,), jnp.int32), wi=jnp.full((c,), s, jnp.int32), wl=zc(), wc=zc(),
        wlen=jnp.zeros((), jnp.int32), margin=jnp.zeros((n,)), gamma=jnp.zeros((n,)),
        gref=jnp.zeros((n,)), lsum=jnp.sum(l0.reshape(n, m), axis=1, dtype=jnp.float64),
        qpos=jnp.zeros((c,), jnp.int32), qty=zc(), h_prev=jnp.zeros(()),
        jump=jnp.zeros((n,)), jump_w=jnp.zeros((n,)), key=k_run, thr=thr, wthr=wthr,
        t_left=jnp.full((), jnp.inf), wq=zc(), jrate=jnp.zeros((n,)), jpred=jnp.zeros((n,)),
        cpos=jnp.zeros((c if law.thermal else 1,), jnp.int32),
        cty=zc() if law.thermal else jnp.zeros((1,), jnp.float32))
