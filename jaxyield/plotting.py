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
                   xlabel=r"$t_w$", logx=True, logs=True):
    """S_max homogeneous (open circles) and banded (closed circles, e.g. the mean over
    seeds) on ``ax``; B_max on a twin right axis in log scale (red squares).

    ``smax_seeds`` / ``bmax_seeds``: optional per-seed values, one sequence per x,
    drawn as small faint dots to show the spread.  ``logs`` puts S_max on a log
    scale too.  Returns the twin axes.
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
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    return ax2
