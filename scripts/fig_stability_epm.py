"""The athermal EPM's slow-shear linear analysis against its banded runs (SI section 1.2).

For each (gdot, ltilde) point: jaxyield.stability.epm_stability with banded=True (the
paper's scheme, N streamlines x M elements, the same keys for theory and runs).
(a) measured over predicted rms strain heterogeneity against the distance to the
    slow-shear peak, for the SI's dgamma(0)/d_gamma Sigma (dashed) and each realisation's
    linear response (solid), every point;
(b) the stability figure's panels at one point are drawn separately
    (DIR/stability_epm_lsa.png).

Writes DIR/stability_epm.png, .json and DIR/stability_epm_lsa.png.  Usage:
    python scripts/fig_stability_epm.py [--out DIR] [--elements M] [--seeds K] [--quick]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from jaxyield import plotting
from jaxyield import stability as st
from jaxyield.results import dumps

POINTS = [(1e-2, 0.0562), (1e-2, 0.1), (1e-2, 0.3), (1e-3, 0.0562), (1e-3, 0.1), (1e-3, 0.3)]
LSA_POINT = (1e-3, 0.1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out")
    ap.add_argument("--elements", type=int, default=4000, help="elements per streamline (default 4000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines (default 20)")
    ap.add_argument("--seeds", type=int, default=4, help="realisations a point (default 4)")
    ap.add_argument("--quick", action="store_true", help="two points at tiny sizes (a smoke test)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    points = POINTS[:2] if args.quick else POINTS
    m, n, k = (300, 4, 1) if args.quick else (args.elements, args.streamlines, args.seeds)
    t0 = time.perf_counter()
    results = []
    for g, lt in points:
        r = st.epm_stability(g, lt, streamlines=n, elements=m, seeds=k, banded=True)
        s = r.summary()
        print(f"gdot={g:g} ltilde={lt:g}: peak at {s['strain_at_peak']:.4f}, holds (25%) until "
              f"{s['holds_until_linear']} (linear), {s['holds_until_si']} (SI); B_max measured "
              f"{s['measured_B_max']:.3g}, {r.wall_s:.1f} s", flush=True)
        results.append(r)
        if (g, lt) == LSA_POINT or (args.quick and len(results) == 1):
            plotting.epm_stability_figure(r, os.path.join(args.out, "stability_epm_lsa.png"))

    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1, figsize=(6.5, 4.5))
    rows = []
    for i, r in enumerate(results):
        s = r.summary()
        d = r.strain_peak - r.measured_strain
        meas = r.rms(r.measured_dgamma)
        keep = (d > 1e-3) & (r.measured_strain > 0.05)
        col = f"C{i}"
        lab = f"gdot={s['gdot']:g}, ltilde={s['ltilde']:g}"
        for pred, ls in ((r.rms(r.dgamma_linear), "-"), (r.dgamma_si, "--")):
            ratio = meas[keep] / np.interp(r.measured_strain[keep], r.strain, pred)
            ax.loglog(d[keep], ratio, ls, color=col, lw=1, label=lab if ls == "-" else None)
        rows.append(s)
    ax.axhspan(1 / 1.25, 1.25, color="0.9")
    ax.set_xlabel(r"distance to the slow-shear peak $\gamma_p-\bar\gamma$")
    ax.set_ylabel(r"measured / predicted rms $\delta\gamma$")
    ax.set_ylim(0.2, 20)
    ax.invert_xaxis()
    ax.legend(fontsize=7, title="solid: linear response; dashed: SI", title_fontsize=7)
    ax.set_title(f"EPM, N={n}, M={m}, {k} seed(s) a point (paper scheme)", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "stability_epm.png"), dpi=130)
    plt.close(fig)
    wall = time.perf_counter() - t0
    with open(os.path.join(args.out, "stability_epm.json"), "w") as fh:
        fh.write(dumps(dict(points=rows, streamlines=n, elements=m, seeds=k, wall_s=wall), indent=1))
    print(f"wrote {args.out}/stability_epm.png, .json and stability_epm_lsa.png in {wall:.1f} s")


if __name__ == "__main__":
    main()
