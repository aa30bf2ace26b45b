"""Homogeneous fluidity run against closed forms and an independent quadrature."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy


def _quadrature_sigma(gdot, tw, strain, G=1.0, tau0=1.0, n=400_001):
    """Independent route: tau(t) closed form, sigma by numerically integrating
    sigma(t) = G gdot int_0^t exp(-int_s^t du/tau) ds on a fine trapezoid grid."""
    a = gdot / (1 + gdot * tau0)
    A = 1 / a
    t = np.linspace(0, strain[-1] / gdot, n)
    tau = A + (tw - A) * np.exp(-a * t)
    phi = np.concatenate([[0], np.cumsum(0.5 * (1 / tau[1:] + 1 / tau[:-1]) * np.diff(t))])
    w = np.exp(phi - phi[-1])  # exp(Phi(s) - Phi(T)) scaled to avoid overflow
    inner = np.concatenate([[0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t))])
    sigma = G * gdot * inner * np.exp(phi[-1] - phi)
    return np.interp(strain / gdot, t, sigma)


@pytest.mark.parametrize("gdot,tw", [(1e-3, 1e9), (1e-2, 1e5), (1e-1, 1e12)])
def test_closed_form_matches_quadrature(gdot, tw):
    p = jy.fluidity_params(gdot, tw, eta=0.05)
    strain = np.linspace(0, 25, 251)
    exact = np.asarray(jy.homogeneous_exact(p, jnp.asarray(strain))) - 0.05 * gdot
    quad = _quadrature_sigma(gdot, tw, strain)
    np.testing.assert_allclose(exact[1:], quad[1:], rtol=1e-6)


@pytest.mark.parametrize("gdot,tw", [(1e-3, 1e12), (1e-5, 1e12), (1e-2, 1e6)])
def test_diffrax_homogeneous_matches_closed_form(gdot, tw):
    p = jy.fluidity_params(gdot, tw)
    strain = jy.strain_grid(40.0, 0.05)
    run = jax.jit(jy.solve_homogeneous)(p, strain)
    exact = np.asarray(jy.homogeneous_exact(p, jnp.asarray(strain)))
    assert bool(run.ok)
    assert np.max(np.abs(np.asarray(run.stress) - exact) / exact) < 1e-6


def test_steady_state():
    for gdot in (1e-3, 1e-1):
        p = jy.fluidity_params(gdot, 1e3, eta=0.03)
        ss = float(jy.steady_stress_exact(p))
        assert ss == pytest.approx(1 + gdot + 0.03 * gdot, rel=1e-14)
        late = float(jy.homogeneous_exact(p, jnp.asarray(200.0)))
        assert late == pytest.approx(ss, rel=1e-9)
        res = jy.run_fluidity(gdot, 1e3, homogeneous=True, eta=0.03, strain_max=200.0, dstrain=0.5)
        assert res.summary()["steady_stress"] == pytest.approx(ss, rel=1e-6)


def test_float32_homogeneous_peak_within_1e3_of_float64():
    p = jy.fluidity_params(1e-3, 1e12)
    strain = jy.strain_grid(30.0, 0.01)
    r64 = jy.solve_homogeneous(p, strain)
    r32 = jy.solve_homogeneous(p, strain, dtype=jnp.float32, rtol=1e-6, atol=1e-6)
    assert r32.stress.dtype == jnp.float32
    peak64, peak32 = float(jnp.max(r64.stress)), float(jnp.max(r32.stress))
    assert abs(peak32 - peak64) / peak64 < 1e-3


def test_homogeneous_solvers_agree_and_an_unknown_one_is_refused():
    """Tsit5 (the default) and Kvaerno5 give the closed-form curve (tw = 1e12 at 1e-3,
    an old sample's long loading ramp, on which an uncapped explicit step would jump past
    the peak); an unknown solver is refused in one line."""
    p = jy.fluidity_params(1e-3, 1e12)
    strain = jy.strain_grid(30.0, 0.01)
    exact = np.asarray(jy.homogeneous_exact(p, strain))
    for solver, tol in (("tsit5", 1e-8), ("kvaerno5", 1e-6)):
        r = jy.solve_homogeneous(p, strain, solver=solver)
        assert np.max(np.abs(np.asarray(r.stress) - exact)) < tol * exact.max(), solver
    with pytest.raises(ValueError, match="solver must be one of tsit5, kvaerno5"):
        jy.solve_homogeneous(p, strain, solver="rk4")


def test_kernels_refuse_float32_and_run_functions_scope_float64():
    p = jy.fluidity_params(1e-2, 1e6)
    strain = jy.strain_grid(1.0, 0.1)
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="float64"):
            jy.solve_banded(p, jax.random.PRNGKey(0), strain, streamlines=8)
        with pytest.raises(ValueError, match="float64"):
            jy.solve_homogeneous(p, strain)
        r = jy.run_fluidity(1e-3, 1e12, homogeneous=True, strain_max=5.0)
        assert r.stress.dtype == np.float64 and not jax.config.jax_enable_x64
    finally:
        jax.config.update("jax_enable_x64", True)
    # float32 would lose the ageing term at tau = 1e12: the scoped run equals the float64 one
    ref = jy.run_fluidity(1e-3, 1e12, homogeneous=True, strain_max=5.0)
    np.testing.assert_array_equal(r.stress, ref.stress)


def test_homogeneous_gradient_matches_finite_difference():
    """The homogeneous peak is differentiable in (gdot, tw): autodiff vs central FD."""
    strain = jnp.asarray(jy.strain_grid(30.0, 0.01))

    def peak(logtw):
        p = jy.FluidityParams(gdot=1e-3, tw=10.0**logtw)
        return jnp.max(jy.solve_homogeneous(p, strain).stress)

    g = jax.grad(peak)(9.0)
    h = 1e-4
    fd = (peak(9.0 + h) - peak(9.0 - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-3)
