"""Banding-allowed fluidity runs: structure, limits, convergence, determinism, hard cases."""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

import jaxyield as jy
from jaxyield._structured import StructuredSolver
from jaxyield.fluidity import _cells, _laplacian_zero_flux, _slow_vf

GRID = 48  # small grid shared by the tests below so compiled functions are reused
STRAIN_MAX = 40.0  # common window (and seeds=3): the banded runs below share one compiled function


def _stage_state(n):
    p = jy.fluidity_params(1e-2, 1e6, l0=0.05)
    y = jnp.stack([jnp.linspace(0.1, 2.0, n) + 0.05 * jnp.sin(jnp.arange(n)),
                   jnp.log(jnp.linspace(1e3, 1e5, n))])
    return p, y, (p, jnp.cos(jnp.pi * _cells(n)))


def _dense_check(op, solver, b):
    """The solver's solution and transposed solution against a dense LU of ``op``."""
    # the dense reference in one compiled program (eagerly, some 170 small ones: 11 s)
    M = np.asarray(eqx.filter_jit(lambda o: o.as_matrix())(op))

    @eqx.filter_jit
    def solve(o, b):
        state = solver.init(o, {})
        return solver.compute(state, b, {})[0], solver.compute(solver.transpose(state, {})[0], b, {})[0]

    x, xt = solve(op, b)
    flat = lambda t: np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(t)])
    np.testing.assert_allclose(flat(x), np.linalg.solve(M, flat(b)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(flat(xt), np.linalg.solve(M.T, flat(b)), rtol=1e-10, atol=1e-12)


def test_structured_solver_matches_dense_lu(stage_solve):
    n = 9
    p, y, args = _stage_state(n)
    c = 3.0
    op = lx.linearise(lx.JacobianLinearOperator(lambda z, a: z - c * _slow_vf(0.0, y + z, args), jnp.zeros_like(y)))
    b = jnp.asarray(np.random.default_rng(0).normal(size=(2, n)))
    _dense_check(op, StructuredSolver(), b)


@pytest.fixture(params=["native", "xla"])
def stage_solve(request, monkeypatch):
    """The stage solve's two paths: the native kernels (where available) and XLA's."""
    from jaxyield import _native, _structured

    if request.param == "native" and not _native.available():
        pytest.skip(f"the native kernels are not available here: {_native.why_unavailable()}")
    if request.param == "xla":
        monkeypatch.setattr(_structured, "_native_lu", lambda dtype: False)
    return request.param


@pytest.mark.parametrize("dw", [0.7, -0.3])
def test_structured_solver_on_a_drift_and_diffusion_stage_matches_dense_lu(dw, stage_solve):
    """The tuple operator of an implicit stage of MultiTerm(ODETerm, ControlTerm) with
    additive noise, as diffrax forms it: unknowns (f, g), y = y0 + a (h f + dW g)."""
    n = 9
    p, y, args = _stage_state(n)
    a, h = 0.43, 2.0
    g0 = jnp.stack([jnp.zeros((n,)), 0.1 * jnp.cos(jnp.arange(n))])

    def residual(fg, _):
        f, g = fg
        return f - _slow_vf(0.0, y + a * (h * f + dw * g), args), g - g0

    op = lx.linearise(lx.JacobianLinearOperator(residual, (jnp.zeros_like(y), g0)))
    rng = np.random.default_rng(1)
    b = (jnp.asarray(rng.normal(size=(2, n))), jnp.asarray(rng.normal(size=(2, n))))
    _dense_check(op, StructuredSolver(), b)
    # the stage coefficient 0 (a step's start): the identity, without products
    eye = lx.linearise(lx.JacobianLinearOperator(lambda fg, _: (fg[0] - _slow_vf(0.0, y, args), fg[1] - g0),
                                                 (jnp.zeros_like(y), g0)))
    _dense_check(eye, StructuredSolver(identity=jnp.array(True)), b)
    _dense_check(eye, StructuredSolver(identity=jnp.array(False)), b)


def _tridiagonal_batch(rng, b, n, interchange):
    """b random tridiagonal systems (lo, d, up, rhs) and their dense matrices; with
    ``interchange`` the sub-diagonal dominates, so that partial pivoting swaps rows."""
    lo, d, up = (rng.normal(size=(b, n)) for _ in range(3))
    if interchange:
        lo *= 10.0
    else:
        d += 4.0 * np.sign(d)
    lo[:, 0], up[:, -1] = 0.0, 0.0
    dense = np.zeros((b, n, n))
    i = np.arange(n)
    dense[:, i, i] = d
    dense[:, i[1:], i[:-1]] = lo[:, 1:]
    dense[:, i[:-1], i[1:]] = up[:, :-1]
    return lo, d, up, dense


@pytest.mark.parametrize("interchange", [False, True])
def test_native_stage_solve_matches_dense_solves_of_a_batch(interchange):
    """The native factorisation and solve of the stage operator S + u w^T (sigma rows
    diagonal, tau rows a tridiagonal), batch members interleaved, against numpy's dense
    solves of each member; with and without row interchanges."""
    from jaxyield import _native

    if not _native.available():
        pytest.skip(f"the native kernels are not available here: {_native.why_unavailable()}")
    rng = np.random.default_rng(3)
    b, n = 5, 11
    lo, schur, up, tri = _tridiagonal_batch(rng, b, n, interchange)
    dss, dst, dts = rng.uniform(1.0, 2.0, (b, n)), rng.normal(size=(b, n)), rng.normal(size=(b, n))
    u, w, r = (rng.normal(size=(b, 2, n)) for _ in range(3))
    ratio = dts / dss
    # S: [[diag(dss), diag(dst)], [diag(dts), T + diag(ratio dst)]], so that its tau block's
    # Schur complement is T (the factorised tridiagonal)
    S = np.zeros((b, 2 * n, 2 * n))
    i = np.arange(n)
    S[:, i, i], S[:, i, n + i], S[:, n + i, i] = dss, dst, dts
    S[:, n:, n:] = tri
    S[:, n + i, n + i] += ratio * dst
    fac = jax.jit(_native.struct_factor)(lo, schur, up)
    assert bool(np.any(np.asarray(fac)[:, 4] != 0)) == interchange
    su = jax.jit(_native.struct_solve)(fac, ratio, dss, dst, w, np.zeros_like(u), np.ones(b), u)
    den = 1.0 + np.sum(w * np.asarray(su), axis=(1, 2))
    x = jax.jit(jax.vmap(_native.struct_solve))(fac, ratio, dss, dst, w, su, den, r)
    for k in range(b):
        M = S[k] + np.outer(u[k].ravel(), w[k].ravel())
        np.testing.assert_allclose(np.asarray(su[k]).ravel(), np.linalg.solve(S[k], u[k].ravel()), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(x[k]).ravel(), np.linalg.solve(M, r[k].ravel()), rtol=1e-10, atol=1e-12)


def test_the_native_stage_solve_is_the_cpus_alone():
    """On the CPU the stage solve lowers to the native kernels (no LAPACK gtsv); lowered
    for CUDA the same program holds no CPU custom call (cuSPARSE's tridiagonal solve)."""
    from jaxyield import _native
    from jaxyield._structured import _factor, _probe, _solve_m

    if not _native.available():
        pytest.skip(f"the native kernels are not available here: {_native.why_unavailable()}")
    n = 9
    p, y, args = _stage_state(n)
    op = lx.linearise(lx.JacobianLinearOperator(lambda z, a: z - 3.0 * _slow_vf(0.0, y + z, args), jnp.zeros_like(y)))
    fn = jax.jit(lambda b: _solve_m(_factor(_probe(op)), b))
    b = jnp.ones((2, n))
    from test_accelerator_path import _targets

    cpu = _targets(fn.lower(b).as_text())
    cuda = _targets(jax.export.export(fn, platforms=["cuda"])(b).mlir_module())
    assert {"jaxyield_struct_solve", "jaxyield_struct_factor"} <= cpu and not [t for t in cpu if "gtsv" in t], cpu
    assert not [t for t in cuda if "jaxyield" in t] and "cusparse_gtsv2_ffi" in cuda, cuda


def test_laplacian_second_order():
    """Cell-centred zero-flux Laplacian of cos(pi y): error falls 4x per halving of Dy."""
    errs = []
    for n in (16, 32, 64):
        y = (np.arange(n) + 0.5) / n
        lap = np.asarray(_laplacian_zero_flux(jnp.cos(jnp.pi * jnp.asarray(y)), n))
        errs.append(np.max(np.abs(lap + np.pi**2 * np.cos(np.pi * y))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 2.0) < 0.1), orders


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_noise_off_stays_homogeneous_and_equals_homogeneous_variant(method):
    p = jy.fluidity_params(1e-2, 1e8, delta=0.0)
    res = jy.run_fluidity(1e-2, 1e8, delta=0.0, grid=GRID, method=method, seeds=3, strain_max=STRAIN_MAX)
    exact = np.asarray(jy.homogeneous_exact(p, res.strain))
    # Identical cells stay identical up to round-off, which the banding instability
    # amplifies (B = 1 corresponds to a stress difference of eta*gdot = 5e-4).
    assert np.max(np.asarray(res.banding)) < 1e-5
    rel = np.max(np.abs(np.asarray(res.stress[0]) - exact)) / np.max(exact)
    assert rel < (1e-5 if method == "fast" else 5e-4), rel


def test_paper_scheme_first_order_in_time():
    p = jy.fluidity_params(1e-2, 1e4, delta=0.0)
    strain = jy.strain_grid(10.0, 0.1)
    exact = np.asarray(jy.homogeneous_exact(p, jnp.asarray(strain)))
    key = jax.random.PRNGKey(0)
    errs = []
    for dt in (0.4, 0.2, 0.1):
        run = jax.jit(lambda q: jy.solve_banded(q, key, strain, grid=4, method="paper", dt=dt))(p)
        errs.append(np.max(np.abs(np.asarray(run.stress) - exact)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 1.0) < 0.15), orders


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_euler_scheme_first_order_in_steps():
    """Drift-implicit Euler: error ~ 1 / (number of steps) as the tolerance tightens."""
    p = jy.fluidity_params(1e-2, 1e8, delta=0.0)
    strain = jy.strain_grid(30.0, 0.05)
    exact = np.asarray(jy.homogeneous_exact(p, jnp.asarray(strain)))
    key = jax.random.PRNGKey(0)
    errs, steps = [], []
    for rtol in (1e-4, 1e-5, 1e-6):
        run = jax.jit(lambda q: jy.solve_banded(q, key, strain, grid=4, rtol=rtol, scheme="euler"))(p)
        errs.append(np.max(np.abs(np.asarray(run.stress) - exact)))
        steps.append(int(run.n_steps))
    order = -np.polyfit(np.log(steps), np.log(errs), 1)[0]
    assert 0.75 < order < 1.5, (order, errs, steps)


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_kvaerno5_scheme_error_follows_tolerance():
    """The default fast scheme (5th-order ESDIRK): error against the closed form falls
    with the tolerance and stays below ~10 rtol x peak."""
    p = jy.fluidity_params(1e-2, 1e8, delta=0.0)
    strain = jy.strain_grid(30.0, 0.05)
    exact = np.asarray(jy.homogeneous_exact(p, jnp.asarray(strain)))
    key = jax.random.PRNGKey(0)
    errs = []
    for rtol in (1e-3, 1e-4, 1e-6):
        run = jax.jit(lambda q: jy.solve_banded(q, key, strain, grid=4, rtol=rtol))(p)
        errs.append(np.max(np.abs(np.asarray(run.stress) - exact)) / exact.max())
        assert errs[-1] < 10 * rtol, (rtol, errs[-1])
    assert errs[2] < errs[0]


def test_grid_convergence_second_order():
    """Same noise path on every grid (one kick per step): B_max converges at 2nd order."""
    kw = dict(seeds=1, method="paper", strain_max=14.0, l0=0.05)
    b = [float(jy.run_fluidity(1e-2, 1e6, grid=n, **kw).observables()["B_max"][0])
         for n in (8, 16, 32)]
    ratio = abs(b[0] - b[1]) / abs(b[1] - b[2])
    assert 2.8 < ratio < 5.5, (b, ratio)




def test_ductile_and_brittle():
    duct = jy.run_fluidity(1e-3, 1e6, grid=GRID, seeds=3, strain_max=STRAIN_MAX)
    brit = jy.run_fluidity(1e-3, 1e12, grid=GRID, seeds=3, strain_max=STRAIN_MAX)
    assert bool(np.all(duct.ok)) and bool(np.all(brit.ok))
    assert np.all(np.asarray(duct.observables()["B_max"]) < 1.0)
    assert np.all(np.asarray(brit.observables()["B_max"]) > 100.0)
    hom = np.asarray(jy.homogeneous_exact(brit.params, brit.strain))
    drop = np.min(np.asarray(brit.stress) - hom, axis=-1)
    assert np.all(drop < -5.0), drop  # banded stress falls far below the homogeneous one
    assert brit.compile_s == 0.0  # reused the ductile run's executable


def test_vmap_equals_loop_paper_scheme_exactly():
    res = jy.run_fluidity(1e-2, 1e9, grid=GRID, seeds=3, seed=7, method="paper", strain_max=14.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    one = jax.jit(lambda k: jy.solve_banded(res.params, k, res.strain, grid=GRID, method="paper"))
    for i in range(3):
        np.testing.assert_allclose(np.asarray(one(keys[i]).banding), np.asarray(res.banding[i]),
                                   rtol=1e-9, atol=1e-8)  # B is a difference of stresses


def test_vmap_equals_loop_fast_within_tolerance_and_keys_are_deterministic():
    # Under vmap the batched Newton loop runs until every member converges, so members
    # can take slightly different steps than alone: agreement is to solver tolerance.
    res = jy.run_fluidity(1e-3, 1e6, grid=GRID, seeds=3, seed=7, strain_max=STRAIN_MAX)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    one = jax.jit(lambda k: jy.solve_banded(res.params, k, np.asarray(res.strain), grid=GRID, rtol=1e-5))
    for i in range(3):
        r = one(keys[i])
        np.testing.assert_allclose(np.asarray(r.stress), np.asarray(res.stress[i]), rtol=1e-4)
        np.testing.assert_allclose(np.asarray(r.banding), np.asarray(res.banding[i]), atol=1e-2)
    again = jy.run_fluidity(1e-3, 1e6, grid=GRID, seeds=3, seed=7, strain_max=STRAIN_MAX)
    np.testing.assert_array_equal(np.asarray(again.stress), np.asarray(res.stress))
    other = jy.run_fluidity(1e-3, 1e6, grid=GRID, seeds=3, seed=8, strain_max=STRAIN_MAX)
    assert not np.allclose(np.asarray(other.banding), np.asarray(res.banding), atol=1e-2)


def test_no_recompilation_for_new_parameter_values():
    a = jy.run_fluidity(3e-3, 1e10, grid=GRID, seeds=3, strain_max=STRAIN_MAX)
    b = jy.run_fluidity(2e-2, 1e7, eta=0.03, l0=2e-3, delta=0.02, grid=GRID, seeds=3,
                        strain_max=STRAIN_MAX)
    assert b.compile_s == 0.0
    assert not np.allclose(np.asarray(a.stress), np.asarray(b.stress))
    h1 = jy.run_fluidity(1e-3, 1e9, homogeneous=True, strain_max=STRAIN_MAX)
    h2 = jy.run_fluidity(1e-4, 1e11, homogeneous=True, strain_max=STRAIN_MAX)
    assert h2.compile_s == 0.0
    assert abs(h1.summary()["peak_stress"] - h2.summary()["peak_stress"]) > 0.1


@pytest.mark.parametrize("gdot,tw,kw", [
    (1e-5, 1e12, {}),            # slowest shear: a 4e6 time-unit run
    (1e-3, 1e12, {"eta": 0.01}),  # faster force-balance mode
    (1e-3, 1e12, {"l0": 1e-4}),   # weak diffusion: strongest banding
])
def test_hard_cases_run_clean(gdot, tw, kw):
    res = jy.run_fluidity(gdot, tw, grid=GRID, seeds=3, strain_max=STRAIN_MAX, **kw)
    s = res.summary()
    assert s["ok"]
    assert np.all(np.isfinite(np.asarray(res.stress))) and np.all(np.isfinite(np.asarray(res.banding)))
    hom = np.asarray(jy.homogeneous_exact(res.params, res.strain))
    # Before banding sets in the banded curve follows the homogeneous one.
    early = np.asarray(res.strain) < 0.5 * s["strain_at_peak"]
    assert np.max(np.abs(np.asarray(res.stress)[:, early] - hom[early])) < 1e-2 * np.max(hom)
    assert np.all(res.status == jy.Status.OK) and s["n_failed"] == 0
    # banding can only lower the stress below the homogeneous curve's peak
    assert np.all(np.max(res.stress, axis=1) < np.max(hom) * (1 + 1e-3))


WINDOW = (0.2, 2.5)  # elastic regime at gdot = 1e-2, tw = 1e8: B is the noise floor


def _floor(res):
    return np.asarray(res.banding)[:, (res.strain > WINDOW[0]) & (res.strain < WINDOW[1])].ravel()


def test_noise_floor_of_banding_paper_scheme_matches_discrete_ou():
    """Early on B is the range across y of the noise-driven rate fluctuation
    zeta*cos(pi y)/eta.  The paper's scheme realises zeta as the AR(1) process
    z' = (1 - lambda dt) z + r delta gdot sqrt(dt) (lambda = G/eta, r ~ U(-1/2, 1/2)), whose
    stationary variance is c^2/(lambda (2 - lambda dt)), c^2 = (delta gdot)^2/12; for a
    Gaussian-like zeta, E B = 2 cos(pi/2N) sqrt(2/pi) std(zeta)/(eta gdot)."""
    gdot, eta, n, dt = 1e-2, 0.05, GRID, 0.01
    res = jy.run_fluidity(gdot, 1e8, streamlines=n, seeds=2, method="paper", strain_max=3.0)
    b = _floor(res)
    lam = 1.0 / eta
    std_zeta = 0.01 * gdot / np.sqrt(12.0) / np.sqrt(lam * (2.0 - lam * dt))
    expect = 2 * np.cos(np.pi / (2 * n)) * np.sqrt(2 / np.pi) * std_zeta / (eta * gdot)
    se = b.std(ddof=1) / np.sqrt(b.size)
    assert abs(b.mean() - expect) < 4 * se, (b.mean(), expect, se)


def test_noise_floor_of_banding_fast_matches_paper_scheme_at_small_dt():
    """Ours (the fast mode eliminated, its statistics added back) against an independent
    reference: the paper's scheme at dt = 0.0025, with its O(dt) variance inflation
    1/(1 - lambda dt/2) (1.3% in std here) divided out."""
    gdot, eta, dt = 1e-2, 0.05, 0.0025
    fast = _floor(jy.run_fluidity(gdot, 1e8, streamlines=GRID, seeds=3, strain_max=STRAIN_MAX))
    ref = _floor(jy.run_fluidity(gdot, 1e8, streamlines=GRID, seeds=4, method="paper", dt=dt,
                                 strain_max=3.0)) * np.sqrt(1.0 - dt / eta / 2.0)
    se = np.sqrt(fast.var(ddof=1) / fast.size + ref.var(ddof=1) / ref.size)
    assert abs(fast.mean() - ref.mean()) < 4 * se, (fast.mean(), ref.mean(), se)


def _kvaerno5_run():
    import jaxyield.fluidity as F

    with jax.enable_x64(True):
        p = jy.fluidity_params(1e-2, 1e8)
        strain = F.strain_grid(8.0)
        return jax.block_until_ready(jax.jit(lambda k: F.solve_banded(p, k, strain, streamlines=16))(jax.random.PRNGKey(4)))


def test_kvaerno5_stages_reuse_the_steps_jacobian(monkeypatch):
    """StageChord: one structured probe a step (the second stage's; the step start's
    operator is the identity and costs none)."""
    import jaxyield._structured as S

    calls = {"probe": 0}
    probe = S._probe_pair

    def counted(op):
        jax.debug.callback(lambda: calls.__setitem__("probe", calls["probe"] + 1))
        return probe(op)

    monkeypatch.setattr(S, "_probe_pair", counted)
    run = _kvaerno5_run()
    assert calls["probe"] == int(run.n_steps) > 10, (calls, int(run.n_steps))


@pytest.mark.slow
def test_kvaerno5_stages_on_the_steps_jacobian_agree_with_fresh_ones(monkeypatch):
    """optimistix's Chord, which probes again at every stage, gives the same curve within
    the step tolerance."""
    import optimistix as optx

    import jaxyield.fluidity as F

    reused = _kvaerno5_run()
    monkeypatch.setattr(F, "StageChord", optx.Chord)
    fresh = _kvaerno5_run()
    np.testing.assert_allclose(np.asarray(reused.stress), np.asarray(fresh.stress), rtol=1e-4)
