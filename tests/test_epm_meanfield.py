"""Deterministic homogeneous EPM with coupling kicks (jaxyield._epm_meanfield)."""

import math

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield._epm_meanfield import (
    _grid,
    kick_operator,
    meanfield_curve,
    meanfield_solve,
    renewal_oscillations,
)

LC = math.sqrt(2.0)


def test_w0_equals_master_equation():
    """w = 0: the scheme is exact on the lattice but for the linear deposition of the reborn
    mass, so |Sigma - master| = O(dl^2).  Measured ~47 dl^2 (max at the first yield pulse,
    strain ~ l_c); tolerance 100 dl^2 (2e-4 at dl = l_c/1000) and the error must fall by
    > 3x when dl halves.  The grids coincide (dl = l_c/n, saved every 10 cells)."""
    gdot, lt, gmax = 1e-2, 0.1, 6.0
    errs = []
    for n in (1000, 2000):
        h = LC / n
        g_ref, S_ref = jy.master_equation_curve(gdot, lt, gmax, eta=0.05, n_per_lc=n)
        g, S = meanfield_curve(gdot, lt, gmax, w=0.0, dt=h / gdot, dstrain=10 * h)
        m = min(len(S), len(S_ref[::10]))
        np.testing.assert_allclose(np.asarray(g)[:m], np.asarray(g_ref)[::10][:m], atol=1e-12)
        err = float(np.max(np.abs(np.asarray(S)[:m] - np.asarray(S_ref)[::10][:m])))
        assert err < 100 * h * h, (n, err)
        errs.append(err)
    assert errs[1] < errs[0] / 3.0, errs


def test_kick_operator_conserves_and_matches_direct_shift():
    """Mass and int l P are conserved exactly; a single yielding cell of mass m gives
    exp(m (T - 3)) P, T P = P(l - 2 w x) + 2 P(l + w x) (linear interpolation), x its
    release position (checked against the power series of T applied by np.interp)."""
    gdot, w = 1e-2, 0.05
    c = _grid(gdot, None, w, 1.0, 1.0, None, 1.0)
    l = c["l"]
    rng = np.random.default_rng(0)
    # random smooth-ish density inside |l| < 2 (well inside the grid) plus noise
    P = np.exp(-0.5 * ((l - 0.4) / 0.5) ** 2) * (1 + 0.5 * rng.random(l.size))
    P[np.abs(l) > 2.0] = 0.0
    P /= P.sum()
    above = np.abs(l) > LC
    m = np.where(above, rng.random(l.size), 0.0) * P * 0.1
    Pn, lost = kick_operator(P, m, gdot=gdot, w=w)
    Pn = np.asarray(Pn)
    assert abs(float(lost)) < 1e-12  # FFT round-off in the padding only
    assert abs(Pn.sum() - P.sum()) < 1e-12
    assert abs((l * Pn).sum() - (l * P).sum()) < 1e-12
    assert Pn.min() > -1e-15
    assert np.abs(Pn - P).max() > 1e-8  # the kicks did something
    # one yielding cell vs a direct interpolated shift
    j = int(np.argmax(l > LC + 0.05))
    m1 = np.zeros_like(P)
    m1[j] = 1e-3
    x = c["x_a"][j]
    Pn1 = np.asarray(kick_operator(P, m1, gdot=gdot, w=w)[0])
    def T(p):
        return np.interp(l - 2 * w * x, l, p) + 2 * np.interp(l + w * x, l, p)

    direct, term = np.zeros_like(P), P.copy()
    for n in range(6):
        direct += term
        term = 1e-3 * T(term) / (n + 1)
    direct *= math.exp(-3e-3)
    np.testing.assert_allclose(Pn1, direct, rtol=0, atol=1e-15)
    # first order alone would be wrong by ~ (3e-3)^2/2 * P: the test can tell
    first = P * (1 - 3e-3) + 1e-3 * T(P)
    assert np.abs(first - Pn1).max() > 1e-9


def test_mass_conserved_and_w0_is_plain():
    r = meanfield_solve(1e-2, 0.1, 5.0, w=0.05)
    assert np.max(np.abs(np.asarray(r["mass"]) - 1.0)) < 1e-9
    assert abs(float(r["lost"])) < 1e-9
    # the kicks change the curve after the first yields, not before
    S0 = np.asarray(meanfield_curve(1e-2, 0.1, 5.0, w=0.0)[1])
    S1 = np.asarray(r["Sigma"])
    g = np.asarray(r["strain"])
    assert np.max(np.abs(S1 - S0)[g < 0.5]) < 1e-12
    assert np.max(np.abs(S1 - S0)) > 1e-2


def test_dt_convergence():
    """Halving dt (and dl = gdot dt) changes Sigma by < 5e-4 at dt = 0.05 and the change
    shrinks by > 1.6x from dt = 0.25 -> 0.1 -> 0.05 (dstrain fixes dt = 0.2 -> 0.25; the
    kick/yield split is first order; measured 1.09e-3 then 3.7e-4, 2.9x)."""
    gdot, lt, gmax = 1e-2, 0.1, 3.0
    S = [np.asarray(meanfield_curve(gdot, lt, gmax, w=0.05, dt=dt)[1]) for dt in (0.2, 0.1, 0.05)]
    d1 = np.max(np.abs(S[1] - S[0]))
    d2 = np.max(np.abs(S[2] - S[1]))
    assert d2 < 5e-4, d2
    assert d2 < d1 / 1.6, (d1, d2)


REF = {  # N=20 x M=20000..80000 homogeneous ensemble, w = 0.05, 2 seeds
    0.1: {"S_max": 3.64, "peak": 1.183, "steady": 0.7052, "decay": 0.762},
    0.0562: {"S_max": 6.62, "peak": 1.270, "steady": 0.7051, "decay": 0.770},
    0.3: {"S_max": 0.82, "peak": 0.892, "steady": 0.7056, "decay": 0.755},
}
TOL = {"S_max": 0.15, "peak": 0.005, "steady": 0.002, "decay": 0.02}


@pytest.mark.parametrize("lt", [0.1, pytest.param(0.0562, marks=pytest.mark.slow),
                                pytest.param(0.3, marks=pytest.mark.slow)])  # ~5 s each
def test_reference_ensemble(lt):
    gdot = 1e-2
    g, S = meanfield_curve(gdot, lt, 20.0, w=0.05)
    a = renewal_oscillations(g, S, gdot)
    a["S_max"] = float(np.max(-np.diff(S) / np.diff(g)))
    assert a["decay_windows"] >= 8
    for k, tol in TOL.items():
        assert abs(a[k] - REF[lt][k]) < tol, (k, a[k], REF[lt][k])


def test_ltilde_traceable_and_bad_sizes():
    f = jax.jit(lambda lt: meanfield_curve(1e-2, lt, 0.5, w=0.05)[1])
    S = f(jnp.float64(0.1))
    np.testing.assert_allclose(S, meanfield_curve(1e-2, 0.1, 0.5, w=0.05)[1], atol=1e-13)
    for kw in ({"gdot": 0.0}, {"gdot": -1e-2}, {"strain_max": 0.0}, {"dt": 0.9},
               {"w": 0.6}, {"gdot": float("nan")}):
        args = {"gdot": 1e-2, "ltilde": 0.1, "strain_max": 1.0}
        args.update(kw)
        with pytest.raises(ValueError):
            meanfield_curve(args.pop("gdot"), args.pop("ltilde"), args.pop("strain_max"), **args)
    with pytest.raises(ValueError):
        jax.jit(lambda gd: meanfield_curve(gd, 0.1, 1.0)[1])(1e-2)


def test_run_epm_meanfield_method_is_this_curve():
    """run_epm(homogeneous=True, method="meanfield") is the deterministic coupled limit,
    on the banded runs' save grid, with the model's status and summary."""
    r = jy.run_epm(1e-2, 0.1, homogeneous=True, method="meanfield", strain_max=2.0)
    g, S = meanfield_curve(1e-2, 0.1, 2.0, w=0.05)
    np.testing.assert_array_equal(r.stress[0], np.asarray(S))
    np.testing.assert_array_equal(r.strain, np.asarray(g))
    assert r.summary()["method"] == "meanfield" and r.ok.all()
