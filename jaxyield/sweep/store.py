"""The resumable store of a sweep: a manifest created in one step and one chunk file per
finished chunk, written atomically (see :mod:`jaxyield.sweep`)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
import warnings

import numpy as np

from .plan import OBSERVABLES


def _digest(keys):
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()[:20]


class StoreWarning(UserWarning):
    """A phase-diagram store holds a file that cannot be read (it is skipped)."""


def _read_json(path, what):
    """The JSON object in ``path`` (ValueError naming the file where it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            stored = json.loads(fh.read().decode())
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"{path}: unreadable {what} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                         "restore it or delete the folder") from None
    if not isinstance(stored, dict) or not isinstance(stored.get("settings"), dict):
        raise ValueError(f"{path}: not a jaxyield {what} (no settings)")
    return stored


class SweepStore:
    """A phase-diagram results folder: ``manifest.json`` and
    ``chunks/<kind>-<settings tag>-<members digest>.npz``.

    The manifest is created in one step (two processes starting at once on one folder:
    one creates it, the other compares against it), and opening a store with other
    settings raises ValueError naming the differences.  Chunk names and contents carry a
    tag of the settings, so a chunk is only ever read under the settings it was made
    with.  Processes with the same settings may share a store."""

    def __init__(self, directory, settings, *, create=True):
        from ..checkpoint import _create_exclusive, _normal

        self.directory = str(directory)
        self.chunks = os.path.join(self.directory, "chunks")
        path = os.path.join(self.directory, "manifest.json")
        settings = _normal(settings)
        if not os.path.exists(path):
            if not create:
                raise ValueError(f"{self.directory} is not a phase-diagram store (no manifest.json)")
            from .._version import __version__
            from .._runtime import _source_hash

            _make_dirs(self.chunks)
            manifest = dict(settings=settings, jaxyield_version=__version__, code=_source_hash()[:12],
                            created=time.strftime("%Y-%m-%dT%H:%M:%S"))
            _create_exclusive(path, json.dumps(manifest, indent=1, sort_keys=True).encode())
        stored = _read_json(path, "phase-diagram manifest")
        old = stored["settings"]
        if old != settings:
            raise ValueError(f"store {self.directory} holds results made with other settings ({_diff(old, settings)}); "
                             "use another folder or delete it")
        self.manifest = stored
        self.tag = _digest([json.dumps(settings, sort_keys=True)])[:12]
        _make_dirs(self.chunks)

    @classmethod
    def open(cls, directory):
        path = os.path.join(str(directory), "manifest.json")
        if not os.path.isfile(path):
            raise ValueError(f"{directory} is not a phase-diagram store (no manifest.json)")
        return cls(directory, _read_json(path, "phase-diagram manifest")["settings"], create=False)

    def save(self, kind, arrays):
        """Write one chunk's records atomically; the name is the settings tag and a digest
        of its member keys."""
        from ..checkpoint import _atomic_write

        name = f"{kind}-{self.tag}-{_digest(list(arrays['key']))}.npz"
        payload = {k: np.asarray(v) for k, v in arrays.items()}
        payload["settings_tag"] = np.asarray(self.tag)
        _atomic_write(os.path.join(self.chunks, name), lambda fh: np.savez(fh, **payload))

    def records(self, kind, set_aside=False):
        """All saved records of ``kind`` ("banded" or "homogeneous") merged: dict of arrays.
        A chunk that cannot be read is skipped with a :class:`StoreWarning` naming it (its
        members count as not run); set_aside=True also moves it to ``chunks/unreadable/``
        (a resume, which computes those members again)."""
        prefix = f"{kind}-{self.tag}-"
        files = sorted(f for f in os.listdir(self.chunks) if f.startswith(prefix) and f.endswith(".npz"))
        parts = []
        for f in files:
            path = os.path.join(self.chunks, f)
            try:
                part = _read_chunk(path, self.tag)
            except _Unreadable as e:
                again = "; its runs are computed again" if set_aside else "; a rerun of the sweep computes its runs again"
                warnings.warn(f"skipping unreadable chunk {path} ({e}){again}", StoreWarning, stacklevel=2)
                if set_aside:
                    bad = os.path.join(self.chunks, "unreadable")
                    os.makedirs(bad, exist_ok=True)
                    with contextlib.suppress(OSError):
                        os.replace(path, os.path.join(bad, f))
                continue
            parts.append(part)
        return _merge(parts)


class _Unreadable(Exception):
    pass


_RECORD_KEYS = ("key", "gdot", "annealing", "seed", "status")


def _read_chunk(path, tag):
    """The records of one chunk file (_Unreadable: truncated, not an npz, other settings or
    members of unequal length)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            part = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise _Unreadable(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'cannot be read'}") from None
    got = str(part.pop("settings_tag", ""))
    if got != tag:
        raise _Unreadable(f"made with other settings (tag {got or 'none'}, the store's {tag})")
    missing = [k for k in _RECORD_KEYS if k not in part]
    if missing:
        raise _Unreadable(f"no {', '.join(missing)} records")
    n = len(part["key"])
    if any(np.ndim(v) == 0 or len(v) != n for v in part.values()):
        raise _Unreadable("records of unequal length")
    return part


def _make_dirs(path):
    """os.makedirs, with a one-line ValueError where the path cannot be a folder."""
    try:
        os.makedirs(path, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"cannot create the results folder {path}: a file is in the way") from None
    except PermissionError:
        raise ValueError(f"cannot create the results folder {path}: permission denied") from None
    except OSError as e:
        raise ValueError(f"cannot create the results folder {path}: {e.strerror or e}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"results folder {path} is not writable")


def _diff(old, new):
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<missing>"), new.get(k, "<missing>")
        if a != b:
            if isinstance(a, dict) and isinstance(b, dict):
                out.append(_diff(a, b))
            else:
                out.append(f"{k}: stored {a!r}, now {b!r}")
    return "; ".join(out)


def _merge(parts):
    """Concatenate record dicts along members; curves of different lengths are NaN-padded."""
    if not parts:
        return {}
    out = {}
    # an observable added since a chunk was written (drop_in_one_save) is NaN there
    keys = list(parts[0]) + sorted(set().union(*parts) - set(parts[0]))
    for k in keys:
        if not all(k in p for p in parts):
            if k not in OBSERVABLES:
                raise ValueError(f"phase-diagram store: chunk records disagree on {k!r}")
            arrs = [p[k] if k in p else np.full(len(p["key"]), np.nan) for p in parts]
            out[k] = np.concatenate(arrs)
            continue
        arrs = [p[k] for p in parts]
        if arrs[0].ndim == 2:
            t = max(a.shape[1] for a in arrs)
            arrs = [np.pad(a, ((0, 0), (0, t - a.shape[1])), constant_values=np.nan) for a in arrs]
        out[k] = np.concatenate(arrs)
    return out
