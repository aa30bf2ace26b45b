"""Per-point checkpoints for long parameter sweeps.

A :class:`PointStore` is a folder holding one ``.npz`` file per finished point (its
arrays plus a JSON ``info`` record) and a ``meta.json`` with the run settings the
points were made with.  Saves are atomic (a temp file in the same folder, then
``os.replace``), so an interrupted sweep leaves only whole points behind; reopening the
store with different settings raises ValueError, so a resumed sweep never mixes them.

    store = PointStore("out/fig4_points", dict(elements=80000, seeds=1, method="fast"))
    key = store.key(gdot=1e-4, ltilde=0.0562)
    if store.has(key):
        arrays, info = store.load(key)
    else:
        store.save(key, dict(stress=stress), dict(S_max=3.2))

Ctrl-C and a point in progress: a compiled JAX call cannot be interrupted, and a
KeyboardInterrupt raised as it returns would lose its result.  Run each point inside
``with deferred_interrupt():`` -- Ctrl-C is then held until the block ends (the point is
saved) and raised there; a second Ctrl-C raises at once.

Plain numpy and json; no other dependency.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import signal
import sys
import threading

import numpy as np

__all__ = ["PointStore", "deferred_interrupt"]

_META = "meta.json"
_INFO = "__info__"
_SUFFIX = ".npz"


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


def _fmt(v):
    """Stable text for one parameter value: 12 significant digits for floats, so
    10**-4 and 1e-4 (or 0.1 from two computations) give the same name."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.12g}"
    return str(v)


class PointStore:
    """Folder of finished sweep points, tied to one set of run settings ``meta``.

    directory: created if missing.  meta: JSON-able dict of the settings every point
    shares (sizes, seeds, method ...); written on first use and compared on every later
    open, ValueError if it differs.
    """

    def __init__(self, directory, meta: dict):
        self.directory = str(directory)
        self.meta = _normal(meta)
        os.makedirs(self.directory, exist_ok=True)
        path = os.path.join(self.directory, _META)
        # created in one step: of two processes starting on one new folder, one writes the
        # settings and the other compares against them
        if not _create_exclusive(path, json.dumps(self.meta, indent=1, sort_keys=True).encode()):
            try:
                with open(path, "rb") as fh:
                    stored = json.loads(fh.read().decode())
            except (OSError, ValueError) as e:
                raise ValueError(f"{path}: unreadable settings file ({type(e).__name__}); restore it or delete "
                                 "the folder") from None
            if not isinstance(stored, dict):
                raise ValueError(f"{path}: not a jaxyield settings file")
            if stored != self.meta:
                diff = sorted(set(stored) | set(self.meta))
                diff = [f"{k}: stored {stored.get(k, '<missing>')!r}, now {self.meta.get(k, '<missing>')!r}"
                        for k in diff if stored.get(k, object()) != self.meta.get(k, object())]
                raise ValueError(f"{self.directory} holds points made with other settings ("
                                 + "; ".join(diff) + "); use another folder or delete it")

    @staticmethod
    def key(**point) -> str:
        """Stable file name for a point from its parameters (sorted by name)."""
        if not point:
            raise ValueError("a point needs at least one parameter")
        parts = [f"{name}={_fmt(v)}" for name, v in sorted(point.items())]
        return re.sub(r"[^A-Za-z0-9_.=+-]", "_", "_".join(parts))

    def path(self, key) -> str:
        return os.path.join(self.directory, key + _SUFFIX)

    def has(self, key) -> bool:
        """True if the point is saved (temp files of an interrupted save do not count)."""
        return os.path.isfile(self.path(key))

    def keys(self) -> list:
        """Keys of all saved points, sorted."""
        return sorted(f[: -len(_SUFFIX)] for f in os.listdir(self.directory)
                      if f.endswith(_SUFFIX) and not f.startswith("."))

    def load(self, key):
        """(arrays, info): the saved numpy arrays by name and the JSON info dict."""
        with np.load(self.path(key), allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files if name != _INFO}
            info = json.loads(str(z[_INFO]))
        return arrays, info

    def save(self, key, arrays: dict, info: dict):
        """Write one point atomically: ``arrays`` (name -> array) and ``info`` (JSON-able)."""
        if _INFO in arrays:
            raise ValueError(f"array name {_INFO!r} is reserved")
        payload = {name: np.asarray(a) for name, a in arrays.items()}
        payload[_INFO] = np.array(json.dumps(info, default=_plain))
        _atomic_write(self.path(key), lambda fh: np.savez(fh, **payload))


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
