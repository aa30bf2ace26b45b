"""What the stability analyses share: the cap on predicted B, the comparison of a
slow-shear prediction with its banded runs, the seed offsets and grid buckets."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from .._runtime import padded_length


# The linear prediction of B is followed up to B_CAP and then frozen (a banded run's B
# saturates long before: the linear theory holds for B << 1); beyond it the solve of a
# mode grown by e^40 only costs steps (10^5 at gdot = 0.1, tw = 1e12).
B_CAP = 1e3


def _epm_linear(p, dF, strain, slope):
    """The linear response along the grid: dgamma_n (n, T) of eps d(dgamma)/d gamma =
    -Sigma' dgamma - dF (exponential integration, coefficients frozen on each interval at
    its left end; dgamma = 0 at gamma = 0) and the rates d(dgamma_n)/d gamma_bar (n, T)."""
    eps = p.eta * p.gdot
    h = jnp.diff(strain)
    z = slope[:-1] * h / eps
    decay = jnp.exp(-z)
    phi = jnp.where(jnp.abs(z) > 1e-8, -jnp.expm1(-z) / jnp.where(jnp.abs(z) > 1e-8, z, 1.0), 1.0 - 0.5 * z)

    def step(dg, j):
        # past the peak the mode grows as exp(int |Sigma'| / eps): bounded so it stays finite
        nxt = jnp.clip(dg * decay[j] - dF[:, j] * (h[j] / eps) * phi[j], -1e100, 1e100)
        return nxt, nxt

    _, dgs = jax.lax.scan(step, jnp.zeros(dF.shape[0]), jnp.arange(h.shape[0]))
    dgam = jnp.concatenate([jnp.zeros((dF.shape[0], 1)), dgs.T], axis=1)
    rate = -(slope[None, :] * dgam + dF) / eps
    return dgam, rate


def _freeze_at_cap(banding, dgam):
    """B (..., T) and the linear dgamma (..., N, T) frozen from where B first reaches
    B_CAP (the linear theory holds for B << 1; past it the mode only grows by e^{many})."""
    capped = np.maximum.accumulate(~(banding < B_CAP), axis=-1)
    first = np.where(capped.any(axis=-1), np.argmax(capped, axis=-1), banding.shape[-1] - 1)
    frozen = np.take_along_axis(dgam, first[..., None, None] * np.ones(dgam.shape[:-1] + (1,), int), axis=-1)
    return np.where(capped, B_CAP, banding), np.where(capped[..., None, :], frozen, dgam)


class _MeasuredHeterogeneity:
    """Comparisons of a slow-shear analysis with its banded runs (measured_dgamma,
    measured_strain, strain, strain_peak)."""

    def health(self, **curves):
        """(ok, failure): False and a one-line cause where a computed curve (or the banded
        runs' B) is not finite everywhere; the numbers of the summary then mean nothing."""
        if self.measured_banding is not None:
            curves["measured_banding"] = self.measured_banding
        bad = [name for name, a in curves.items() if not np.all(np.isfinite(np.asarray(a, float)))]
        return not bad, ("non-finite " + ", ".join(bad) if bad else None)

    @staticmethod
    def rms(a):
        """rms over every axis but the last (seeds, streamlines)."""
        return np.sqrt(np.mean(np.asarray(a) ** 2, axis=tuple(range(a.ndim - 1))))

    def rel_err(self, pred, against=None, start=0.2, before=0.15):
        """max |a / pred - 1| over the saves from ``start`` to ``before`` short of the peak,
        a = ``against`` on self.strain (default: the measured rms dgamma of the banded runs,
        on their own saves): how well a prediction of the heterogeneity holds on its way to
        the peak (None without those curves or without a window)."""
        if against is None:
            if self.measured_dgamma is None:
                return None
            s, a = self.measured_strain, self.rms(self.measured_dgamma)
        else:
            s, a = self.strain, np.asarray(against)
        stop = (self.strain_peak if self.strain_peak is not None else float(self.strain[-1])) - before
        want = np.interp(s, self.strain, pred)
        idx = (s >= start) & (s < stop) & (want > 0)
        if not idx.any():
            return None
        return float(np.max(np.abs(a[idx] / want[idx] - 1.0)))

    def holds_until(self, pred, tol=0.25, start=0.2):
        """The strain (from ``start``, before the peak) after which the measured rms dgamma
        leaves the band [1/(1+tol), 1+tol] x ``pred`` for good: the last save within it
        (so early scatter of a few discrete yields does not end the comparison)."""
        if self.measured_dgamma is None:
            return None
        s = self.measured_strain
        meas = self.rms(self.measured_dgamma)
        want = np.interp(s, self.strain, pred)
        stop = self.strain_peak if self.strain_peak is not None else self.strain[-1]
        idx = np.nonzero((s >= start) & (s < stop))[0]
        if idx.size == 0:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            good = np.abs(np.log(meas[idx] / want[idx])) <= np.log1p(tol)
        return float(s[idx[np.nonzero(good)[0][-1]]]) if good.any() else None


def _seed_offsets(n, delta):
    """delta sin(2 pi y_n), y_n = (n + 1/2)/N, minus its mean (what force balance sees)."""
    d = delta * np.sin(2 * np.pi * (np.arange(n) + 0.5) / n)
    return d - d.mean()


# Module-level compiled pieces (parameters as arguments, sizes static), so that a new
# gdot or annealing value reuses them instead of compiling closures over p on every call.

def _streamline_strain(p, st):
    """What the banded runs record at every save: each streamline's strain."""
    return st.gamma


_epm_linear_jit = jax.jit(_epm_linear)


def _bucket(L, base=129):
    """The padded strain-grid length of an SGR analysis (see _runtime.padded_length), so
    that a new window (a new x0, alpha, tw or gdot) reuses a compiled kernel.  The analyses
    are causal along strain, so their first L points do not see the padding."""
    return padded_length(L, base)


def _pad_edge(a, Lb):
    """a (..., L) padded along its last axis to Lb by repeating its last value."""
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[..., -1:], Lb - a.shape[-1], axis=-1)], axis=-1)
