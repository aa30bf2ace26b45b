"""Planar shear between plates, written once for every model and stepper.

Force balance (inertialess, Sigma uniform in y), with the solvent viscosity eta:

    Sigma = sigma_n + eta gdot_n,   mean_n gdot_n = gdot   =>
    gdot_n = gdot + (mean(sigma) - sigma_n) / eta,   Sigma = mean(sigma) + eta gdot.

Treated implicitly over a step of length h (the stress responds elastically, G gdot_n h,
within the step) the denominator becomes eta + G h: ``compliance = G h``.

Streamline coupling of the ensembles: a yield of size l on streamline n moves one element
on each of n-1, n, n+1 (periodic in y) by w l (-1, +2, -1).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

KICK_OFFSETS = np.array([-1, 0, 1], np.int32)
KICK_WEIGHTS = np.array([-1.0, 2.0, -1.0])


def force_balance(sigma, gdot, eta, compliance=0.0):
    """Local shear rates gdot_n [1/tau0] (last axis: y) from the elastoplastic stresses
    sigma_n [G] at imposed mean rate gdot; compliance = G*h for a step implicit over h."""
    return gdot + (jnp.mean(sigma, axis=-1, keepdims=True) - sigma) / (eta + compliance)


def total_stress(sigma, gdot, eta):
    """Sigma = mean_y sigma + eta gdot [G]."""
    return jnp.mean(sigma, axis=-1) + eta * gdot


def kick_rows(row, n):
    """(k, 3) streamlines kicked by yields on streamlines ``row`` (k,): n-1, n, n+1 mod N."""
    return (row[:, None] + KICK_OFFSETS[None, :].astype(row.dtype)) % n


def kick_sizes(w, l_y):
    """(k, 3) strain changes w l (-1, +2, -1) of the kicked elements for yields of size l_y (k,)."""
    return w * l_y[:, None] * KICK_WEIGHTS[None, :].astype(jnp.result_type(l_y))
