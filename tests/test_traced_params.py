"""Parameters built the documented way (``Model.params``, ``fluidity_params``, ...) trace:
jax.grad, jit and vmap pass through them, concrete values are still refused in one line,
and a traced value out of range is an error when it runs, never a silent NaN."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy

# (model, gdot, annealing, strain window and points): each model's homogeneous curve
# (fluidity: the ODE; EPM: the master equation; SGR ageing: the renewal curve)
CASES = [("fluidity", 1e-2, 1e4, 12.0, 121), ("epm", 1e-2, 0.05, 4.0, 81), ("sgr-age", 1e-2, 1e4, 4.0, 81)]


@pytest.mark.parametrize("name, gdot, a0, smax, n", CASES, ids=[c[0] for c in CASES])
def test_grad_of_the_homogeneous_peak_through_model_params(name, gdot, a0, smax, n):
    """d(peak)/d(log annealing) by jax.grad through Model.params against a central
    difference of the same function (step 1e-3 in log: truncation ~1e-7 relative, far
    below the 1e-4 tolerance), the grid's argmax the same at both ends."""
    m = jy.get_model(name)
    strain = jnp.linspace(0.0, smax, n)

    def peak(log_a):
        return jnp.max(m.solve_homogeneous(m.params(gdot, jnp.exp(log_a)), strain).stress)

    with jy._runtime.x64():
        x = jnp.float64(np.log(a0))
        g = float(jax.jit(jax.grad(peak))(x))
        h = 1e-3
        fd = (float(peak(x + h)) - float(peak(x - h))) / (2 * h)
    assert np.isfinite(g) and abs(g) > 1e-6
    assert abs(g - fd) <= 1e-4 * abs(fd), (g, fd)


def test_vmap_and_jit_over_constructors():
    """vmap over fluidity_params, epm_params and sgr_params gives the values a loop of
    concrete calls gives; concrete bad values are still a ValueError naming the argument."""
    tws = jnp.array([1e2, 1e4, 1e6])
    with jy._runtime.x64():
        v = jax.vmap(lambda tw: jy.fluidity_params(1e-3, tw, eta=0.1).tw * 2.0)(tws)
        np.testing.assert_allclose(np.asarray(v), 2.0 * np.asarray(tws))
        v = jax.jit(jax.vmap(lambda lt: jy.epm_params(1e-2, lt).ltilde))(jnp.array([0.01, 0.1]))
        np.testing.assert_allclose(np.asarray(v), [0.01, 0.1])
        v = jax.vmap(lambda x: jy.sgr_params(1e-2, 1e4, protocol="age", x=x).x)(jnp.array([0.3, 0.6]))
        np.testing.assert_allclose(np.asarray(v), [0.3, 0.6])
    with pytest.raises(ValueError, match=r"tw must be in \[0.001"):
        jy.fluidity_params(1e-3, 0.0)
    with pytest.raises(ValueError, match="ltilde must be in"):
        jy.epm_params(1e-2, -1.0)
    with pytest.raises(ValueError, match="tw must be <="):
        jy.sgr_params(1e-2, 1e200, protocol="age", x=0.3)


@pytest.mark.parametrize("build, bad, match", [
    (lambda v: jy.fluidity_params(1e-3, v).tw, -1.0, "tw must be finite and in"),
    (lambda v: jy.fluidity_params(v, 1e4).gdot, jnp.nan, "gdot must be finite and in"),
    (lambda v: jy.epm_params(1e-2, v).ltilde, 0.0, "ltilde must be finite and in"),
    (lambda v: jy.sgr_params(1e-2, v, protocol="age", x=0.3).tw, 1e200, "tw must be <= tau0 exp"),
    (lambda v: jy.sgr_params(1e-2, protocol="quench", x0=v).x0, 0.5, "x0 must be finite and in"),
], ids=["fluidity-tw", "fluidity-gdot", "epm-ltilde", "sgr-age-tw", "sgr-quench-x0"])
def test_traced_values_out_of_range_fail_when_they_run(build, bad, match):
    with jy._runtime.x64():
        f = jax.jit(build)
        good = {"tw must be finite and in": 1e4, "gdot must be finite and in": 1e-3,
                "ltilde must be finite and in": 0.1, "tw must be <= tau0 exp": 1e4,
                "x0 must be finite and in": 2.0}[match]
        assert np.isfinite(float(f(good)))
        with pytest.raises(Exception, match=match):
            jax.block_until_ready(f(bad))
