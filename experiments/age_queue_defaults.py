"""Which lag_max meets ageing's accuracy targets with both yield queues, and do the two
queues agree?

SGR ageing (x = 0.3; by default t_w = 1e4, gdot = 1e-2, N = 20, M = 2000: the SGR
benchmark's point, where lag_max binds) with K seeds each: the paper's scheme (Dt = 0.05)
as the reference (--no-paper: the first row is the reference), and our fast stepper with
the native and the XLA queue at each lag_max given.  Prints per row S_max, the peak stress
and its strain (mean +- standard error over seeds), z of each against the reference, mean
steps and warm seconds a run.

    python experiments/age_queue_defaults.py [--seeds K] [--lags 1e-3,2.5e-3] [--elements M]
                                             [--gdot G] [--tw T] [--no-paper]
"""

import argparse

import numpy as np

import jaxyield as jy

N = 20


def row(r):
    o = r.observables()
    stress, strain = np.asarray(r.stress), np.asarray(r.strain)
    i = stress.argmax(axis=-1)
    vals = dict(S_max=np.asarray(o["S_max"]), peak=stress.max(axis=-1), strain_pk=strain[i])
    k = len(vals["S_max"])
    return {q: (v.mean(), v.std(ddof=1) / np.sqrt(k)) for q, v in vals.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    ap.add_argument("--seeds", type=int, default=32, help="K seeds a row")
    ap.add_argument("--elements", type=int, default=2000, help="M elements a streamline (N = 20)")
    ap.add_argument("--lags", default="1e-3,2.5e-3", help="comma-separated lag_max values of the fast rows")
    ap.add_argument("--strain-max", type=float, default=4.0, help="strain window")
    ap.add_argument("--gdot", type=float, default=1e-2, help="imposed shear rate [1/tau0]")
    ap.add_argument("--tw", type=float, default=1e4, help="waiting time [tau0]")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper's scheme; the first fast row is the reference")
    a = ap.parse_args()
    GDOT, TW = a.gdot, a.tw
    kw = dict(protocol="age", streamlines=N, elements=a.elements, seeds=a.seeds, strain_max=a.strain_max)
    rows = []
    if not a.no_paper:
        rows.append(("paper Dt 0.05", jy.run("sgr", GDOT, TW, method="paper", seed=1, **kw), None))
    for lag in map(float, a.lags.split(",")):
        for q in ("native", "xla"):
            r = jy.run("sgr", GDOT, TW, queue=q, lag_max=lag, seed=2 if q == "native" else 3, **kw)
            rows.append((f"{q} lag {lag:g}", r, float(np.mean(r.n_steps))))
    ref = rows[0][1]
    base = row(ref)
    print(f"x = 0.3, t_w = {TW:g}, gdot = {GDOT:g}, N = {N}, M = {a.elements}, {a.seeds} seeds")
    print(f"{'row':18s} {'S_max':>16s} {'z':>5s} {'peak':>18s} {'z':>5s} {'strain_pk':>16s} {'z':>5s} {'steps':>7s} {'s/run':>6s}")
    for name, r, steps in rows:
        v = row(r)
        cells = []
        for q in ("S_max", "peak", "strain_pk"):
            m, se = v[q]
            z = (m - base[q][0]) / np.hypot(se, base[q][1]) if r is not ref else 0.0
            cells.append(f"{m:9.4f} ± {se:6.4f} {z:5.1f}")
        wall = (r.wall_s - r.compile_s) / a.seeds  # warm: compilation excluded
        print(f"{name:18s} " + " ".join(cells) + f" {'' if steps is None else f'{steps:7.0f}'} {wall:6.3f}")


if __name__ == "__main__":
    main()
