"""The native yield queues (jaxyield._native, C++ through XLA's FFI), thermal and athermal,
against the bookkeeping the rest of the stepper relies on, and against the pure-XLA
chunked queue in distribution, one step at a time from the same state."""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import _ensemble, _native, epm, sgr
from jaxyield import _ensemble_fast as F
from jaxyield._runtime import x64

# The kernel is built at install (setup.py); only a package installed without it on purpose
# (JAXYIELD_NATIVE=0) skips these tests, and there the XLA queue is tested elsewhere.
pytestmark = pytest.mark.skipif(not _native.installed() and os.environ.get("JAXYIELD_NATIVE") == "0",
                                reason="installed without the native kernel (JAXYIELD_NATIVE=0)")

N, M, BLOCK, CHUNK = 8, 2000, 1024, 256
H = 4.0  # tau0: one step of a young sample yields a few percent of its elements


def test_the_installed_kernel_is_agings_default_with_the_same_step_settings():
    assert _native.installed() and _native.available(), _native.why_unavailable()
    assert _native.build_info()["path"].startswith(os.path.dirname(_native.__file__))
    assert F.resolve_queue("auto") and F.resolve_queue("native") and not F.resolve_queue("xla")
    r = jy.run("sgr", 1e-2, 1e3, protocol="age", streamlines=4, elements=500, strain_max=0.2)
    assert r.finished.all() and r.config["queue"] == "native"  # a window on the rise: WINDOW
    # the config records the step settings that ran: ageing's, whichever queue
    assert {k: r.config[k] for k in sgr.AGE_FAST_DEFAULTS} == sgr.AGE_FAST_DEFAULTS
    age = sgr.sgr_params(1e-2, 1e3, protocol="age", x=0.3)
    assert sgr.AGE_FAST_DEFAULTS["lag_max"] < sgr.FAST_DEFAULTS["lag_max"]
    assert sgr.fast_config(age, {}) == dict(sgr.AGE_FAST_DEFAULTS, queue="native")
    assert sgr.fast_config(age, {"queue": "xla"}) == dict(sgr.AGE_FAST_DEFAULTS, queue="xla")
    assert sgr.fast_config(age, {"lag_max": 0.01, "queue": None})["lag_max"] == 0.01
    assert sgr.fast_config(sgr.sgr_params(1e-2, 1.5, protocol="quench"), {"queue": None}) == dict(
        sgr.FAST_DEFAULTS, queue="native")
    with pytest.raises(ValueError, match="queue must be one of"):
        F.resolve_queue("gpu")
    with pytest.raises(ValueError, match="does not apply to method paper"):
        jy.run("sgr", 1e-2, 1.5, protocol="quench", method="paper", queue="native", streamlines=4, elements=500)


def test_the_athermal_models_run_the_native_queue_by_default():
    """The EPM and SGR's athermal protocols take the native queue by default and record it;
    a law the kernel does not know (no native rebirth rule) is refused on it in one line."""
    r = jy.run("epm", 1e-2, 0.1, streamlines=4, elements=500, strain_max=1.0)
    assert r.finished.all() and r.config["queue"] == "native", r.config
    assert jy.run("epm", 1e-2, 0.1, streamlines=4, elements=500, strain_max=1.0, queue="xla").config["queue"] == "xla"
    q = jy.run("sgr", 1e-2, 1.5, protocol="quench", streamlines=4, elements=500, strain_max=1.0)
    assert q.finished.all() and q.config["queue"] == "native", q.config
    with pytest.raises(ValueError, match="does not apply to method master"):
        jy.run("epm", 1e-2, 0.1, homogeneous=True, method="master", queue="xla")

    class Custom(epm.GaussianStart):
        native_rebirth = None

    p = epm.epm_params(1e-2, 0.1)
    with pytest.raises(ValueError, match="does not apply to Custom"):
        F.solve(p, Custom(p.ltilde, p.lc), jax.random.PRNGKey(0), jnp.linspace(0.0, 0.1, 3), 4, 100, False,
                queue="native")


def test_auto_takes_the_xla_queue_off_the_cpu(monkeypatch):
    """On an accelerator (here: the default backend made to say gpu) the CPU kernel cannot
    run: auto takes the XLA queue with the same settings, native is a one-line error."""
    monkeypatch.setattr(_native.jax, "default_backend", lambda: "gpu")
    assert not _native.available() and "default backend is gpu" in _native.why_unavailable()
    age = sgr.sgr_params(1e-2, 1e3, protocol="age", x=0.3)
    assert sgr.fast_config(age, {}) == dict(sgr.AGE_FAST_DEFAULTS, queue="xla")
    with pytest.raises(ValueError, match="queue='native' is unavailable here: it runs on the CPU"):
        F.resolve_queue("native")


@pytest.fixture(scope="module")
def young():
    """A young sample (t_w = 10, x = 0.3) after one rebuild: (params, law, state), and a
    jitted step(state, key words, native) -> (state, ok)."""
    with x64():
        p = sgr.sgr_params(1e-2, 10.0, protocol="age", x=0.3)
        law = sgr.sgr_law(p)
        st = F.init(p, law, jax.random.PRNGKey(3), N, M, pad=max(BLOCK, 3 * CHUNK))
        m_floor = jnp.full((N,), 8 * p.gdot * H)
        st = jax.jit(lambda s: F.rebuild(p, s, M, 4 * BLOCK, m_floor, block=BLOCK, law=law, t_h=8 * H))(st)

        def step(s, words, native):
            s = eqx.tree_at(lambda t: t.key, s, words)
            return F.step(p, law, s, jnp.float64(H), M, False, block=BLOCK, chunk=CHUNK, native=native)

        fns = {nat: _ensemble.epm_jit(lambda s, w, nat=nat: step(s, w, nat)) for nat in (True, False)}
        yield p, law, st, fns


def _element_strains(st):
    """Every element's l_rel with the watch list's entries (authoritative there) put back."""
    l = np.asarray(st.l_rel).copy()
    wlen = int(st.wlen)
    l[np.asarray(st.wi)[:wlen]] = np.asarray(st.wl)[:wlen]
    return l


def _check_books(st):
    """The bookkeeping after steps: there were yields, each streamline's lsum equals the sum
    over its elements, slot and the watch list point at each other, the list's clocks are
    finite and non-negative.  Returns those clocks."""
    assert float(jnp.sum(jnp.abs(st.jump))) > 0
    rows = _element_strains(st).reshape(N, M).astype(np.float64).sum(axis=1)
    np.testing.assert_allclose(np.asarray(st.lsum), rows, rtol=0, atol=2e-3)
    wlen = int(st.wlen)
    wi, slot = np.asarray(st.wi)[:wlen], np.asarray(st.slot)
    np.testing.assert_array_equal(slot[wi], np.arange(wlen))
    assert np.sum(slot >= 0) == wlen
    wc = np.asarray(st.wc)[:wlen]
    assert np.all(np.isfinite(wc)) and np.all(wc >= 0)
    return wc


def test_native_step_keeps_the_books(young):
    """After native steps: each streamline's running sum of strains (lsum, updated from the
    step's jumps) equals the sum over its elements; slot and the watch list point at each
    other; clocks are finite and non-negative; trap depths stay positive."""
    p, law, st, fns = young
    with x64():
        for i in range(3):
            st, ok = fns[True](st, jax.random.key_data(jax.random.PRNGKey(100 + i)).astype(jnp.uint32))
            assert bool(ok)
        _check_books(st)
        assert np.all(np.asarray(st.clock) >= 0)
        assert np.all(np.asarray(st.wthr)[:int(st.wlen)] > 0) and np.all(np.asarray(st.thr) > 0)


def test_native_and_xla_queues_agree_step_by_step(young):
    """One step from the same state with 160 keys per queue: the mean stress-jump strain of
    each streamline (yields and their kicks) agrees within 4 standard errors, and so does
    the total yielded strain (standard error about 0.2% of it).  The two queues differ only
    in the random streams and in the chunked queue's cut.  This caught a bias of the XLA
    queue once: a member whose queued yield a kick cancelled, and which was
    then decided not to yield, kept the stale instant, so a later kick in the same step
    left its clock alone; the XLA queue yielded 1.1% less strain here (z = -4.8 at 96
    keys)."""
    p, law, st, fns = young
    keys = 160
    with x64():
        out = {}
        for nat in (True, False):
            jumps = []
            for i in range(keys):
                words = jax.random.key_data(jax.random.PRNGKey(1000 * nat + i)).astype(jnp.uint32)
                s2, ok = fns[nat](st, words)
                assert bool(ok)
                jumps.append(np.asarray(s2.jump))
            out[nat] = np.array(jumps)
    a, b = out[True], out[False]
    se = np.sqrt(a.var(axis=0, ddof=1) / keys + b.var(axis=0, ddof=1) / keys)
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 4 * se + 1e-9), (a.mean(0), b.mean(0), se)
    ta, tb = a.sum(1), b.sum(1)
    assert abs(ta.mean() - tb.mean()) < 4 * np.sqrt(ta.var(ddof=1) / keys + tb.var(ddof=1) / keys)
    assert np.all(ta < 0)  # yields release strain


@pytest.fixture(scope="module", params=["epm", "sgr-quench"])
def athermal(request):
    """A poorly annealed athermal sample (EPM l~ = 0.5: a twentieth of the elements start
    above threshold; SGR quenched from x0 = 1.1 and strained by 1: a twentieth of the traps
    too shallow to hold it) after one rebuild:
    (params, law, state, jitted step(state, key words, native) -> (state, ok)).  The XLA
    queue takes chunks of one: the native queue's rule, so only the random streams differ."""
    with x64():
        if request.param == "epm":
            p = epm.epm_params(1e-2, 0.5)
            law = epm.epm_law(p)
        else:
            p = sgr.sgr_params(1e-2, 1.1, protocol="quench")
            law = sgr.sgr_law(p)
        h = 0.5
        st = F.init(p, law, jax.random.PRNGKey(5), N, M, pad=max(BLOCK, 3 * CHUNK))
        if request.param != "epm":  # sheared by a strain of 1 with no yields: the shallowest traps above threshold
            l_rel = st.l_rel + 1.0
            st = eqx.tree_at(lambda t: (t.l_rel, t.lsum), st,
                             (l_rel, jnp.sum(l_rel.reshape(N, M), axis=1, dtype=jnp.float64)))
        m_floor = jnp.full((N,), 0.05)
        st = jax.jit(lambda s: F.rebuild(p, s, M, 4 * BLOCK, m_floor, block=BLOCK, law=law))(st)

        def step(s, words, native):
            s = eqx.tree_at(lambda t: t.key, s, words)
            return F.step(p, law, s, jnp.float64(h), M, False, block=BLOCK, chunk=1 if not native else CHUNK,
                          native=native)

        fns = {nat: _ensemble.epm_jit(lambda s, w, nat=nat: step(s, w, nat)) for nat in (True, False)}
        yield p, law, st, fns


def test_native_athermal_step_keeps_the_books(athermal):
    """After native athermal steps: lsum equals the sum over each streamline's elements,
    slot and the watch list point at each other, clocks are finite and non-negative (or
    the queued mark cleared), per-element thresholds positive."""
    p, law, st, fns = athermal
    with x64():
        for i in range(3):
            st, ok = fns[True](st, jax.random.key_data(jax.random.PRNGKey(200 + i)).astype(jnp.uint32))
            assert bool(ok)
        wc = _check_books(st)
        assert np.all(wc < 0.5 * F.BIG)  # nothing left marked as queued
        if np.ndim(st.wthr):
            assert np.all(np.asarray(st.wthr)[:int(st.wlen)] > 0)


def test_the_simd_passes_of_phase_one_agree_to_the_bit_with_the_scalar_one(athermal, monkeypatch):
    """Three native athermal steps with phase 1's pass forced scalar, SSE2 and AVX2 (where
    the CPU has them; JAXYIELD_NATIVE_SIMD, read at each call): the same state to the bit,
    watch list, clocks and stress jumps included."""
    p, law, st0, fns = athermal
    out = {}
    with x64():
        for simd in ("scalar", "sse2", "avx2"):
            monkeypatch.setenv("JAXYIELD_NATIVE_SIMD", simd)
            st = st0
            for i in range(3):
                st, ok = fns[True](st, jax.random.key_data(jax.random.PRNGKey(700 + i)).astype(jnp.uint32))
                assert bool(ok)
            out[simd] = [np.asarray(x) for x in jax.tree.leaves(st)]
    assert int(st0.wlen) >= 64  # the passes run on full vectors
    for simd in ("sse2", "avx2"):
        for a, b in zip(out["scalar"], out[simd]):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("fold_at, w_target", [(0.25, 1), (1e-4, 4 * BLOCK)])
def test_the_native_rebuild_gives_the_xla_rebuilds_list_to_the_bit(athermal, fold_at, w_target, monkeypatch):
    """After three native steps, one rebuild each way, with each streamline's own margin
    (w_target 1) or the margins widened to the ceiling, and without or with the fold
    (fold_at 1e-4: due, and taken in the native pass): the same
    element arrays, watch list, slots, margins and strains to the bit, the streamlines'
    float64 sums within rounding; the same with the native passes forced scalar."""
    p, law, st, fns = athermal
    with x64():
        for i in range(3):
            st, ok = fns[True](st, jax.random.key_data(jax.random.PRNGKey(900 + i)).astype(jnp.uint32))
        m_floor = jnp.linspace(0.01, 0.09, N)
        reb = {nat: jax.jit(lambda s, nat=nat: F.rebuild(p, s, M, w_target, m_floor, block=BLOCK, law=law,
                                                          fold_at=fold_at, native=nat)) for nat in (True, False)}
        want = reb[False](st)
        for simd in ("avx2", "scalar"):
            monkeypatch.setenv("JAXYIELD_NATIVE_SIMD", simd)
            got = reb[True](st)
            wlen = int(want.wlen)
            assert int(got.wlen) == wlen > 30
            for f in ("l_rel", "clock", "slot", "thr", "margin", "gamma", "gref"):
                np.testing.assert_array_equal(np.asarray(getattr(got, f)), np.asarray(getattr(want, f)), err_msg=f)
            for f in ("wi", "wl", "wc") + (("wthr",) if np.ndim(want.wthr) else ()):
                np.testing.assert_array_equal(np.asarray(getattr(got, f))[:wlen], np.asarray(getattr(want, f))[:wlen],
                                              err_msg=f)
            np.testing.assert_allclose(np.asarray(got.lsum), np.asarray(want.lsum), rtol=1e-12)
        assert (fold_at < 1e-3) == bool(np.any(np.asarray(want.lsum) != np.asarray(st.lsum)))
        assert len(set(np.round(np.asarray(want.margin), 9))) == (N if w_target == 1 else 1)


def test_native_and_xla_athermal_queues_agree_step_by_step(athermal):
    """One step from the same state, 96 keys a queue: each streamline's mean stress-jump
    strain, the total strain released and the watch list's length agree within 4 standard
    errors (a false alarm about once in 16000 a quantity); the step yields, and kicked
    outsiders join the list."""
    p, law, st, fns = athermal
    keys = 96
    with x64():
        out = {}
        for nat in (True, False):
            rows = []
            for i in range(keys):
                words = jax.random.key_data(jax.random.PRNGKey(3000 + 1000 * nat + i)).astype(jnp.uint32)
                s2, ok = fns[nat](st, words)
                assert bool(ok)
                rows.append(np.concatenate([np.asarray(s2.jump), [float(s2.wlen)]]))
            out[nat] = np.array(rows)
    a, b = out[True], out[False]
    a = np.concatenate([a, a[:, :N].sum(1, keepdims=True)], axis=1)
    b = np.concatenate([b, b[:, :N].sum(1, keepdims=True)], axis=1)
    se = np.sqrt(a.var(axis=0, ddof=1) / keys + b.var(axis=0, ddof=1) / keys)
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 4 * se + 1e-9), ((a.mean(0) - b.mean(0)) / (se + 1e-12))
    assert np.all(np.abs(a[:, :N]).sum(1) > 0) and a[:, N].mean() > int(st.wlen)  # yields; kicked outsiders joined


SWEEP_KW = dict(protocol="age", tw=[1e3], seeds=1, streamlines=4, elements=500, strain_max=0.2, progress=False)


def test_a_sweep_stores_the_queue_it_ran(tmp_path):
    """A phase-diagram store records the step settings as physics and the queue each run
    took as a record; other step settings are refused in one line."""
    ds = jy.phase_diagram("sgr", [1e-2], store=tmp_path / "s", **SWEEP_KW)
    assert ds.attrs["option_queue"] == "native" and bool(np.isfinite(ds.max_stress).all())
    assert ds.attrs["option_lag_max"] == sgr.AGE_FAST_DEFAULTS["lag_max"]
    with pytest.raises(ValueError, match="other settings.*lag_max"):
        jy.phase_diagram("sgr", [1e-2], store=tmp_path / "s", lag_max=2.5e-3, **SWEEP_KW)


@pytest.mark.slow
def test_a_sweep_resumed_on_the_other_queue_reuses_its_runs_and_says_which_ran(tmp_path):
    """Resuming with the other queue reuses the stored runs (same law) and the store says
    which queues ran."""
    jy.phase_diagram("sgr", [1e-2], store=tmp_path / "s", **SWEEP_KW)
    again = jy.phase_diagram("sgr", [1e-2, 2e-2], store=tmp_path / "s", queue="xla", **SWEEP_KW)
    assert again.attrs["n_reused"] == 1 and again.attrs["n_computed"] == 1
    assert again.attrs["option_queue"] == "native,xla"


AGREE_SEEDS = 48


@pytest.mark.slow
@pytest.mark.parametrize("tw", [1e2, 1e4])
def test_native_and_xla_runs_agree_in_distribution(tw):
    """Whole runs, both queues, the same point and default settings, 48 seeds each (N = 4,
    M = 500, gdot = 1e-2, x = 0.3; a young and an old sample): the peak stress, its strain
    and S_max agree within 4 combined standard errors (a false alarm about once in 16000 a
    quantity).  The power, from the measured spreads: a shift of 5.6 se is caught 95 times
    in 100, i.e. 1.8% (t_w = 1e2) and 0.9% (1e4) of the peak stress, 5.9% and 2.0% of its
    strain, 18% and 22% of S_max.  Measured: |z| <= 0.92 at both points."""
    kw = dict(protocol="age", streamlines=4, elements=500, seeds=AGREE_SEEDS)
    out = {}
    for q in ("native", "xla"):
        r = jy.run("sgr", 1e-2, tw, queue=q, seed=11 if q == "native" else 12, **kw)
        assert r.ok.all() and r.config["queue"] == q, r.status
        stress, strain = np.asarray(r.stress), np.asarray(r.strain)
        out[q] = dict(peak=stress.max(axis=-1), strain_pk=strain[stress.argmax(axis=-1)],
                      S_max=np.asarray(r.observables()["S_max"]))
    for name in out["native"]:
        a, b = out["native"][name], out["xla"][name]
        se = np.hypot(a.std(ddof=1), b.std(ddof=1)) / np.sqrt(AGREE_SEEDS)
        assert abs(a.mean() - b.mean()) < 4 * se, (tw, name, a.mean(), b.mean(), se)
