"""The sweep's device pool (jaxyield.sweep.execute._run_on_devices) with a stand-in for run_chunk:
each device takes the next chunk when it is free, every chunk runs once, and errors and
Ctrl-C stop new chunks but keep those running."""

import threading
import time

import pytest

from jaxyield.sweep import execute as sweep


def _fake(monkeypatch, fail=()):
    """run_chunk replaced: sleeps the spec's duration and records (name, device, start)."""
    log, lock = [], threading.Lock()

    def run_chunk(spec):
        with lock:
            log.append((spec["name"], spec["device"], time.perf_counter()))
        time.sleep(spec["dur"])
        if spec["name"] in fail:
            raise ValueError(f"chunk {spec['name']} failed")
        return dict(name=spec["name"], device=spec["device"])

    monkeypatch.setattr(sweep, "run_chunk", run_chunk)
    return log


def test_free_device_takes_the_next_chunk(monkeypatch):
    log = _fake(monkeypatch)
    specs = [dict(name="long", dur=0.6)] + [dict(name=f"s{k}", dur=0.05) for k in range(6)]
    got = []
    t0 = time.perf_counter()
    sweep._run_on_devices(specs, 2, got.append)
    wall = time.perf_counter() - t0
    assert sorted(r["name"] for r in got) == sorted(s["name"] for s in specs)  # each once
    dev = {r["name"]: r["device"] for r in got}
    # the long chunk holds one device; the other runs all the short ones meanwhile (lockstep
    # pairs would take 0.6 + 3 x 0.05 s)
    assert {dev[f"s{k}"] for k in range(6)} == {1 - dev["long"]}
    assert wall < 0.6 + 0.12
    assert [name for name, _, _ in sorted(log, key=lambda e: e[2])][:2] == ["long", "s0"]  # in order


def test_an_error_stops_new_chunks_and_is_raised(monkeypatch):
    log = _fake(monkeypatch, fail=("bad",))
    specs = [dict(name="bad", dur=0.05), dict(name="slow", dur=0.3)] + [dict(name=f"s{k}", dur=0.05) for k in range(5)]
    got = []
    with pytest.raises(ValueError, match="chunk bad failed"):
        sweep._run_on_devices(specs, 2, got.append)
    assert [r["name"] for r in got] == ["slow"]  # the running chunk finished and was kept
    assert len(log) <= 3  # at most one chunk started after the error (before the stop was seen)


def test_ctrl_c_keeps_the_chunks_running(monkeypatch):
    _fake(monkeypatch)
    specs = [dict(name="a", dur=0.05), dict(name="b", dur=0.4)] + [dict(name=f"s{k}", dur=0.05) for k in range(8)]
    got, calls = [], []

    def finished(rec):
        calls.append(rec["name"])
        if len(calls) == 1:
            raise KeyboardInterrupt  # as if Ctrl-C came while the first result was saved
        got.append(rec["name"])

    with pytest.raises(KeyboardInterrupt):
        sweep._run_on_devices(specs, 2, finished)
    assert calls[0] == "a" and "b" in got  # b was running: it finished and was handed over
    assert len(calls) <= 4  # few new chunks started after the interrupt
