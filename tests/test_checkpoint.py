import json
import os
import signal
import time

import numpy as np
import pytest

from jaxyield.checkpoint import PointStore, deferred_interrupt

META = dict(elements=2000, seeds=2, method="fast", sizes=(20, 2000))


def test_round_trip(tmp_path):
    store = PointStore(tmp_path, META)
    k = store.key(gdot=1e-4, ltilde=0.0562)
    assert not store.has(k)
    stress = np.random.default_rng(0).normal(size=(2, 7))
    store.save(k, dict(stress=stress, strain=np.arange(7.0)), dict(S_max=[1.5, np.float64(2.0)], ok=True))
    assert store.has(k) and store.keys() == [k]
    arrays, info = PointStore(tmp_path, META).load(k)
    assert set(arrays) == {"stress", "strain"}
    np.testing.assert_array_equal(arrays["stress"], stress)
    assert arrays["stress"].dtype == np.float64
    assert info == dict(S_max=[1.5, 2.0], ok=True)
    # no temp files left behind
    assert sorted(os.listdir(tmp_path)) == sorted(["meta.json", k + ".npz"])


def test_key_is_stable():
    a = PointStore.key(ltilde=0.1, gdot=10.0**-4)
    b = PointStore.key(gdot=1e-4, ltilde=0.30000000000000004 / 3)
    assert a == b == "gdot=0.0001_ltilde=0.1"
    assert PointStore.key(gdot=10 ** -2.25) != PointStore.key(gdot=10 ** -2.5)
    assert "/" not in PointStore.key(name="a/b")


def test_resume_skips_saved_points(tmp_path):
    points = [dict(gdot=g, ltilde=0.2) for g in (1e-2, 1e-3, 1e-4)]
    computed = []

    def sweep(stop_after=None):
        store = PointStore(tmp_path, META)
        for i, p in enumerate(points):
            k = store.key(**p)
            if store.has(k):
                continue
            if stop_after is not None and i >= stop_after:
                raise KeyboardInterrupt
            computed.append(p["gdot"])
            store.save(k, dict(x=np.array([p["gdot"]])), p)

    with pytest.raises(KeyboardInterrupt):
        sweep(stop_after=2)
    assert computed == [1e-2, 1e-3]
    sweep()
    assert computed == [1e-2, 1e-3, 1e-4]
    sweep()
    assert computed == [1e-2, 1e-3, 1e-4]
    store = PointStore(tmp_path, META)
    assert [store.load(store.key(**p))[1] for p in points] == points


def test_meta_mismatch_raises(tmp_path):
    PointStore(tmp_path, META)
    with pytest.raises(ValueError, match=r"elements: stored 2000, now 80000") as e:
        PointStore(tmp_path, dict(META, elements=80000))
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="dstrain"):
        PointStore(tmp_path, dict(META, dstrain=0.005))
    PointStore(tmp_path, dict(META))  # same settings reopen fine
    assert json.load(open(tmp_path / "meta.json"))["sizes"] == [20, 2000]


def test_partial_temp_file_is_not_a_point(tmp_path):
    store = PointStore(tmp_path, META)
    k = store.key(gdot=1e-3)
    # what an interrupted save leaves: a truncated temp file beside the final name
    (tmp_path / f".{k}.npz.abc123.part").write_bytes(b"PK\x03\x04 truncated")
    assert not store.has(k)
    assert store.keys() == []


def test_failed_save_leaves_nothing(tmp_path, monkeypatch):
    store = PointStore(tmp_path, META)
    k = store.key(gdot=1e-3)
    store.save(k, dict(x=np.zeros(3)), dict(v=1))

    def boom(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        store.save(k, dict(x=np.ones(3)), dict(v=2))
    # the old point is intact and no temp file is left
    arrays, info = store.load(k)
    np.testing.assert_array_equal(arrays["x"], np.zeros(3))
    assert info == dict(v=1)
    assert sorted(os.listdir(tmp_path)) == sorted(["meta.json", k + ".npz"])
    with pytest.raises(ValueError, match="reserved"):
        store.save(k, {"__info__": np.zeros(1)}, {})


def _interrupt_self():
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)  # the handler runs at the next bytecode boundary


def test_deferred_interrupt_finishes_the_point(tmp_path):
    # a known handler to start from: a CI job run in the background inherits SIGINT ignored
    original = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _deferred_interrupt_checks(tmp_path)
    finally:
        signal.signal(signal.SIGINT, original)


def _deferred_interrupt_checks(tmp_path):
    store = PointStore(tmp_path, META)
    k = store.key(gdot=1e-2)
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt(message=None):
            _interrupt_self()
            store.save(k, dict(x=np.ones(2)), dict(done=True))  # still runs
    assert store.has(k) and store.load(k)[1] == dict(done=True)
    # the previous handler is back (KeyboardInterrupt at once)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt(message=None):
            _interrupt_self()
            _interrupt_self()  # second Ctrl-C: raises here
            raise AssertionError("not reached")
    with deferred_interrupt(message=None):  # no signal: nothing raised
        pass
