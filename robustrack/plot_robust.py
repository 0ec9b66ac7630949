"""Figures of the uncertainty-box studies: sensitivity indices with their intervals, a worst-case search."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from robustrack import labels, legends
from robustrack.plot import BLUE, GREY, RED, STYLE, plt

#: The indices' names in a legend.
INDEX_TEXT = {
    "S1": "first order $S_1$",
    "ST": "total $S_T$",
    "mu_star": "$\\mu^*$ (mean |effect|)",
    "sigma": "$\\sigma$ (spread of effects)",
}

__all__ = ["fig_convergence", "fig_sensitivity"]


def fig_sensitivity(report: dict[str, Any]) -> Figure:
    """Bars of each metric's indices per parameter with their confidence half-widths (one panel per metric).

    Sobol: S1 and ST side by side; Morris: mu_star (and sigma as a second bar).
    """
    metrics = list(report["indices"])
    names = report["parameters"]
    sobol = report["method"] == "sobol"
    keys = (("S1", "S1_conf", BLUE), ("ST", "ST_conf", RED)) if sobol else (("mu_star", "mu_star_conf", BLUE),)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            len(metrics),
            1,
            figsize=(3.5 if len(names) <= 8 else 7.0, 0.4 + 1.9 * len(metrics)),  # a column, or the page
            squeeze=False,
            layout="constrained",
        )
        x = np.arange(len(names))
        width = 0.8 / (len(keys) + (0 if sobol else 1))
        for a, m in zip(axes[:, 0], metrics, strict=True):
            idx = report["indices"][m]
            for n, (k, ci, colour) in enumerate(keys):
                a.bar(
                    x + (n - 0.5 * (len(keys) - 1)) * width,
                    [idx[p][k] for p in names],
                    width,
                    yerr=[idx[p][ci] for p in names],
                    color=colour,
                    ecolor=GREY,
                    capsize=2,
                    label=INDEX_TEXT[k],
                )
            if not sobol:
                a.bar(
                    x + width, [idx[p]["sigma"] for p in names], width, color=GREY, alpha=0.6, label=INDEX_TEXT["sigma"]
                )
            a.set_xticks(x, [labels.uncertain(p) for p in names])
            filled = idx["failed_points_filled"]
            a.set_title(labels.metric_text(m) + (f" ({filled} failed points filled)" if filled else ""))
            # Sobol indices are fractions of the variance; Morris effects are in the metric's unit.
            a.set_ylabel("index [-]" if sobol else labels.with_unit("effect", labels.metric_unit(m)))
            if sobol:
                a.axhline(0.0, color=GREY, linewidth=0.5)
        handles, names_ = axes[0, 0].get_legend_handles_labels()
        legends.below(fig, handles, names_)
        fig.suptitle(
            f"{'Sobol' if sobol else 'Morris'} indices: {report['points']} points x {len(report['seeds'])} seeds, "
            f"{100 * report['conf_level']:g} % intervals"
        )
    return fig


def fig_convergence(report: dict[str, Any]) -> Figure:
    """The search's best metric against closed-loop evaluations, beside the random sample's running maximum."""
    h = report["history"]
    with plt.rc_context(STYLE):
        fig, a = plt.subplots(1, 1, figsize=(3.5, 2.6), layout="constrained")
        a.plot(h["evaluations"], h["best"], color=RED, marker="o", markersize=2, label="differential evolution")
        r = report["random"]["running_max"]
        a.plot(np.arange(1, len(r) + 1), r, color=BLUE, label="random sample")
        if report.get("corners") and report["corners"]["metric"] is not None:
            a.axhline(report["corners"]["metric"], color=GREY, linestyle="--", label="best box corner")
        if report["nominal"]["metric"] is not None:
            a.axhline(report["nominal"]["metric"], color=GREY, linestyle=":", label="nominal")
        a.set_xlabel("points evaluated (each with every seed) [-]")
        a.set_ylabel(labels.metric(report["metric"]))
        a.set_title(f"worst-case search: mean over {len(report['seeds'])} seeds")
        a.legend(loc="lower right")
    return fig
