"""Figures of the uncertainty-box studies: sensitivity indices with their intervals, a worst-case search."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from robustrack.plot import BLUE, GREY, RED, STYLE, plt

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
            len(metrics), 1, figsize=(3.5 + 0.25 * len(names), 1.9 * len(metrics)), squeeze=False, layout="constrained"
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
                    label=k,
                )
            if not sobol:
                a.bar(x + width, [idx[p]["sigma"] for p in names], width, color=GREY, alpha=0.6, label="sigma")
            a.set_xticks(x, names)
            a.set_title(
                m + (f" ({idx['failed_points_filled']} failed points filled)" * bool(idx["failed_points_filled"]))
            )
            a.set_ylabel("index" if sobol else "effect")
            if sobol:
                a.axhline(0.0, color=GREY, linewidth=0.5)
            a.legend(loc="upper left")
        fig.suptitle(
            f"{report['method']} indices, {report['points']} points x {len(report['seeds'])} seeds, "
            f"{100 * report['conf_level']:g} % intervals"
        )
    return fig


def fig_convergence(report: dict[str, Any]) -> Figure:
    """The search's best metric against closed-loop evaluations, beside the random sample's running maximum."""
    h = report["history"]
    with plt.rc_context(STYLE):
        fig, a = plt.subplots(1, 1, figsize=(3.5, 2.4), layout="constrained")
        a.plot(h["evaluations"], h["best"], color=RED, marker="o", markersize=2, label="differential evolution")
        r = report["random"]["running_max"]
        a.plot(np.arange(1, len(r) + 1), r, color=BLUE, label="random sample")
        if report.get("corners") and report["corners"]["metric"] is not None:
            a.axhline(report["corners"]["metric"], color=GREY, linestyle="--", label="best box corner")
        if report["nominal"]["metric"] is not None:
            a.axhline(report["nominal"]["metric"], color=GREY, linestyle=":", label="nominal")
        a.set_xlabel("points evaluated (each with every seed)")
        a.set_ylabel(report["metric"])
        a.legend(loc="lower right")
    return fig
