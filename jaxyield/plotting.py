"""Small matplotlib helpers for the figure scripts.

Each helper draws on an ``Axes`` it is given and returns what it drew; none keeps
state beyond the figure itself.  matplotlib is imported lazily so that importing
``jaxyield`` never needs it.
"""

from __future__ import annotations

import numpy as np


def tw_colors(n, cmap="viridis"):
    """``n`` colours spread along ``cmap`` (one per curve of a series)."""
    import matplotlib.pyplot as plt

    return [plt.get_cmap(cmap)(x) for x in np.linspace(0.0, 0.9, max(n, 1))]


def panel_figure(panels):
    """A figure for panel letters ``panels`` (e.g. ["a", "b", "d"]), two a row (one if only
    one): returns (fig, list of axes, one per panel; spare axes hidden)."""
    import matplotlib.pyplot as plt

    ncols = 1 if len(panels) == 1 else 2
    nrows = -(-len(panels) // 2)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.5 * ncols, 4.3 * nrows + 0.5), squeeze=False)
    axes = list(axes.ravel())
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    return fig, axes[:len(panels)]


def save_panel_figure(fig, path, caption):
    """Footer (line styles, then ``caption``), tight layout, written to ``path`` at 130 dpi."""
    import matplotlib.pyplot as plt

    fig.text(0.01, 0.005, "dashed: homogeneous, solid: banding allowed (seed 0).  " + caption,
             fontsize=6.5, ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_curves(ax, strain, stress_hom, stress_banded, label=None, color="k", lw=1.2):
    """One stress-strain pair: homogeneous dashed, banded solid, in the same colour.

    Either stress may be None (that line is skipped).  The label goes on the solid
    line.  Returns the list of Line2D objects drawn.
    """
    strain = np.asarray(strain)
    lines = []
    if stress_hom is not None:
        lines += ax.plot(strain, np.asarray(stress_hom), ls="--", color=color, lw=lw)
    if stress_banded is not None:
        lines += ax.plot(strain, np.asarray(stress_banded), ls="-", color=color, lw=lw,
                         label=label)
    return lines


def style_stress_axes(ax, title=None):
    """Axis labels (and an optional panel title) for a Sigma vs gamma panel."""
    ax.set_xlabel(r"strain $\bar\gamma$")
    ax.set_ylabel(r"stress $\Sigma$")
    if title:
        ax.set_title(title, loc="left", fontsize=10)


def plot_smax_bmax(ax, x, smax_hom, smax_band, bmax, *, smax_seeds=None, bmax_seeds=None,
                   xlabel=r"$t_w$", logx=True, logs=True, legend_loc="upper left"):
    """S_max homogeneous (open circles) and banded (closed circles, e.g. the mean over
    seeds) on ``ax``; B_max on a twin right axis in log scale (red squares).

    ``smax_seeds`` / ``bmax_seeds``: optional per-seed values, one sequence per x,
    drawn as small faint dots to show the spread.  ``logs`` puts S_max on a log
    scale too; ``legend_loc``: matplotlib's legend location.  Returns the twin axes.
    """
    x = np.asarray(x, dtype=float)
    ax2 = ax.twinx()
    for seeds, axis, color in ((smax_seeds, ax, "k"), (bmax_seeds, ax2, "tab:red")):
        if seeds is not None:
            for xi, vals in zip(x, seeds):
                vals = np.asarray(vals, dtype=float)
                axis.plot(np.full(vals.shape, xi), vals, ".", color=color, ms=2, alpha=0.35)
    ax.plot(x, np.asarray(smax_hom), "o", mfc="none", mec="k", label=r"$S_{\max}$ homogeneous")
    ax.plot(x, np.asarray(smax_band), "o", color="k", ms=5, label=r"$S_{\max}$ banding allowed")
    ax2.plot(x, np.asarray(bmax), "s-", color="tab:red", ms=4, lw=0.8, label=r"$B_{\max}$")
    if logs:
        ax.set_yscale("log")
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"$S_{\max}$")
    ax2.set_yscale("log")
    ax2.set_ylabel(r"$B_{\max}$", color="tab:red")
    ax2.tick_params(axis="y", colors="tab:red")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc=legend_loc)
    return ax2


# --------------------------------------------------------------------------- phase diagrams

def cell_edges(centres):
    """Cell edges of a log-spaced axis (geometric midpoints, extended at both ends)."""
    x = np.log(np.asarray(centres, dtype=float))
    if len(x) == 1:
        return np.exp([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.exp(np.concatenate([[2 * x[0] - mid[0]], mid, [2 * x[-1] - mid[-1]]]))


def unresolved_drops(ds, threshold=0.5):
    """(gdot, annealing) bool array: the points whose seed-mean ``drop_in_one_save`` exceeds
    ``threshold`` (more than half the stress drop in one save interval: S_max and B_max read
    there are lower bounds set by the save grid).  All False for stores without it."""
    ann = ds.attrs["annealing"]
    if "drop_in_one_save" not in ds:
        return np.zeros((ds.sizes["gdot"], ds.sizes[ann]), bool)
    with np.errstate(invalid="ignore"):
        share = ds.drop_in_one_save.mean("seed").transpose("gdot", ann).values
    return np.nan_to_num(share, nan=0.0) > threshold


def phase_diagram_figure(ds, path=None, contour=None, levels=None, title=None):
    """Figs. 3 and 5 of the paper from a phase-diagram Dataset: S_max (left) and B_max
    (right, log colour) as seed means over (annealing, gdot), both on log colour scales,
    with the homogeneous overshoot contours (``levels``, default the model's; none
    registered: chosen from the data).  contour:
    another Dataset (e.g. a finer homogeneous-only grid) to take the contours from.  A
    white x marks the points whose drop falls mostly within one save
    (:func:`unresolved_drops`).  Saves to ``path`` if given; returns the figure."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.colors as mcolors
    import matplotlib.patheffects as patheffects
    import matplotlib.pyplot as plt

    from .models import get_model

    model = get_model(ds.attrs["model"])
    ann = ds.attrs["annealing"]
    label, invert = model.annealing_axis
    levels = model.overshoot_levels if levels is None else levels
    xs = lambda v: 1.0 / np.asarray(v, float) if invert else np.asarray(v, float)
    gdot, values = ds.gdot.values, ds[ann].values
    c = ds if contour is None else contour
    # pcolormesh wants increasing cell edges: sort both axes
    ix, iy = np.argsort(xs(values)), np.argsort(gdot)
    fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.8))
    outline = [patheffects.withStroke(linewidth=1.6, foreground="k")]
    with np.errstate(invalid="ignore"):
        fields = [ds.S_max.mean("seed").values, ds.B_max.mean("seed").values]
    for ax, field, name, cmap in zip(axes, fields, (r"$S_{\max}$", r"$B_{\max}$"), ("viridis", "magma")):
        f = field[np.ix_(iy, ix)]
        pos = f[np.isfinite(f) & (f > 0)]
        # S_max: floor of the log scale at 1e-4 of the top (ductile points have S_max ~ 0,
        # no drop); B_max keeps its whole range (its ductile floor, ~0.06, is physical)
        lo = (max(pos.min(), pos.max() * 1e-4) if "S" in name else pos.min()) if pos.size else None
        norm = mcolors.LogNorm(lo, pos.max(), clip=True) if pos.size and pos.max() > lo else None
        mesh = ax.pcolormesh(cell_edges(xs(values)[ix]), cell_edges(gdot[iy]), np.ma.masked_invalid(f),
                             cmap=cmap, norm=norm, shading="flat")
        fig.colorbar(mesh, ax=ax, label=name)
        # log axes before clabel: its inline gaps are cut in the screen space of the moment
        # (on linear axes a label near the slow end cut away the contour's whole slow part)
        ax.set_xscale("log")
        ax.set_yscale("log")
        cx, cy = xs(c[ann].values), c.gdot.values
        jx, jy = np.argsort(cx), np.argsort(cy)
        co = c.overshoot_hom.values[np.ix_(jy, jx)]
        if min(co.shape) >= 2 and np.isfinite(co).any():
            # a model without levels: matplotlib picks them from the data
            cs = ax.contour(cx[jx], cy[jy], co, levels=list(levels) or None, colors="w", linewidths=0.8)
            cs.set(path_effects=outline)
            if len(cs.levels):
                ax.clabel(cs, fontsize=6, fmt="%g")
                for t in cs.labelTexts:
                    t.set_path_effects(outline)
        x = cell_edges(xs(values))  # the axis as drawn
        if x.max() / x.min() < 1e2:  # a narrow log axis: ticks at 1, 2, 5 x 10^k, plain numbers
            import matplotlib.ticker as mticker

            ax.xaxis.set_major_locator(mticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel(r"shear rate $\bar{\dot\gamma}$ [$1/\tau_0$]")
        ax.set_title(f"{name}, mean of {ds.sizes['seed']} seed(s); contours: homogeneous overshoot",
                     loc="left", fontsize=9)
    under = unresolved_drops(ds)
    if under.any():  # the drop is narrower than the save grid there: S_max, B_max are lower bounds
        cx, cy = np.meshgrid(xs(values), gdot)
        for ax in axes:
            ax.plot(cx[under], cy[under], "wx", ms=5, mew=1.0, path_effects=outline)
    n_failed = int(ds.n_failed.sum())
    note = (f"{model.name}, method={ds.attrs['method']}, {ds.attrs['streamlines']} streamlines, "
            f"{ds.sizes['gdot']} x {ds.sizes[ann]} points" + (f"; {n_failed} failed run(s) left out" if n_failed else ""))
    marks = (f"\nx: more than half the stress drop within one save interval, so S_max and B_max there are lower "
             f"bounds set by the save grid ({int(under.sum())} point(s))" if under.any() else "")
    fig.text(0.01, 0.005, (title or note) + marks, fontsize=7, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.055 if marks else 0.03, 1, 1))
    if path is not None:
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig


def stability_figure(res, path):
    """Three panels of a :class:`jaxyield.stability.FluidityStability`: (a) Sigma and the
    rates omega, omega_SI, -d_t Sigma against strain; (b) the growth of |d_gdot| from the
    peak (linear system, the SI's integrated form, exp(Delta Sigma)); (c) the predicted
    mean B against the banded runs' (when there are any).  Written to ``path``."""
    import matplotlib

    matplotlib.use(matplotlib.get_backend())
    import matplotlib.pyplot as plt

    s = res.summary()
    x = res.strain
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].plot(x, res.Sigma, "k-", lw=1.2, label=r"$\Sigma$ (homogeneous)")
    ax[0].set_xlabel(r"strain $\bar\gamma$")
    ax[0].set_ylabel(r"$\Sigma$ [G]")
    tw = ax[0].twinx()
    scale = float(np.max(np.abs(res.minus_dSigma_dt)))
    tw.plot(x, res.omega / scale, "C0-", label=r"$\omega$ (growing eigenvalue)")
    tw.plot(x, res.omega_si / scale, "C1--", label=r"$\omega_{SI}=-g_{\dot\gamma}f_\tau/f_{\dot\gamma}+g_\tau$")
    tw.plot(x, res.minus_dSigma_dt / scale, "C2:", lw=2, label=r"$-\partial_t\Sigma$")
    tw.axhline(0.0, color="0.7", lw=0.8)
    tw.set_ylabel(r"rate / max$|\partial_t\Sigma|$")
    h0, l0 = ax[0].get_legend_handles_labels()
    h1, l1 = tw.get_legend_handles_labels()
    ax[0].legend(h0 + h1, l0 + l1, fontsize=7, loc="upper right")
    ax[0].set_title(f"(a) gdot={s['gdot']:g}, tw={s['tw']:g}", loc="left", fontsize=10)
    after = x >= x[res.i_peak]
    ax[1].semilogy(x[after], res.growth[after], "C0-", label="linear system")
    ax[1].semilogy(x[after], res.growth_si[after], "C1--", label="SI integrated (with spinning term)")
    ax[1].semilogy(x[after], res.growth_drop[after], "C2:", lw=2, label=r"$\exp(\Delta\Sigma)$")
    ax[1].set_xlabel(r"strain $\bar\gamma$")
    ax[1].set_ylabel(r"$|\delta\dot\gamma|$ / its value at the peak")
    ax[1].legend(fontsize=7)
    ax[1].set_title("(b) growth after the stress peak", loc="left", fontsize=10)
    ax[2].semilogy(x, res.banding, "k-", label="linear prediction (mean)")
    if res.measured is not None:
        B = np.asarray(res.measured.banding)
        ax[2].semilogy(res.measured.strain, B.mean(0), "C3-", lw=1, alpha=0.8,
                       label=f"banded runs, mean of {B.shape[0]}")
    ax[2].set_xlabel(r"strain $\bar\gamma$")
    ax[2].set_ylabel(r"$B=(\dot\gamma_{max}-\dot\gamma_{min})/\bar{\dot\gamma}$")
    ax[2].legend(fontsize=7)
    ax[2].set_title("(c) degree of banding", loc="left", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _slow_shear_panels(res, curves, title):
    """(plt, fig, axes) of the athermal stability figures: panel (a) Sigma and the given
    (y, style, label) curves against strain, the peak marked in every panel."""
    import matplotlib

    matplotlib.use(matplotlib.get_backend())
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for y, style, label in curves:
        ax[0].plot(res.strain, y, style, lw=1.2 if style == "k-" else 1.0, label=label)
    ax[0].axhline(0.0, color="0.7", lw=0.8)
    if res.strain_peak is not None:
        for a in ax:
            a.axvline(res.strain_peak, color="0.6", lw=0.8, ls=":")
    ax[0].set_xlabel(r"strain $\bar\gamma$")
    ax[0].legend(fontsize=7)
    ax[0].set_title(title, loc="left", fontsize=10)
    return plt, fig, ax


def _save(plt, fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _heterogeneity_panels(res, ax, predictions, b_pred, b_label, b_ylabel):
    """Panels (b) rms dgamma (predicted curves, then the banded runs') and (c) B."""
    for y, style, label in predictions:
        ax[1].semilogy(res.strain, y, style, lw=1, label=label)
    if res.measured_dgamma is not None:
        ax[1].semilogy(res.measured_strain, res.rms(res.measured_dgamma), "C3o", ms=2.5,
                       label=f"banded runs (rms of {res.measured_dgamma.shape[0]} seeds)")
    ax[1].set_xlabel(r"strain $\bar\gamma$")
    ax[1].set_ylabel(r"rms $\delta\gamma$ over streamlines")
    ax[1].legend(fontsize=7)
    ax[1].set_title(f"(b) strain heterogeneity (N={res.streamlines}, M={res.elements})", loc="left", fontsize=10)
    ax[2].semilogy(res.strain, b_pred, "k-", lw=1, label=b_label)
    if res.measured_banding is not None:
        ax[2].semilogy(res.measured_strain, res.measured_banding.mean(0), "C3-", lw=1, label="banded runs (mean)")
    ax[2].set_xlabel(r"strain $\bar\gamma$")
    ax[2].set_ylabel(b_ylabel)
    ax[2].legend(fontsize=7)
    ax[2].set_title("(c) degree of banding", loc="left", fontsize=10)


def epm_stability_figure(res, path):
    """Three panels of a :class:`jaxyield.stability.EPMStability`: (a) the slow-shear
    Sigma and its autodiff slope; (b) the rms strain heterogeneity, predicted (the SI's
    dgamma(0)/d_gamma Sigma, with the yields' noise, each realisation's linear response)
    against the banded runs' (when there are any); (c) B, predicted and measured.  Written
    to ``path``."""
    s = res.summary()
    plt, fig, ax = _slow_shear_panels(
        res, [(res.Sigma, "k-", r"$\Sigma(\bar\gamma)$, slow shear"),
              (res.dSigma, "C0--", r"$\partial_\gamma\Sigma$ (autodiff)")],
        f"(a) gdot={s['gdot']:g}, ltilde={s['ltilde']:g}")
    _heterogeneity_panels(res, ax, [(res.dgamma_si, "C1--", r"SI: $\delta\gamma(0)/\partial_\gamma\Sigma$"),
                                    (res.dgamma_noise, "C2:", "with the yields' binomial noise"),
                                    (res.rms(res.dgamma_linear), "k-", r"linear response ($\eta\dot\gamma$ kept)")],
                          np.minimum(res.banding_linear.mean(0), 1e3), "linear response (mean)",
                          r"$B=\mathrm{var}_y(\dot\gamma)/\bar{\dot\gamma}^2$")
    return _save(plt, fig, path)


def sgr_stability_figure(res, path):
    """Three panels of a :class:`jaxyield.stability.SGRStability`: (a) the renewal curve
    and its slope; (b) the rms strain heterogeneity, predicted (the seed's and the
    sampling noise's quasi-static responses, and the linear response to each run's own
    sampled elements) against the banded runs'; (c) B, the linear response against the
    runs'.  Written to ``path``.  (Thermal ageing: :func:`sgr_ageing_stability_figure`.)"""
    if hasattr(res, "omega_factor"):
        return sgr_ageing_stability_figure(res, path)
    s = res.summary()
    from .models import get_model

    ann = get_model("sgr").variant(s["protocol"]).annealing
    plt, fig, ax = _slow_shear_panels(
        res, [(res.Sigma, "k-", r"$\Sigma(\bar\gamma)$, renewal curve"), (res.dSigma, "C0--", r"$\partial_\gamma\Sigma$"),
              (res.dSeed, "C1:", r"$\partial\Sigma/\partial s$ (seed, autodiff)")],
        f"(a) SGR {s['protocol']}, gdot={s['gdot']:g}, {ann}={s[ann]:g}")
    _heterogeneity_panels(res, ax, [(res.dgamma_quasistatic(), "k:", "quasi-static: seed and sampling noise"),
                                    (res.rms(res.dgamma_linear), "k-", r"linear response of the runs' elements ($\eta\dot\gamma$ kept)"),
                                    (res.dgamma_seed, "C1--", r"the seed alone ($\delta$ sin $2\pi y$)")],
                          np.minimum(res.banding_linear.mean(0), 1e3), "linear response (mean over runs)",
                          r"$B=\mathrm{std}_y(\dot\gamma)/\bar{\dot\gamma}$")
    return _save(plt, fig, path)


def sgr_ageing_stability_figure(res, path):
    """Three panels of a :class:`jaxyield.stability.SGRAgeingStability`: (a) the base
    state's Sigma, with the mode's growth rate omega against c (-d_t Sigma) on a second
    axis (c fitted over the drop); (b) the rms strain heterogeneity, predicted (seed,
    sampling noise) against the banded runs'; (c) B, predicted and measured."""
    s = res.summary()
    plt, fig, ax = _slow_shear_panels(res, [(res.Sigma, "k-", r"$\Sigma(\bar\gamma)$, cohort form")],
                                      f"(a) SGR age, gdot={s['gdot']:g}, tw={s['tw']:g}, x={s['x']:g}")
    tw_ax = ax[0].twinx()
    c = s["omega_over_minus_dSigma_dt"] or 1.0
    tw_ax.plot(res.strain, res.omega, "C0-", lw=1, label=r"$\omega=d\ln|\delta\dot\gamma|/dt$ (tangent)")
    tw_ax.plot(res.strain, c * res.minus_dSigma_dt, "C1--", lw=1, label=rf"${c:.3g}\times(-\partial_t\Sigma)$")
    tw_ax.plot(res.strain, res.minus_dSigma_dt, "C1:", lw=1, label=r"$-\partial_t\Sigma$ (the SI's $\omega$)")
    lo = min(0.0, float(np.nanmin(c * res.minus_dSigma_dt)))
    tw_ax.set_ylim(1.5 * lo, 1.5 * max(float(np.nanmax(c * res.minus_dSigma_dt)), 1e-12))
    tw_ax.set_ylabel(r"rate [$1/\tau_0$]")
    tw_ax.legend(fontsize=7, loc="lower right")
    _heterogeneity_panels(res, ax, [(res.dgamma_linear(), "k-", "linear: seed and sampling noise"),
                                    (res.dgamma_seed, "C1--", r"the seed alone ($\delta$ sin $2\pi y$)"),
                                    (res.dgamma_noise, "C2:", "sampling noise (linear noise approx.)")],
                          res.banding_linear, "linear (seed and noise)", r"$B=\mathrm{std}_y(\dot\gamma)/\bar{\dot\gamma}$")
    return _save(plt, fig, path)


def curve_fit_figure(fit, path):
    """Data and fitted curve of a :class:`jaxyield.fit.CurveFit`, with the residuals."""
    import matplotlib.pyplot as plt

    fig, (ax, axr) = plt.subplots(2, 1, figsize=(6, 5.5), sharex=True, gridspec_kw=dict(height_ratios=(3, 1)))
    stress = np.atleast_2d(fit.stress)
    for i, y in enumerate(stress):
        ax.plot(fit.strain, y, "k.", ms=3, label="data" if i == 0 else None)
    ax.plot(fit.strain, fit.fitted, "C0-", label="fit: " + ", ".join(
        f"{k}={fit.values[k]:.4g}" + ("" if fit.std[k] is None else f"±{fit.std[k]:.2g}") for k in fit.free))
    ax.set_ylabel(r"$\Sigma$ [G]")
    ax.legend(fontsize=7)
    for y in stress:
        axr.plot(fit.strain, y - fit.fitted, "k.", ms=3)
    axr.axhline(0.0, color="0.6", lw=0.8)
    axr.set_xlabel(r"strain $\bar\gamma$")
    axr.set_ylabel("residual")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def posterior_figure(post, path, n=200):
    """Data, the posterior predictive curves (n draws: median and 90% band of the model
    curve) and the point fit of a :class:`jaxyield.fit.posterior.CurvePosterior`; below,
    the residuals from the posterior median with that band and the noise's +-sigma."""
    import matplotlib.pyplot as plt

    curves = post.predictive(n)
    lo, med, hi = np.quantile(curves, [0.05, 0.5, 0.95], axis=0)
    fig, (ax, axr) = plt.subplots(2, 1, figsize=(6, 5.5), sharex=True, gridspec_kw=dict(height_ratios=(3, 2)))
    stress = np.atleast_2d(post.stress)
    for i, y in enumerate(stress):
        ax.plot(post.strain, y, "k.", ms=3, label="data" if i == 0 else None)
        axr.plot(post.strain, y - med, "k.", ms=3)
    ax.fill_between(post.strain, lo, hi, color="C1", alpha=0.35, lw=0, label="posterior 90% band")
    ax.plot(post.strain, med, "C1-", lw=1, label="posterior median")
    ax.plot(post.strain, post.laplace.fitted, "C0--", lw=1, label="point fit")
    axr.fill_between(post.strain, lo - med, hi - med, color="C1", alpha=0.5, lw=0, label="90% band of the curve")
    sigma = post.noise if post.noise is not None else post.table["sigma"]["mean"]
    axr.axhline(sigma, color="0.5", lw=0.8, ls=":", label=r"$\pm\sigma$ of the noise")
    axr.axhline(-sigma, color="0.5", lw=0.8, ls=":")
    axr.set_xlabel(r"strain $\bar\gamma$")
    axr.set_ylabel("data − median")
    axr.legend(fontsize=7)
    return _finish(fig, ax, path, ", ".join(f"{k} = {post.table[k]['mean']:.4g} ± {post.table[k]['sd']:.2g}"
                                            for k in post.free))


def curves_fit_figure(fit, path):
    """Data and fitted curves of a :class:`jaxyield.fit.CurvesFit`, one colour a curve."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (x, y, f) in enumerate(zip(fit.strain, fit.stress, fit.fitted)):
        c = f"C{i % 10}"
        for j, yy in enumerate(np.atleast_2d(y)):
            ax.plot(x, yy, ".", color=c, ms=2, alpha=0.6)
        own = ", ".join(f"{k}={v:.3g}" for k, v in fit.per_curve[i].items())
        ax.plot(x, f, "-", color=c, lw=1, label=own)
    ax.set_xlabel(r"strain $\bar\gamma$")
    return _finish(fig, ax, path, "shared: " + ", ".join(f"{k}={fit.values[k]:.4g}" for k in fit.free
                                                        if k not in fit.per_curve_free))


def _finish(fig, ax, path, title):
    """A fit figure's stress axis, title and legend; saved to path and closed."""
    import matplotlib.pyplot as plt

    ax.set_ylabel(r"$\Sigma$ [G]")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
