"""Curve files: what ``jaxyield run --out`` writes (.csv with a JSON header, or .npz), and
measured stress-strain curves read for fits (two CSV columns).  Plain numpy and JSON: no
code is run on reading."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from . import _validate as V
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


SEEDS = ("mean", "all")  # besides a seed's index: the seed mean, or every seed as a replicate
STRESS_FLOOR = 0.05  # a stress below -STRESS_FLOOR * max|stress| is outside every model's domain


@dataclasses.dataclass(frozen=True)
class CurveData:
    """A measured (or written) start-up curve, checked: ``strain`` (T,) strictly increasing
    from >= 0, ``stress`` (R, T) [the data's units; G for the package's own files], one row
    a replicate; ``meta`` the JSON header of a file written by ``jaxyield run --out`` (None
    for a plain file); ``seeds`` which of its seeds were taken ("seed 2", "mean of 4",
    "all 4", or "one curve")."""

    strain: np.ndarray
    stress: np.ndarray
    source: str = "data"
    meta: dict = None
    seeds: str = "one curve"

    @property
    def n_replicates(self):
        return int(self.stress.shape[0])

    def describe(self):
        """JSON-ready: where the data came from and what was taken."""
        out = dict(source=self.source, n_points=int(self.strain.size), seeds=self.seeds,
                   n_replicates=self.n_replicates)
        if self.meta is not None:
            out["written_by"] = {k: self.meta[k] for k in ("model", "protocol", "homogeneous", "method")
                                 if k in self.meta}
        return out


def _decode(raw, path):
    """Text of a file: UTF-8 (with or without BOM) or UTF-16 with BOM."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        enc = "utf-16"
    elif raw.startswith(b"\xef\xbb\xbf"):
        enc = "utf-8-sig"
    else:
        enc = "utf-8"
    try:
        return raw.decode(enc)
    except UnicodeDecodeError:
        raise ValueError(f"data file {path}: not UTF-8 or UTF-16 text with a BOM") from None


def _split(line, delim, decimal_comma):
    parts = line.split(delim) if delim else line.split()
    if decimal_comma:
        parts = [x.replace(",", ".") for x in parts]
    return [x.strip() for x in parts]


def _numbers(parts):
    try:
        return [float(x) for x in parts]
    except ValueError:
        return None


def _plain_table(text, path):
    """Rows of numbers of a plain table: comma, semicolon, tab or blank separated, decimal
    points or (with tab or semicolon separators) decimal commas; '#' comment lines and up
    to 5 leading lines of column names and units skipped.  Returns the array (T, C)."""
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"data file {path}: no data rows")
    body = lines[min(len(lines) - 1, 5):] if len(lines) > 5 else lines[-1:]
    sample = body[0]
    delim = "\t" if "\t" in sample else ";" if ";" in sample else "," if "," in sample else None
    decimal_comma = delim in ("\t", ";") and "," in sample
    heading, rows = [], []
    for i, ln in enumerate(lines):
        parts = _split(ln, delim, decimal_comma)
        vals = _numbers(parts)
        if vals is None:
            if rows:
                raise ValueError(f"data file {path}: data line {len(rows) + 1} is not numbers ({ln[:40]!r})")
            if len(heading) == 5:
                raise ValueError(f"data file {path}: no numeric rows in its first lines ({lines[0][:40]!r} ...)")
            heading.append(ln)
            continue
        if rows and len(vals) != len(rows[0]):
            raise ValueError(f"data file {path}: data line {len(rows) + 1} has {len(vals)} column(s), "
                             f"the first has {len(rows[0])}")
        rows.append(vals)
    if not rows:
        raise ValueError(f"data file {path}: no data rows")
    return np.asarray(rows, np.float64)


def _package_file(path, text=None):
    """(arrays, meta) of a file written by ``jaxyield run --out``, else None."""
    if str(path).endswith(".npz"):
        try:
            return read_curves(path)
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"data file {path}: not a curve file written by jaxyield run --out ({e})") from None
    if not text.lstrip("\ufeff").startswith("# jaxyield curves"):
        return None
    lines = text.splitlines()
    try:
        meta = json.loads(lines[1][2:])
    except (IndexError, ValueError):
        raise ValueError(f"data file {path}: its jaxyield header is not JSON") from None
    table = _plain_table("\n".join(lines[2:]), path)
    if table.shape[1] < 3 or table.shape[1] % 2 == 0:
        raise ValueError(f"data file {path}: {table.shape[1]} columns, not strain, stress and banding per seed")
    k = (table.shape[1] - 1) // 2
    return dict(strain=table[:, 0], stress=table[:, 1:1 + k].T, banding=table[:, 1 + k:].T), meta


def read_curve(path, *, seeds="mean", columns=None, model=None, protocol=None, check_header=True):
    """Read and check a start-up curve for a fit: a :class:`CurveData`.

    The package's own files (``jaxyield run --out``: .csv with its JSON header, or .npz):
    ``seeds`` picks a seed (its index), their "mean" (default) or "all" seeds as
    replicates; seeds that failed (NaN) are left out.  ``model``/``protocol``: what the fit
    will use; a file whose header names another is refused unless ``check_header=False``.
    Plain tables (.csv, .tsv, .txt): comma, semicolon, tab or blank separated, with or
    without a line of names and a line of units, decimal points or decimal commas, UTF-8 or
    UTF-16 with a BOM; ``columns`` = (strain column, stress column), 0-based (default
    (0, 1); needed when the table has more than two).  ValueError naming the file on
    empty or one-row data, non-numbers, NaN, strains not >= 0 and strictly increasing, or
    stresses below -5% of the largest."""
    try:
        raw = open(path, "rb").read()
    except OSError as e:
        raise ValueError(f"data file {path}: cannot be read ({e.strerror})") from None
    text = None if str(path).endswith(".npz") else _decode(raw, path)
    own = _package_file(path, text)
    if own is not None:
        arrays, meta = own
        if check_header:
            for name, want in (("model", model), ("protocol", protocol)):
                have = meta.get(name)
                if want is not None and have is not None and have != want:
                    raise ValueError(f"data file {path}: written by {name} {have} (its header), not {want}; "
                                     f"fit it as {name} {have}, or pass check_header=False (--ignore-header)")
        if columns is not None:
            raise ValueError("columns applies to plain tables only (a jaxyield file names its own)")
        strain, stress = np.asarray(arrays["strain"], np.float64), np.atleast_2d(np.asarray(arrays["stress"], np.float64))
        kept = np.all(np.isfinite(stress), axis=1)
        if not kept.any():
            raise ValueError(f"data file {path}: every seed failed (NaN)")
        k = stress.shape[0]
        if isinstance(seeds, str):
            V.choice("seeds", seeds, SEEDS)
            stress = stress[kept]
            if seeds == "mean":
                stress, what = stress.mean(axis=0, keepdims=True), f"mean of {stress.shape[0]}"
            else:
                what = f"all {stress.shape[0]}"
        else:
            i = V.integer("seeds", seeds, lo=0, hi=k - 1)
            if not kept[i]:
                raise ValueError(f"data file {path}: seed {i} failed (NaN); the seeds that ran: "
                                 f"{', '.join(str(j) for j in np.flatnonzero(kept))}")
            stress, what = stress[i:i + 1], f"seed {i}"
        if k - int(kept.sum()):
            what += f" ({k - int(kept.sum())} failed, left out)"
        strain, stress = check_curve(strain, stress, f"data file {path}")
        return CurveData(strain, stress, str(path), meta, what)
    if seeds not in ("mean", 0):
        raise ValueError(f"seeds applies to files written by jaxyield run --out ({path} is a plain table)")
    table = _plain_table(text, path)
    c = table.shape[1]
    if c < 2:
        raise ValueError(f"data file {path}: {c} column(s), need strain and stress")
    if columns is None:
        if c > 2:
            raise ValueError(f"data file {path}: {c} columns; say which hold strain and stress "
                             f"(columns=(i, j), 0-based; --columns i,j)")
        columns = (0, 1)
    cols = tuple(columns)
    if len(cols) != 2:
        raise ValueError(f"columns must be two column indices (got {columns!r})")
    i, j = (V.integer("columns", x, lo=0, hi=c - 1) for x in cols)
    strain, stress = check_curve(table[:, i], table[:, j], f"data file {path}")
    return CurveData(strain, stress, str(path), None, "one curve")


def check_curve(strain, stress, what="data"):
    """(strain (T,), stress (R, T)) as float64, or ValueError naming ``what``: stress (T,) or
    (R, T) of replicates at the strains; at least 2 points; finite (a NaN row is named);
    strains >= 0 and strictly increasing; no stress below -5% of the largest |stress|."""
    strain, stress = np.asarray(strain, np.float64), np.asarray(stress, np.float64)
    stress2 = np.atleast_2d(stress)
    if strain.ndim != 1 or stress2.ndim != 2 or stress2.shape[1] != strain.size:
        raise ValueError(f"{what}: strain must be 1-D and stress (strain points,) or (replicates, strain points) "
                         f"(got {strain.shape} and {stress.shape})")
    if strain.size < 2:
        raise ValueError(f"{what}: {strain.size} data row(s); a curve needs at least 2")
    bad = ~(np.isfinite(strain) & np.all(np.isfinite(stress2), axis=0))
    if bad.any():
        raise ValueError(f"{what}: non-finite values (NaN or inf) in data row {int(np.argmax(bad)) + 1} "
                         f"(strain {strain[bad][0]:g}) and {int(bad.sum()) - 1} more")
    if strain[0] < 0 or np.any(np.diff(strain) <= 0):
        i = 0 if strain[0] < 0 else int(np.argmax(np.diff(strain) <= 0)) + 1
        raise ValueError(f"{what}: strains must be >= 0 and strictly increasing (data row {i + 1}: "
                         f"strain {strain[i]:g})")
    top = float(np.max(np.abs(stress2)))
    if top == 0.0:
        raise ValueError(f"{what}: the stress is zero everywhere")
    if stress2.min() < -STRESS_FLOOR * top:
        raise ValueError(f"{what}: stresses down to {stress2.min():g}, below -{STRESS_FLOOR:g} of the largest "
                         f"({top:g}): a start-up stress is >= 0 in every model")
    return strain, stress2


def header_gdot(path):
    """gdot from the JSON header of a CSV written by ``jaxyield run --out``, else None."""
    try:
        with open(path) as fh:
            if fh.readline().strip() != "# jaxyield curves":
                return None
            return float(json.loads(fh.readline()[2:]).get("gdot"))
    except (OSError, ValueError, TypeError):
        return None
