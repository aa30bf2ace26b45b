"""Our EPM scheme (method="fast", jaxyield._epm_fast): invariants of the active set, exact
in-step cascades, batching, and agreement with the paper's scheme / itself at other steps."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import _ensemble_fast as F
from jaxyield import epm
from jaxyield.epm import solve_epm

N, M = 8, 400
S = N * M
PAD = 1024


@pytest.fixture(scope="module")
def kernels():
    p = jy.epm_params(1e-2, 0.0562)
    reb = jax.jit(lambda p, st, wt, mf: F.rebuild(p, st, M, wt, mf, block=PAD))
    stp = jax.jit(lambda p, st, h, hom: F.step(p, epm.epm_law(p), st, h, M, hom, block=PAD, chunk=64), static_argnums=3)
    return p, reb, stp


def merged(st):
    """Element values with the watch list written back (what the state means)."""
    l, c = np.asarray(st.l_rel).copy(), np.asarray(st.clock).copy()
    wl = int(st.wlen)
    wi = np.asarray(st.wi)[:wl]
    l[wi], c[wi] = np.asarray(st.wl)[:wl], np.asarray(st.wc)[:wl]
    return l, c, wi


def test_active_set_invariants_through_the_yield_wave(kernels):
    """Stepping as solve() does, through the first yield wave and the flow after it: no
    element outside W is ever above threshold, every queued yield is done (no sentinel
    clock left), W has no duplicates and slot/wi agree, and the float64 streamline sums
    equal the element sums."""
    p, reb, stp = kernels
    st = F.init(p, epm.epm_law(p), jax.random.PRNGKey(5), N, M, pad=PAD)
    lc = float(p.lc)
    dl_max, t, checked = 2.5e-3, 0.0, 0
    while t * float(p.gdot) < 2.0:
        sig = np.asarray(st.lsum) / M + np.asarray(st.gamma)
        d = np.max(np.abs(sig - sig.mean()))
        h = min(2.0, dl_max / (float(p.gdot) + d / float(p.eta)))  # conservative explicit bound
        gd = np.asarray(F._rates(p, st, M, False, h))
        if np.any(np.abs(np.asarray(st.gamma) + gd * h - np.asarray(st.gref)) >= np.asarray(st.margin)):
            st = reb(p, st, 200, 8 * np.maximum(np.abs(gd) * h, 1e-4))
        st, ok = stp(p, st, jnp.asarray(h), False)
        t += h
        assert bool(ok)
        l, c, wi = merged(st)
        x = l.reshape(N, M) + np.asarray(st.gamma)[:, None]
        outside = np.ones(S, bool)
        outside[wi] = False
        assert not np.any((np.abs(x.ravel()) > lc) & outside)
        assert not np.any(c > 1e30)
        assert len(np.unique(wi)) == len(wi)
        slot = np.asarray(st.slot)
        assert np.array_equal(slot[wi], np.arange(len(wi))) and np.all(slot[outside] < 0)
        np.testing.assert_allclose(l.reshape(N, M).sum(1), np.asarray(st.lsum), atol=1e-3)
        checked += int(np.sum(np.abs(x) > lc))
    assert checked > 100  # the wave really passed through the active set


def _cascade_state(p, clock_nb):
    """N = 3, M = 1: the middle element sits above threshold with clock 0.3; its
    neighbours sit just inside -l_c, so the yield's kicks -w l push them past threshold."""
    st = F.init(p, epm.epm_law(p), jax.random.PRNGKey(0), 3, 1, pad=PAD)
    lc = float(p.lc)
    l0 = jnp.array([-lc + 0.01, lc + 1e-4, -lc + 0.01], jnp.float32)
    clock = jnp.array([clock_nb, 0.3, clock_nb], jnp.float32)
    st = eqx.tree_at(lambda s: (s.l_rel, s.clock, s.lsum), st,
                     (l0, clock, l0.astype(jnp.float64)))
    return st


@pytest.mark.parametrize("clock_nb, yields", [(0.2, True), (0.8, False)])
def test_kicked_neighbours_yield_inside_the_same_step(clock_nb, yields):
    """The middle element yields at t = 0.3 of a step h = 1 (homogeneous rates, gdot tiny);
    its kicks put both neighbours above threshold at t = 0.3.  With clocks 0.2 they must
    yield at t = 0.5, inside the same step (reset near 0); with clocks 0.8 they must still
    be above threshold with 0.1 of clock left."""
    p = jy.epm_params(1e-6, 0.1)
    st = _cascade_state(p, clock_nb)
    st = F.rebuild(p, st, 1, 3, 1e-2)
    st, ok = F.step(p, epm.epm_law(p), st, jnp.asarray(1.0), 1, True, block=PAD, chunk=64)
    assert bool(ok)
    l, c, _ = merged(st)
    lc = float(p.lc)
    if yields:
        assert np.all(np.abs(l[[0, 2]]) < 0.3), l
    else:
        assert np.all(np.abs(l[[0, 2]]) > lc), l
        np.testing.assert_allclose(c[[0, 2]], 0.1, atol=1e-5)
    assert abs(l[1]) < 0.3  # the middle one yielded (and took a +2 w l kick back)


@pytest.fixture(scope="module")
def strain():
    return jnp.linspace(0.0, 1.6, 161)


def test_vmap_equals_loop_and_keys_are_deterministic(strain):
    """Bit-identical: the batching rule runs members one after another through the same
    compiled code as a lone run."""
    one = lambda g, lt, k: solve_epm(jy.EPMParams(g, lt), k, strain, streamlines=N,
                                     elements=M, method="fast")
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    g = jnp.array([1e-2, 3e-3, 1e-2])
    lt = jnp.array([0.0562, 0.1, 0.2])
    batch = jy.epm_jit(jax.vmap(one))(g, lt, keys)
    single = jy.epm_jit(one)
    for i in range(3):
        r = single(g[i], lt[i], keys[i])
        assert np.array_equal(np.asarray(r.stress), np.asarray(batch.stress[i]))
        assert np.array_equal(np.asarray(r.banding), np.asarray(batch.banding[i]))
    again = single(g[0], lt[0], keys[0])
    assert np.array_equal(np.asarray(again.stress), np.asarray(batch.stress[0]))
    assert not np.array_equal(np.asarray(batch.stress[0]), np.asarray(single(g[0], lt[0], keys[1]).stress))


@pytest.mark.slow
def test_same_curve_at_long_and_short_steps():
    """The step is limited by accuracy, not stability: h_max = 10 and h_max = 0.25 give
    the same mean Sigma(gamma) within sampling error (homogeneous ensemble with coupling,
    whose seed scatter is small), at every saved strain."""
    k = 6
    kw = dict(homogeneous=True, method="fast", streamlines=N, elements=2000, seeds=k,
              strain_max=2.5, dstrain=0.01)
    a = jy.run_epm(3e-3, 0.1, seed=1, h_max=10.0, **kw)
    b = jy.run_epm(3e-3, 0.1, seed=2, h_max=0.25, **kw)
    sa, sb = np.asarray(a.stress), np.asarray(b.stress)
    se = np.sqrt(sa.var(0, ddof=1) / k + sb.var(0, ddof=1) / k) + 1e-4
    z = np.abs(sa.mean(0) - sb.mean(0)) / se
    assert np.max(z) < 5.0, (np.max(z), a.strain[np.argmax(z)])
    assert np.all(a.ok) and np.all(b.ok)
    assert int(np.max(a.n_steps)) < int(np.max(b.n_steps)) / 2


def test_fast_gets_cheap_where_the_paper_scheme_is_dear():
    """Step counts: at gdot = 1e-4 the paper's Dt = 0.05 needs 2e4 steps per unit strain;
    ours is set by dl_max per streamline (~400-1000)."""
    r = jy.run_epm(1e-4, 0.3, streamlines=N, elements=M, strain_max=0.8, dstrain=0.02)
    assert np.all(r.finished)  # a window on the rise (status WINDOW): the step count is what counts
    assert int(r.n_steps[0]) < 0.8 / 1e-4 / 0.05 / 10


@pytest.mark.parametrize("h", [0.01, 1.0, 10.0])
def test_predicted_jumps_make_a_steady_band_a_fixed_point(h):
    """Closed form: a steady band (streamline rates gd*, stress deficits eta (gd* - gdot),
    jumps cancelling the loading, jump rate -G gd*) is carried at exactly gd* by a step
    of any length when the jumps are predicted; without the prediction the implicit
    force balance slows the band's excess rate by eta / (eta + G h)."""
    with jax.enable_x64(True):
        p = jy.epm_params(1e-3, 0.1, eta=0.05)
        n = 4
        gd_star = 1e-3 * jnp.array([4.0, 0.0, 0.0, 0.0])
        sigma = 1.0 - p.eta * (gd_star - p.gdot)           # deficits relative to the mean
        st = F.init(p, epm.epm_law(p), jax.random.PRNGKey(0), n, 8, pad=64)
        st = eqx.tree_at(lambda s: (s.lsum, s.gamma, s.jrate), st,
                         (jnp.zeros(n), sigma / p.G, -p.G * gd_star))
        hh = jnp.asarray(h)
        with_pred = F._rates(p, st, 8, False, hh, predict=True)
        without = F._rates(p, st, 8, False, hh)
        np.testing.assert_allclose(np.asarray(with_pred), np.asarray(gd_star), rtol=0, atol=1e-12)  # round-off of O(1) stresses / (eta + G h)
        slowed = p.gdot + (gd_star - p.gdot) * p.eta / (p.eta + p.G * hh)
        np.testing.assert_allclose(np.asarray(without), np.asarray(slowed), rtol=0, atol=1e-12)
        if h >= 1.0:  # the band then runs far below its rate without the prediction
            assert np.max(np.abs(np.asarray(without) - np.asarray(gd_star))) > 1e-5


@pytest.mark.parametrize("size", [7, 32, 1000, 1024, 40_000])
def test_compaction_helpers_against_numpy(size):
    """The stepper's prefix sums, ranks, row counts and packed compaction (its own
    replacements for jnp.cumsum / jnp.nonzero) against numpy, at sizes below, at and
    past one and two levels of 32-blocks, at densities from sparse to full."""
    rng = np.random.default_rng(size)
    for dens in (0.0, 0.03, 0.5, 1.0):
        y = rng.random(size) < dens
        x = rng.integers(0, 33, size).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(F._prefix_sum(jnp.asarray(x))), np.cumsum(x))
        np.testing.assert_array_equal(np.asarray(F._ranks(jnp.asarray(y))), np.cumsum(y))
        q, = F._append(3, jnp.asarray(y), (jnp.full(size + 5, -1, jnp.int32), jnp.arange(size, dtype=jnp.int32)))
        q = np.asarray(q)
        k = int(y.sum())
        np.testing.assert_array_equal(q[3:3 + k], np.nonzero(y)[0])
        assert np.all(q[:3] == -1) and np.all(q[3 + k:] == -1)
        rows = 5
        mask = rng.random((rows, size)) < dens
        np.testing.assert_array_equal(np.asarray(F._row_counts(jnp.asarray(mask))), mask.sum(axis=1))
        out = jnp.full(rows * size + 2048, 7, jnp.int32)
        idx, count = F._compact_words(F._pack(jnp.asarray(mask).ravel()), rows * size, out, 256)
        found = np.nonzero(mask.ravel())[0]
        assert int(count) == found.size
        np.testing.assert_array_equal(np.asarray(idx)[:found.size], found)
