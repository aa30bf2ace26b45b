"""A sweep's records as an ``xarray.Dataset`` (:func:`load` reads a store back)."""

from __future__ import annotations

import json
import os

import numpy as np

from .. import observables as obs
from ..models import get_model
from .plan import LONG_NAMES, OBSERVABLES, UNITS, _fmt, _key, make_plan
from .store import SweepStore


def _dataset(plan, rec, hom, st):
    """The records of the plan's grid as an xarray.Dataset."""
    import xarray as xr

    from .._version import __version__
    from ..results import Status

    G, A, K = plan.gdot.size, plan.values.size, plan.seeds
    ann = plan.annealing
    gi = {_fmt(g): i for i, g in enumerate(plan.gdot)}
    ai = {_fmt(a): j for j, a in enumerate(plan.values)}
    data = {k: np.full((G, A, K), np.nan) for k in OBSERVABLES}
    status = np.full((G, A, K), -1, np.int32)
    steps = np.zeros((G, A, K), np.int64)
    wall = np.zeros((G, A, K))
    idx = _index(rec, gi, ai, K)
    with_curves = plan.curves and "stress" in rec
    if with_curves:
        T = rec["stress"].shape[1]
        curves = {k: np.full((G, A, K, T), np.nan) for k in ("stress", "banding")}
        strain_c = np.full((G, A, T), np.nan)
    for r, (i, j, s) in idx:
        status[i, j, s] = rec["status"][r]
        steps[i, j, s] = rec["n_steps"][r]
        wall[i, j, s] = rec["wall_s"][r]
        if rec["status"][r] in (Status.OK, Status.WINDOW):  # failed members stay NaN: never averaged in
            for k in OBSERVABLES:
                # a store written before the observable existed: NaN; an unresolved peak:
                # NaN for what is read at it
                if k in rec and (rec["status"][r] == Status.OK or k not in obs.PEAK_OBSERVABLES):
                    data[k][i, j, s] = rec[k][r]
        if with_curves:
            curves["stress"][i, j, s] = rec["stress"][r]
            curves["banding"][i, j, s] = rec["banding"][r]
            strain_c[i, j] = rec["strain"][r]
    dims = ("gdot", ann, "seed")
    vars_ = {k: (dims, data[k], dict(units=UNITS[k], long_name=LONG_NAMES[k])) for k in OBSERVABLES}
    vars_["status"] = (dims, status, dict(long_name="status code (-1: not run)",
                                          flag_values=[int(s) for s in Status],
                                          flag_meanings=" ".join(s.name for s in Status)))
    vars_["n_steps"] = (dims, steps, dict(long_name="stepper steps"))
    vars_["wall_s"] = (dims, wall, dict(units="s", long_name="wall time of the member's chunk share"))
    vars_["n_failed"] = (("gdot", ann), (status > Status.OK).sum(-1).astype(np.int64),
                         dict(long_name="seeds that ran and did not finish OK"))
    vars_["n_done"] = (("gdot", ann), (status >= Status.OK).sum(-1).astype(np.int64),
                       dict(long_name="seeds run (OK or failed)"))
    vars_["strain_max"] = (("gdot", ann), plan.strain_max, dict(long_name="strain window"))
    hdata = {k: np.full((G, A), np.nan) for k in OBSERVABLES if k != "B_max"}
    hstat = np.full((G, A), -1, np.int32)
    for r, (i, j, _) in _index(hom, gi, ai, 1):
        hstat[i, j] = hom["status"][r]
        if hom["status"][r] in (Status.OK, Status.WINDOW):
            for k in hdata:
                if k in hom and (hom["status"][r] == Status.OK or k not in obs.PEAK_OBSERVABLES):
                    hdata[k][i, j] = hom[k][r]
    for k, v in hdata.items():
        vars_[k + "_hom"] = (("gdot", ann), v, dict(units=UNITS[k], long_name=LONG_NAMES[k] + ", homogeneous flow"))
    vars_["status_hom"] = (("gdot", ann), hstat, dict(long_name="status of the homogeneous run"))
    if plan.curves and "stress" in hom:
        T = hom["stress"].shape[1]
        hs, hg = np.full((G, A, T), np.nan), np.full((G, A, T), np.nan)
        for r, (i, j, _) in _index(hom, gi, ai, 1):
            hs[i, j], hg[i, j] = hom["stress"][r], hom["strain"][r]
        vars_["stress_hom"] = (("gdot", ann, "step_hom"), hs, dict(units="G", long_name="Sigma, homogeneous flow"))
        vars_["strain_hom"] = (("gdot", ann, "step_hom"), hg, dict(long_name="mean strain of stress_hom"))
    coords = {"gdot": ("gdot", plan.gdot, dict(units="1/tau0", long_name="imposed mean shear rate")),
              ann: (ann, plan.values, dict(units=plan.model.annealing_units, long_name=plan.model.annealing_help)),
              "seed": ("seed", np.arange(K))}
    if with_curves:
        vars_["stress"] = (dims + ("step",), curves["stress"], dict(units="G", long_name="total shear stress Sigma"))
        vars_["banding"] = (dims + ("step",), curves["banding"], dict(long_name="degree of banding B"))
        vars_["strain"] = (("gdot", ann, "step"), strain_c, dict(long_name="mean strain gdot*t"))
    s = plan.settings
    attrs = dict(model=plan.model.name, annealing=ann, method=plan.method, streamlines=plan.streamlines,
                 seeds=K, seed=plan.seed, dstrain=plan.dstrain, tail=plan.model.tail,
                 banding_measure=plan.model.banding_name,
                 strain_max_setting="model default per point" if s["strain_max"] is None else s["strain_max"],
                 jaxyield_version=__version__, settings=json.dumps(s, sort_keys=True),
                 **plan.physical, **{f"option_{k}": v for k, v in plan.options.items()})
    for k in plan.model.recorded_options:  # as the stored runs ran: "native", or "native,xla" if mixed
        attrs.pop(f"option_{k}", None)
        ran = set(map(str, rec.get(f"ran_{k}", []))) | set(map(str, hom.get(f"ran_{k}", [])))
        if ran:
            attrs[f"option_{k}"] = ",".join(sorted(ran))
    if st is not None:
        attrs.update(store=os.path.abspath(st.directory), code=st.manifest.get("code", ""))
    return xr.Dataset(vars_, coords=coords, attrs=attrs)


def _index(rec, gi, ai, K):
    """(record row, (i, j, seed)) for the records that belong to the grid."""
    out = []
    for r in range(len(rec.get("key", []))):
        i, j = gi.get(_fmt(rec["gdot"][r])), ai.get(_fmt(rec["annealing"][r]))
        s = int(rec["seed"][r])
        if i is not None and j is not None and s < K:
            out.append((r, (i, j, s)))
    return out


def load(directory):
    """The ``xarray.Dataset`` of a phase-diagram store (plain files: nothing is executed),
    over every point it holds."""
    st = SweepStore.open(directory)
    s = st.manifest["settings"]
    rec, hom = st.records("banded"), st.records("homogeneous")
    if not hom:
        raise ValueError(f"store {directory} holds no finished results yet")
    model = get_model(s["model"])
    gdot = np.unique(np.concatenate([hom["gdot"], rec.get("gdot", np.empty(0))]))
    values = np.unique(np.concatenate([hom["annealing"], rec.get("annealing", np.empty(0))]))
    from .._runtime import x64

    with x64():
        plan = make_plan(model, gdot, seeds=s["seeds"], seed=s["seed"], method=s["method"],
                         streamlines=s["streamlines"], strain_max=s["strain_max"], dstrain=s["dstrain"],
                         curves=s["curves"], **{model.annealing: values}, **s["physical"], **s["options"])
    # the windows as run (a default window per point)
    hk = {_key(g, a): sm for g, a, sm in zip(hom["gdot"], hom["annealing"], hom["strain_max"])}
    plan.strain_max = np.array([[hk.get(_key(g, a), np.nan) for a in values] for g in gdot])
    ds = _dataset(plan, rec, hom, st)
    ds.attrs.update(n_computed=0, n_reused=int(len(rec.get("key", []))))
    return ds
