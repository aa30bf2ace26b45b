"""Atomic files and Ctrl-C deferral for the phase-diagram store (jaxyield.sweep).

- :func:`_atomic_write` writes a file in one step: a temp file in the same folder, then
  ``os.replace``, so an interrupted write leaves the old file or none, never half of one.
- :func:`_create_exclusive` creates a file only where none is, in one step against other
  processes: of two runs starting a store at once, one creates the manifest and the other
  reads it.
- A compiled JAX call cannot be interrupted, and a KeyboardInterrupt raised as it returns
  would lose its result. Run each chunk inside ``with deferred_interrupt():``: Ctrl-C is
  then held until the block ends (the chunk is saved) and raised there; a second Ctrl-C
  raises at once.

Plain numpy and json; no other dependency.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import sys
import threading

import numpy as np

__all__ = ["deferred_interrupt"]


def _plain(x):
    """JSON fallback for numpy scalars and arrays."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _normal(d):
    """``d`` as it reads back from JSON (tuples -> lists, numpy -> Python)."""
    return json.loads(json.dumps(d, sort_keys=True, default=_plain))


def _atomic_write(path, write):
    """Call ``write(fh)`` on a temp file beside ``path``, then move it into place."""
    folder, name = os.path.split(path)
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.{secrets.token_hex(4)}.part")
    try:
        with open(tmp, "xb") as fh:  # usual permissions (umask), unlike mkstemp's 0600
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _create_exclusive(path, text):
    """Write ``text`` to ``path`` if no file is there, in one step against other processes
    (a complete temp file hard-linked into place); returns False where one already was."""
    folder, name = os.path.split(path)
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.{secrets.token_hex(4)}.new")
    _atomic_write(tmp, lambda fh: fh.write(text))
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError:  # a file system without hard links: exclusive create, then fill
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh:
            fh.write(text)
        return True
    finally:
        os.remove(tmp)


@contextlib.contextmanager
def deferred_interrupt(message="Ctrl-C: stopping after this point (press again to stop now)"):
    """Hold SIGINT until the block ends, then raise KeyboardInterrupt (the work in the
    block, e.g. a point and its save, completes first).  A second SIGINT raises at once.
    ``message`` (if any) goes to stderr on the first one.  Off the main thread, where
    handlers cannot be installed, the block runs unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits = []

    def hold(signum, frame):
        if hits:
            raise KeyboardInterrupt
        hits.append(signum)
        if message:
            print(message, file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if hits:
        raise KeyboardInterrupt
