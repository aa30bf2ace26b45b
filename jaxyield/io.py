"""Curve files: what ``jaxyield run --out`` writes (.csv with a JSON header, or .npz), and
measured stress-strain curves read for fits (two CSV columns).  Plain numpy and JSON: no
code is run on reading."""

from __future__ import annotations

import json

import numpy as np

from .models import get_model
from .results import Status, dumps


def write_curves(path, result, meta):
    """Write strain, Sigma and B per seed (NaN for a seed that failed; ``seed_status`` in
    the header names each seed's status).  .csv: '#'-commented JSON header, then columns
    strain, stress_seed0.., banding_seed0..; .npz: arrays strain (T,),
    stress (K,T), banding (K,T), status (K,) and 'meta' (a JSON string naming units and
    parameters).  Read back with :func:`read_curves`."""
    strain = np.asarray(result.strain)
    stress, banding = np.array(result.stress, float), np.array(result.banding, float)
    status = np.asarray(result.status)
    # a seed that failed (its stepper stopped, or its state went non-finite) has no curve:
    # NaN, never a plausible number or an infinity
    bad = (status != Status.OK) & (status != Status.WINDOW)
    stress[bad], banding[bad] = np.nan, np.nan
    meta = dict(meta, seed_status=[Status(int(c)).name for c in status])
    bdef = get_model(result.model).banding_definition
    meta = dict(meta, columns="strain: mean strain gdot*t; stress: total shear stress Sigma [G]; "
                              f"banding: {bdef} per seed",
                shape="stress, banding: (seeds, strain points)")
    if str(path).endswith(".csv"):
        k = stress.shape[0]
        cols = ["strain"] + [f"stress_seed{i}" for i in range(k)] + [f"banding_seed{i}" for i in range(k)]
        data = np.column_stack([strain, stress.T, banding.T])
        header = "jaxyield curves\n" + dumps(meta) + "\n" + ",".join(cols)
        np.savetxt(path, data, delimiter=",", header=header, comments="# ")
    else:
        with open(path, "wb") as fh:
            np.savez(fh, strain=strain, stress=stress, banding=banding, status=status,
                     meta=dumps(meta))


def read_curves(path):
    """Read a file written by ``--out``: returns (dict of arrays strain (T,), stress (K,T),
    banding (K,T), meta dict).  Plain numpy/JSON: no code is run."""
    if str(path).endswith(".csv"):
        with open(path) as fh:
            fh.readline()
            meta = json.loads(fh.readline()[2:])
        data = np.loadtxt(path, delimiter=",", ndmin=2)
        k = (data.shape[1] - 1) // 2
        return dict(strain=data[:, 0], stress=data[:, 1:1 + k].T, banding=data[:, 1 + k:].T), meta
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files if n != "meta"}
        meta = json.loads(str(z["meta"]))
    return arrays, meta


def read_curve(path):
    """(strain, stress) from a CSV file of two columns (lines starting with '#' and a
    non-numeric first line are skipped).  ValueError (naming the file) when it is empty,
    malformed, non-finite or its strains do not increase."""
    try:
        with open(path) as fh:
            rows = [ln.strip() for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as e:
        raise ValueError(f"data file {path}: cannot be read ({e.strerror})") from None
    if rows and not rows[0].replace(",", " ").split()[0].lstrip("+-").replace(".", "", 1).replace("e", "", 1) \
            .replace("E", "", 1).lstrip("+-").isdigit():
        rows = rows[1:]  # a header line of names
    data = []
    for i, ln in enumerate(rows):
        parts = [x for x in ln.replace(",", " ").split()]
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise ValueError(f"data file {path}: line {i + 1} of data is not numbers ({ln[:40]!r})") from None
        if len(vals) < 2:
            raise ValueError(f"data file {path}: line {i + 1} of data has {len(vals)} column(s), need strain,stress")
        data.append(vals[:2])
    if not data:
        raise ValueError(f"data file {path}: no data rows")
    a = np.asarray(data, np.float64)
    return check_curve(a[:, 0], a[:, 1], str(path))


def check_curve(strain, stress, what="data"):
    strain, stress = np.asarray(strain, np.float64), np.asarray(stress, np.float64)
    if strain.ndim != 1 or strain.shape != stress.shape or strain.size < 2:
        raise ValueError(f"{what}: strain and stress must be 1-D of equal length >= 2")
    if not (np.all(np.isfinite(strain)) and np.all(np.isfinite(stress))):
        raise ValueError(f"{what}: non-finite values")
    if strain[0] < 0 or np.any(np.diff(strain) <= 0):
        raise ValueError(f"{what}: strains must be >= 0 and strictly increasing")
    return strain, stress


def header_gdot(path):
    """gdot from the JSON header of a CSV written by ``jaxyield run --out``, else None."""
    try:
        with open(path) as fh:
            if fh.readline().strip() != "# jaxyield curves":
                return None
            return float(json.loads(fh.readline()[2:]).get("gdot"))
    except (OSError, ValueError, TypeError):
        return None
