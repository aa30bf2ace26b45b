"""The store's file primitives (jaxyield.checkpoint): atomic writes, exclusive creation,
and Ctrl-C held until a chunk is saved."""

import os
import signal
import threading
import time

import pytest

from jaxyield.checkpoint import _atomic_write, _create_exclusive, _normal, deferred_interrupt


def test_atomic_write_replaces_in_one_step_and_leaves_no_temp_file(tmp_path):
    path = str(tmp_path / "chunk.npz")
    _atomic_write(path, lambda fh: fh.write(b"old"))
    _atomic_write(path, lambda fh: fh.write(b"new"))
    assert open(path, "rb").read() == b"new"
    assert os.listdir(tmp_path) == ["chunk.npz"]


def test_failed_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    path = str(tmp_path / "chunk.npz")
    _atomic_write(path, lambda fh: fh.write(b"old"))

    def boom(fh):
        fh.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _atomic_write(path, boom)
    assert open(path, "rb").read() == b"old"
    assert os.listdir(tmp_path) == ["chunk.npz"]


def test_create_exclusive_creates_once(tmp_path):
    path = str(tmp_path / "manifest.json")
    assert _create_exclusive(path, b"first")
    assert not _create_exclusive(path, b"second")
    assert open(path, "rb").read() == b"first"
    assert os.listdir(tmp_path) == ["manifest.json"]


def test_create_exclusive_has_one_winner_among_threads(tmp_path):
    path = str(tmp_path / "manifest.json")
    wins, start = [], threading.Barrier(8)

    def race(i):
        start.wait()
        if _create_exclusive(path, f"writer {i}".encode()):
            wins.append(i)

    threads = [threading.Thread(target=race, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(wins) == 1
    assert open(path, "rb").read() == f"writer {wins[0]}".encode()


def test_normal_is_what_json_reads_back():
    import numpy as np

    assert _normal(dict(b=(1, 2), a=np.float64(0.5), c=np.arange(2))) == dict(a=0.5, b=[1, 2], c=[0, 1])


def _interrupt_self():
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)  # the handler runs at the next bytecode boundary


def test_deferred_interrupt_finishes_the_chunk(tmp_path):
    # a known handler to start from: a CI job run in the background inherits SIGINT ignored
    original = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _deferred_interrupt_checks(tmp_path)
    finally:
        signal.signal(signal.SIGINT, original)


def _deferred_interrupt_checks(tmp_path):
    path = str(tmp_path / "chunk.npz")
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt(message=None):
            _interrupt_self()
            _atomic_write(path, lambda fh: fh.write(b"done"))  # still runs
    assert open(path, "rb").read() == b"done"
    # the previous handler is back (KeyboardInterrupt at once)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt(message=None):
            _interrupt_self()
            _interrupt_self()  # second Ctrl-C: raises here
            raise AssertionError("not reached")
    with deferred_interrupt(message=None):  # no signal: nothing raised
        pass
