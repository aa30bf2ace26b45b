"""Reproduce Fig. 4 of the paper (athermal elastoplastic model, EPM).

(a) Sigma(gamma) at gdot = 1e-4 for ltilde = 0.562 ... 0.0562 (nine values, annealing
    1/ltilde increasing): homogeneous flow enforced (dashed, the deterministic master
    equation) and banding allowed (solid, the N x M ensemble, first seed shown).
(b) S_max homogeneous (open) and banded (closed, mean over seeds, error bars: std) and
    B_max (right axis, log) vs ltilde at gdot = 1e-4 (the runs of panel a).
(c), (d) the same format as (a) at ltilde = 0.0562 (strong annealing) and 0.421 (weak)
    for gdot = 10^-n, n = 2, 2.25, ..., 4.

Defaults are the paper's: N = 20 streamlines, M = 80000 elements, eta = w = 0.05; banded
runs use the library's method="fast" (continuous-time clocks; "paper": the published
Dt = 0.05 scheme).  Each run's strain window is the library default
(3 l_c + 4 ltilde + 2) unless --strain-max is given.  Banded curves are saved every
--dstrain (0.005); S_max = max(-dSigma/dgamma) is measured on that grid.  The
homogeneous curves come from ``run_epm(homogeneous=True)`` on its own fixed grid,
h = l_c/1000 = 0.00141 (it ignores dstrain); at weak annealing (ltilde >~ 0.3) their
S_max is set by re-yield drops narrower than h (width ~ gdot tau0), so it depends on h.
The JSON also gives S_max_hom_dstrain: the homogeneous curve sampled on the banded grid.

Every point is checkpointed in DIR/fig4_points/ (one .npz a point, see
jaxyield.checkpoint): a rerun of the same command skips finished points; rerunning with
other settings into the same DIR is refused.  Ctrl-C finishes and saves the point in
progress, then stops (a second Ctrl-C stops at once, losing that point); a kill loses at
most the point in progress.

Writes DIR/fig4.png and DIR/fig4.json.  Usage:
    python scripts/fig4_epm.py [--out DIR] [--elements M] [--streamlines N] [--seeds K]
        [--seed S] [--method fast|paper] [--panels a,b,c,d] [--strain-max X]
        [--dstrain D] [--quick]
--quick: M = 500, strain window 2.5, four ltilde and three gdot (a smoke test, minutes).
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import subprocess
import sys
import time

import numpy as np

import jaxyield as jy
from jaxyield import observables as obs
from jaxyield import plotting
from jaxyield.checkpoint import PointStore, deferred_interrupt
from jaxyield.epm import default_epm_strain_max
import jax  # noqa: E402

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

GDOT_AB = 1e-4
LTILDE_AB = [0.562, 0.421, 0.316, 0.237, 0.177, 0.133, 0.1, 0.0749, 0.0562]
LTILDE_CD = {"c": 0.0562, "d": 0.421}
N_CD = [2.0 + 0.25 * k for k in range(9)]  # gdot = 10^-n
QUICK_LTILDE = [0.562, 0.237, 0.1, 0.0562]
QUICK_N = [2.0, 3.0, 4.0]
QUICK_ELEMENTS = 500
QUICK_STRAIN = 2.5
DSTRAIN = 0.005
ETA = W = 0.05


# --------------------------------------------------------------------------- settings

def code_version():
    """Short hash of the EPM sources (epm*.py, _epm*.py, _runtime.py, observables.py),
    recorded with each point; a figure built from points of several versions warns."""
    pkg = os.path.dirname(jy.__file__)
    files = glob.glob(os.path.join(pkg, "*epm*.py")) + [os.path.join(pkg, "_runtime.py"),
                                                        os.path.join(pkg, "observables.py")]
    h = hashlib.sha256()
    for f in sorted(files):
        with open(f, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:12]


def add_run_arguments(ap):
    """The options fig4 and fig5 share."""
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--elements", type=int, default=None,
                    help="elements per streamline M (default 80000; 500 with --quick)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines N (default 20)")
    ap.add_argument("--seeds", type=int, default=1, help="ensemble seeds per point (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="base random seed (default 0)")
    ap.add_argument("--method", choices=("fast", "paper"), default="fast",
                    help="banded integrator (default: fast)")
    ap.add_argument("--strain-max", type=float, default=None,
                    help="strain window of every run (default: the library's per point; "
                         f"{QUICK_STRAIN} with --quick)")
    ap.add_argument("--dstrain", type=float, default=DSTRAIN,
                    help=f"save interval of the banded curves (default {DSTRAIN})")
    ap.add_argument("--quick", action="store_true", help="small M, few points (smoke test)")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes sharing the points (default 2: the two cores here)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # "i/K", set by spawn


def open_store(args, settings, name):
    """The checkpoint store DIR/<name>_points (exit 2 with one line if its settings differ)."""
    os.makedirs(args.out, exist_ok=True)
    folder = os.path.join(args.out, f"{name}_points")
    try:
        return PointStore(folder, settings), folder
    except ValueError as e:
        print(f"{name}_epm.py: {e}", file=sys.stderr)
        sys.exit(2)


def spawn_workers(args, argv):
    """With --workers K > 1, start K - 1 copies of this script, each computing every K-th
    point into the shared store (points are saved atomically, one file each); this process
    takes share 0.  Returns (share, K, children)."""
    if args.worker is not None:
        i, k = (int(v) for v in args.worker.split("/"))
        return i, k, []
    k = max(1, args.workers)
    argv = list(sys.argv[1:] if argv is None else argv)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                      " --xla_cpu_multi_thread_eigen=false").strip())
    kids = [subprocess.Popen([sys.executable, os.path.abspath(sys.argv[0]), *argv,
                              "--worker", f"{i}/{k}"], env=env) for i in range(1, k)]
    return 0, k, kids


def join_workers(kids):
    """Wait for the spawned workers; exit 1 if one failed."""
    bad = [p.wait() for p in kids]
    if any(bad):
        print(f"a worker failed (exit {bad}); its points are missing", file=sys.stderr, flush=True)
        sys.exit(1)


def resolve_settings(ap, args):
    """Validated run settings (bad input: message on stderr, exit 2).  The returned dict
    is the checkpoint store's meta: points are only reused under identical settings."""
    if args.elements is None:
        args.elements = QUICK_ELEMENTS if args.quick else 80_000
    if args.strain_max is None and args.quick:
        args.strain_max = QUICK_STRAIN
    for name, lo in (("elements", 1), ("streamlines", 1), ("seeds", 1), ("seed", 0)):
        if getattr(args, name) < lo:
            ap.error(f"--{name} must be >= {lo} (got {getattr(args, name)})")
    if args.strain_max is not None and not args.strain_max > 0:
        ap.error(f"--strain-max must be > 0 (got {args.strain_max})")
    if not 0 < args.dstrain <= 0.1:
        ap.error(f"--dstrain must be in (0, 0.1] (got {args.dstrain})")
    return dict(model="epm", elements=args.elements, streamlines=args.streamlines,
                seeds=args.seeds, seed=args.seed, method=args.method, dstrain=args.dstrain,
                strain_max=args.strain_max, eta=ETA, w=W, homogeneous="master equation")


def strain_window(settings, gdot, ltilde):
    if settings["strain_max"] is not None:
        return float(settings["strain_max"])
    return round(default_epm_strain_max(jy.epm_params(gdot, ltilde)), 9)


# --------------------------------------------------------------------------- runs

def run_point(store, settings, gdot, ltilde, code=None):
    """Homogeneous (master equation) + banded (ensemble) runs at one (gdot, ltilde),
    or their saved copy.  Returns (info, arrays, cached)."""
    strain_max = strain_window(settings, gdot, ltilde)
    key = store.key(gdot=gdot, ltilde=ltilde, strain_max=strain_max)
    if store.has(key):
        arrays, info = store.load(key)
        return with_derived(info, arrays), arrays, True
    t0 = time.perf_counter()
    hom = jy.run_epm(gdot, ltilde, homogeneous=True, eta=ETA, w=W, strain_max=strain_max)
    band = jy.run_epm(gdot, ltilde, streamlines=settings["streamlines"],
                      elements=settings["elements"], seeds=settings["seeds"],
                      seed=settings["seed"], method=settings["method"], eta=ETA, w=W,
                      strain_max=strain_max, dstrain=settings["dstrain"])
    strain_h, stress_h = np.asarray(hom.strain), np.asarray(hom.stress[0])
    strain, stress, banding = np.asarray(band.strain), np.asarray(band.stress), np.asarray(band.banding)
    oh = {k: float(np.asarray(v)[0]) for k, v in hom.observables().items()}
    ob = {k: np.asarray(v, dtype=float) for k, v in band.observables().items()}
    on_band_grid = np.interp(strain, strain_h, stress_h)
    std = lambda v: float(np.std(v, ddof=1)) if v.size > 1 else 0.0
    info = dict(
        gdot=gdot, ltilde=ltilde, strain_max=strain_max,
        peak_hom=oh["peak_stress"], strain_at_peak_hom=oh["strain_at_peak"],
        steady_hom=oh["steady_stress"], overshoot_hom=oh["overshoot"], S_max_hom=oh["S_max"],
        S_max_hom_dstrain=float(obs.s_max(strain, on_band_grid)),
        dstrain_hom=float(strain_h[1] - strain_h[0]),
        S_max=float(ob["S_max"].mean()), S_max_std=std(ob["S_max"]),
        B_max=float(ob["B_max"].mean()), B_max_std=std(ob["B_max"]),
        peak=float(ob["peak_stress"].mean()), overshoot=float(ob["overshoot"].mean()),
        S_max_seeds=ob["S_max"].tolist(), B_max_seeds=ob["B_max"].tolist(),
        n_steps=np.asarray(band.n_steps).tolist(),
        ok=bool(np.all(np.asarray(band.ok)) and np.all(np.asarray(hom.ok))),
        wall_s=time.perf_counter() - t0, compile_s=hom.compile_s + band.compile_s,
        code=code,
    )
    arrays = dict(strain_hom=strain_h, stress_hom=stress_h, strain=strain, stress=stress,
                  banding=banding)
    store.save(key, arrays, info)
    return with_derived(info, arrays), arrays, False


def with_derived(info, arrays):
    """Add what is computed from the saved curves (so older points get it too):
    B_max_excl0, the mean over seeds of max B over the saved points after gamma = 0.  The
    gamma = 0 readout is var_n(sigma_n)/(eta gdot)^2 of the random initial state
    (~ ltilde^2/(M eta^2 gdot^2), relaxing within eta/G), and at weak annealing it is
    often the library's B_max."""
    b = np.asarray(arrays["banding"])
    info = dict(info, B_max_excl0=float(np.mean(np.max(b[:, 1:], axis=1))),
                B_max_at_start=bool(np.mean(np.argmax(b, axis=1) == 0) > 0.5))
    return info


def progress(tag, i, n, info, cached):
    """One line per point."""
    flag = "" if info["ok"] else "  [SOLVER FAILED]"
    when = "saved earlier" if cached else f"{info['wall_s']:.1f} s"
    print(f"[{tag} {i + 1}/{n}] gdot={info['gdot']:.3g} ltilde={info['ltilde']:.4g} "
          f"S_max hom={info['S_max_hom']:.3g} band={info['S_max']:.3g}+-{info['S_max_std']:.2g} "
          f"B_max={info['B_max']:.3g}+-{info['B_max_std']:.2g} ({when}){flag}", flush=True)


def run_series(tag, points, store, settings, tally, share=(0, 1)):
    """Run (or reload) a list of (gdot, ltilde); tally counts computed / reused points.
    share = (i, K): compute only every K-th point from the i-th (a worker's part)."""
    infos, curves = [], []
    for i, (g, l) in enumerate(points):
        if i % share[1] != share[0]:
            continue
        with deferred_interrupt():  # Ctrl-C: finish and save this point, then stop
            info, arrays, cached = run_point(store, settings, g, l, tally["code"])
            tally["cached" if cached else "computed"] += 1
            progress(tag, i, len(points), info, cached)
        infos.append(info)
        curves.append(arrays)
    return infos, curves


def interrupted(folder):
    print(f"interrupted: finished points are kept in {folder}; rerun the same command "
          "to resume", file=sys.stderr, flush=True)
    sys.exit(130)


def settings_text(settings):
    return (f"N={settings['streamlines']}, M={settings['elements']}, method={settings['method']}, "
            f"{settings['seeds']} seed(s), eta=w={ETA}; banded curves saved every "
            f"dstrain={settings['dstrain']:g} (S_max on that grid); homogeneous: master "
            f"equation on its grid h=l_c/1000={np.sqrt(2) / 1000:.5f}")


# --------------------------------------------------------------------------- figure

def draw_curves(ax, infos, curves, labels, cmap):
    for info, cur, lab, col in zip(infos, curves, labels, plotting.tw_colors(len(infos), cmap)):
        plotting.plot_curves(ax, cur["strain_hom"], cur["stress_hom"], None, color=col)
        plotting.plot_curves(ax, cur["strain"], None, cur["stress"][0], label=lab, color=col)


def draw(path, panels, results, settings):
    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ncols = 1 if len(panels) == 1 else 2
    nrows = -(-len(panels) // 2)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.5 * ncols, 4.3 * nrows + 0.5), squeeze=False)
    axes = list(axes.ravel())
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    for ax, tag in zip(axes, panels):
        if tag == "a":
            infos, curves = results["ab"]
            draw_curves(ax, infos, curves, [rf"$\tilde l={i['ltilde']:g}$" for i in infos], "viridis")
            plotting.style_stress_axes(ax, rf"(a) $\bar{{\dot\gamma}}={GDOT_AB:g}$")
            ax.legend(fontsize=6, ncol=2)
        elif tag == "b":
            infos, _ = results["ab"]
            x = [i["ltilde"] for i in infos]
            ax2 = plotting.plot_smax_bmax(ax, x, [i["S_max_hom"] for i in infos],
                                          [i["S_max"] for i in infos], [i["B_max"] for i in infos],
                                          smax_seeds=[i["S_max_seeds"] for i in infos],
                                          bmax_seeds=[i["B_max_seeds"] for i in infos],
                                          xlabel=r"$\tilde l$")
            ax2.plot(x, [i["B_max_excl0"] for i in infos], "s", mfc="none", mec="tab:red", ms=6,
                     label=r"$B_{\max}$ after $\bar\gamma=0$")
            ax.plot(x, [i["S_max_hom_dstrain"] for i in infos], "^", mfc="none", mec="0.5", ms=5,
                    label=rf"$S_{{\max}}$ homogeneous, sampled every {settings['dstrain']:g}")
            if settings["seeds"] > 1:
                ax.errorbar(x, [i["S_max"] for i in infos], yerr=[i["S_max_std"] for i in infos],
                            fmt="none", ecolor="k", lw=0.8, capsize=2)
                ax2.errorbar(x, [i["B_max"] for i in infos], yerr=[i["B_max_std"] for i in infos],
                             fmt="none", ecolor="tab:red", lw=0.8, capsize=2)
            # legend above the data: room on the (log) S_max axis, both axes' entries
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi * (hi / lo) ** 0.6)
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ax2.get_legend_handles_labels()
            ax.legend(h1 + h2, l1 + l2, fontsize=6.5, loc="upper left")
            ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_title(rf"(b) $\bar{{\dot\gamma}}={GDOT_AB:g}$, mean of {settings['seeds']} seed(s)",
                         loc="left", fontsize=10)
        else:
            infos, curves = results[tag]
            labels = [rf"$\bar{{\dot\gamma}}=10^{{{np.log10(i['gdot']):.2f}}}$" for i in infos]
            draw_curves(ax, infos, curves, labels, "plasma")
            plotting.style_stress_axes(ax, rf"({tag}) $\tilde l={LTILDE_CD[tag]:g}$")
            ax.legend(fontsize=6, ncol=2)
    fig.text(0.01, 0.005, "dashed: homogeneous, solid: banding allowed (seed 0).  "
             + settings_text(settings), fontsize=6.5, ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap)
    ap.add_argument("--panels", default="a,b,c,d", help="comma-separated subset of a,b,c,d")
    args = ap.parse_args(argv)
    panels = [p.strip() for p in args.panels.split(",") if p.strip()]
    bad = [p for p in panels if p not in "abcd" or len(p) != 1]
    if not panels or bad or len(set(panels)) != len(panels):
        ap.error(f"--panels must be distinct letters from a,b,c,d (got {args.panels!r})")
    panels = sorted(panels)
    settings = resolve_settings(ap, args)
    store, folder = open_store(args, settings, "fig4")

    t0 = time.perf_counter()
    ltildes = QUICK_LTILDE if args.quick else LTILDE_AB
    gdots = [10.0 ** -n for n in (QUICK_N if args.quick else N_CD)]
    series = {}
    if "a" in panels or "b" in panels:
        series["ab"] = [(GDOT_AB, l) for l in ltildes]
    for tag in ("c", "d"):
        if tag in panels:
            series[tag] = [(g, LTILDE_CD[tag]) for g in gdots]
    tally = dict(computed=0, cached=0, code=code_version())
    share, k, kids = spawn_workers(args, argv)
    if share == 0:
        print(f"fig4: {settings_text(settings)}; points in {folder}; {k} worker(s)", flush=True)
    try:
        # de-duplicated across panels, so that workers never compute the same point
        todo = list(dict.fromkeys(pt for pts in series.values() for pt in pts))
        run_series("run", todo, store, settings, tally, (share, k))
        if share != 0:
            return
        join_workers(kids)
        results = {tag: run_series(tag, pts, store, settings, tally) for tag, pts in series.items()}
    except KeyboardInterrupt:
        interrupted(folder)

    png = os.path.join(args.out, "fig4.png")
    draw(png, panels, results, settings)
    codes = sorted({i.get("code") for infos, _ in results.values() for i in infos} - {None})
    if len(codes) > 1:
        print(f"warning: points come from {len(codes)} versions of the package sources: {codes}",
              file=sys.stderr, flush=True)
    result = dict(
        figure="fig4", panels=panels, quick=args.quick, settings=settings,
        caption=settings_text(settings),
        homogeneous_sampling=dict(
            dstrain=float(np.sqrt(2) / 1000),
            note="master equation on its own grid h = l_c/1000 (run_epm ignores dstrain "
                 "there); S_max_hom is measured on it, S_max_hom_dstrain on the banded "
                 "save grid (linear interpolation)"),
        **{tag: dict(points=infos) for tag, (infos, _) in results.items()},
        n_computed=tally["computed"], n_reused=tally["cached"], code_versions=codes,
        total_s=time.perf_counter() - t0,
    )
    with open(os.path.join(args.out, "fig4.json"), "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"wrote {png} and fig4.json in {result['total_s']:.1f} s "
          f"({tally['computed']} points computed, {tally['cached']} reused)", flush=True)


if __name__ == "__main__":
    main()
