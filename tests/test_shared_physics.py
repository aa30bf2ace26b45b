"""The physics every stepper shares (jaxyield._flow) and the invariants it must keep:
kick geometry, force balance, conservation by the diffusion term."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import _ensemble_fast as F
from jaxyield import epm
from jaxyield._flow import force_balance, kick_rows, kick_sizes
from jaxyield.fluidity import _laplacian_zero_flux

W = 0.05
LY = 1.6  # yield size used below (just above l_c = sqrt 2)


def test_kick_rows_and_sizes_wrap_periodically():
    n = 5
    rows = np.asarray(kick_rows(jnp.array([0, 2, 4], jnp.int32), n))
    np.testing.assert_array_equal(rows, [[4, 0, 1], [1, 2, 3], [3, 4, 0]])
    np.testing.assert_allclose(np.asarray(kick_sizes(W, jnp.array([LY]))), [[-W * LY, 2 * W * LY, -W * LY]])


def _expected_row_change(n, row):
    """Change of each streamline's strain sum for one yield of size LY on ``row``: the
    element resets (-LY) and takes nothing else; +2 w l goes to an element of the same
    streamline, -w l to one element of each neighbour (periodic)."""
    d = np.zeros(n)
    d[row] += -LY + 2 * W * LY
    d[(row - 1) % n] += -W * LY
    d[(row + 1) % n] += -W * LY
    return d


@pytest.mark.parametrize("row", [0, 2, 4])
def test_kick_geometry_in_the_paper_stepper(row):
    """One element of streamline ``row`` yields (l = LY, clock runs out this step): the
    streamline sums change by the reset, +2 w l on the same streamline and -w l on each
    neighbour, wrapping at n = 0 and N - 1."""
    n, m = 5, 16
    p = epm.epm_params(1e-9, 1e-6, w=W)
    s = epm.epm_init(p, jax.random.PRNGKey(1), n, m, 0.05)
    l = np.zeros((n, m), np.float32)
    clock = np.full((n, m), 10**6, np.int32)
    l[row, 3], clock[row, 3] = LY, 1
    before = l.sum(1).astype(float)
    s = epm.EPMState(jnp.asarray(l), jnp.asarray(clock), jnp.zeros(n), jnp.asarray(before), s.key)
    s1, ok = epm.paper_step(p, s, 0.05, homogeneous=True)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(s1.lsum) - before, _expected_row_change(n, row), atol=1e-6)
    elem = np.asarray(s1.l_rel, float)
    assert abs(elem[row, 3]) < 2.1 * W * LY  # reset to 0 (plus at most its own +2wl kick)
    np.testing.assert_allclose(elem.sum(1) - before, _expected_row_change(n, row), atol=1e-6)


@pytest.mark.parametrize("row", [0, 4])
def test_kick_geometry_in_the_fast_stepper(row):
    n, m = 5, 16
    p = jy.epm_params(1e-9, 1e-6, w=W)
    st = F.init(p, epm.epm_law(p), jax.random.PRNGKey(2), n, m, pad=1024)
    l = np.zeros(n * m, np.float32)
    clock = np.full(n * m, 1e6, np.float32)
    l[row * m + 3], clock[row * m + 3] = LY, 1e-3
    st = eqx.tree_at(lambda t: (t.l_rel, t.clock, t.lsum), st,
                     (jnp.asarray(l), jnp.asarray(clock), jnp.asarray(l.reshape(n, m).sum(1), jnp.float64)))
    st = F.rebuild(p, st, m, 64, 1e-2)
    st, ok = F.step(p, epm.epm_law(p), st, jnp.asarray(1.0), m, True, block=1024, chunk=64)
    assert bool(ok)
    before = l.reshape(n, m).sum(1)
    np.testing.assert_allclose(np.asarray(st.lsum) - before, _expected_row_change(n, row), atol=1e-6)


def test_force_balance_keeps_the_mean_rate_and_uniform_total_stress():
    """Explicit and implicit (compliance G h): mean_n gdot_n = gdot to round-off, and
    Sigma = sigma_n + eta gdot_n is uniform when compliance = 0."""
    rng = np.random.default_rng(0)
    sigma = jnp.asarray(rng.normal(1.0, 0.3, size=(3, 40)))
    for comp in (0.0, 0.5, 30.0):
        gd = np.asarray(force_balance(sigma, 1e-3, 0.05, comp))
        np.testing.assert_allclose(gd.mean(-1), 1e-3, rtol=0, atol=1e-13)
    total = np.asarray(sigma) + 0.05 * np.asarray(force_balance(sigma, 1e-3, 0.05))
    np.testing.assert_allclose(total, np.broadcast_to(total[:, :1], total.shape), rtol=1e-13)


def test_mean_streamline_strain_follows_the_imposed_strain_at_every_save():
    """Paper EPM scheme, banded: the streamline strains gamma_n, read at every save through
    the observe hook, average to the imposed strain (force balance keeps mean gdot_n = gdot)."""
    p = jy.epm_params(1e-2, 0.1)
    strain = jy.strain_grid(1.6, 0.02)
    c, gam = jax.jit(lambda k: jy.solve_epm(p, k, strain, method="paper", streamlines=6, elements=400,
                                            observe=lambda q, s: s.gamma))(jax.random.PRNGKey(4))
    gam = np.asarray(gam)
    assert int(c.status) == jy.Status.OK
    assert np.std(gam[-1]) > 1e-4  # the streamlines did shear differently (yields happened)
    np.testing.assert_allclose(gam.mean(1), strain[1:], rtol=0, atol=1e-9)


def test_zero_flux_diffusion_conserves_the_integral_of_tau():
    """sum_i (d_y^2 tau)_i Dy = 0 for any tau: the walls let nothing through."""
    rng = np.random.default_rng(1)
    for n in (4, 17, 300):
        tau = jnp.asarray(10 ** rng.uniform(0, 12, size=n))
        lap = np.asarray(_laplacian_zero_flux(tau, n))
        assert abs(lap.sum() / n) < 1e-12 * np.abs(lap).max()


def test_fast_ensemble_step_advances_the_mean_streamline_strain_by_gdot_h():
    """Banded fast step (implicit force balance over h): the streamline strains differ, and
    their mean advances by exactly gdot*h."""
    n, m = 6, 64
    p = jy.epm_params(1e-2, 0.3, w=W)
    st = F.init(p, epm.epm_law(p), jax.random.PRNGKey(3), n, m, pad=1024)
    st = F.rebuild(p, st, m, 64, 0.05)
    for h in (0.5, 3.0):
        st1, ok = F.step(p, epm.epm_law(p), st, jnp.asarray(h), m, False, block=1024, chunk=64)
        dg = np.asarray(st1.gamma) - np.asarray(st.gamma)
        assert bool(ok) and np.std(dg) > 1e-4  # the streamlines sheared differently
        np.testing.assert_allclose(dg.mean(), 1e-2 * h, rtol=1e-12)
