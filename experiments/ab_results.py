"""Record, or compare bit for bit, the results of a fixed set of runs with fixed keys.

A restructuring of the package (modules moved, the run skeleton shared, the registry
extended) must not change one bit of what the models compute.  This records the curves of
small runs of every model and method, a phase-diagram sweep, the overshoot and curve fits
and the stability analyses, to an .npz; run it on the old tree and the new one and compare:

    python experiments/ab_results.py --save old.npz        # on the old revision
    python experiments/ab_results.py --compare old.npz     # on the new: exit 1 on any difference

Sizes are small (about 2 min on one core).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _numbers(summary):
    """The numeric entries of a summary (sorted by name; timings left out), None as NaN."""
    keys = sorted(k for k, v in summary.items() if not k.endswith("_s") and (v is None or isinstance(v, (int, float))))
    return np.array([np.nan if summary[k] is None else float(summary[k]) for k in keys])


def record():
    import jaxyield as jy

    out = {}

    def put(name, run):
        out[f"{name}/strain"] = np.asarray(run.strain)
        out[f"{name}/stress"] = np.asarray(run.stress)
        out[f"{name}/banding"] = np.asarray(run.banding)
        out[f"{name}/n_steps"] = np.asarray(run.n_steps)

    put("fluidity-fast", jy.run_fluidity(1e-2, 1e6, streamlines=50, seeds=2, seed=3))
    put("fluidity-paper", jy.run_fluidity(1e-2, 1e4, streamlines=40, seeds=1, method="paper", strain_max=3.0))
    put("fluidity-hom", jy.run_fluidity(1e-3, 1e8, homogeneous=True))
    put("epm-fast", jy.run_epm(1e-2, 0.1, streamlines=6, elements=500, seeds=2, seed=1))
    put("epm-paper", jy.run_epm(1e-2, 0.1, streamlines=6, elements=500, seeds=2, method="paper", strain_max=1.0))
    put("epm-master", jy.run_epm(1e-2, 0.1, homogeneous=True))
    put("epm-hom-fast", jy.run_epm(1e-2, 0.3, homogeneous=True, method="fast", streamlines=4, elements=300))
    put("sgr-quench-fast", jy.run_sgr(1e-2, 1.5, protocol="quench", streamlines=6, elements=500, seeds=2))
    put("sgr-cool-paper", jy.run_sgr(1e-2, 1e-2, protocol="cool", streamlines=6, elements=300, method="paper",
                                     strain_max=1.0))
    put("sgr-age-fast", jy.run_sgr(1e-2, 1e3, protocol="age", streamlines=6, elements=300, queue="xla"))
    put("sgr-age-renewal", jy.run_sgr(1e-2, 1e3, protocol="age", homogeneous=True))
    put("sgr-quench-renewal", jy.run_sgr(1e-3, 2.0, protocol="quench", homogeneous=True))
    ds = jy.phase_diagram("epm", [1e-2, 1e-1], ltilde=[0.1, 1.0], seeds=2, streamlines=4, elements=300,
                          progress=False)
    for v in ("S_max", "B_max", "overshoot", "overshoot_hom", "peak_stress"):
        out[f"pd-epm/{v}"] = ds[v].values
    f = jy.fit_overshoot("fluidity", [1e-3, 1e-2], 1.2)
    out["fit-fluidity/value"] = f.value
    f = jy.fit_overshoot("sgr", [1e-2], 0.9, protocol="quench")
    out["fit-sgr/value"] = f.value
    r = jy.run_fluidity(1e-2, 1e5, homogeneous=True)
    c = jy.fit.fit_curve(r.strain, r.stress[0], model="fluidity", free=("tw",), gdot=1e-2)
    out["fitcurve/tw"] = np.array([c.values["tw"], c.std["tw"]])
    s = jy.stability.fluidity_stability(1e-4, 1e8, cells=64)
    out["stab-fluidity/omega"] = np.asarray(s.omega)
    out["stab-fluidity/summary"] = _numbers(s.summary())
    s = jy.stability.epm_stability(1e-2, 0.1, streamlines=6, elements=500, seeds=2)
    out["stab-epm/summary"] = _numbers(s.summary())
    s = jy.stability.sgr_stability(1e-2, 1.5, protocol="quench", streamlines=6, elements=500, seeds=2)
    out["stab-sgr/summary"] = _numbers(s.summary())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", help="write the results to this .npz")
    g.add_argument("--compare", help="compare with the results in this .npz")
    a = ap.parse_args(argv)
    res = record()
    if a.save:
        np.savez(a.save, **res)
        print(f"wrote {len(res)} arrays to {a.save}")
        return 0
    with np.load(a.compare) as old:
        names = sorted(set(old.files) | set(res))
        bad = []
        for n in names:
            if n not in old.files or n not in res:
                bad.append(f"{n}: only in {'new' if n in res else 'old'}")
            elif not np.array_equal(old[n], res[n], equal_nan=True):
                bad.append(f"{n}: differs (max |diff| {np.nanmax(np.abs(old[n] - res[n])):.3g})")
    for line in bad:
        print(line)
    print(f"{len(names) - len(bad)} of {len(names)} arrays bit-identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
