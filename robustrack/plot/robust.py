"""Figures of the uncertainty-box studies: sensitivity indices with their intervals, a worst-case search.

Each figure is drawn from the study's report; :func:`report_from_store` rebuilds that report from the
study's Zarr store, so ``robustrack plot DIR/worst_case.zarr --format pdf`` redraws it without a rerun.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from robustrack.plot import labels, legends
from robustrack.plot.style import BLUE, GREY, RED, STYLE, plt

#: The indices' names in a legend.
INDEX_TEXT = {
    "S1": "first order $S_1$",
    "ST": "total $S_T$",
    "mu_star": "$\\mu^*$ (mean |effect|)",
    "sigma": "$\\sigma$ (spread of effects)",
}

__all__ = ["fig_convergence", "fig_sensitivity", "report_from_store"]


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
            f"{'Sobol' if sobol else 'Morris'} indices: {report['points']} points x "
            f"{labels.count(len(report['seeds']), 'seed')}, "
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
        # The limits hold the reference lines too (axhline does not widen them): none on the frame.
        ys = [*h["best"], *r] + [ln.get_ydata()[0] for ln in a.get_lines()[2:]]
        ys = [y for y in ys if y is not None and np.isfinite(y)]
        if ys:
            lo, hi = min(ys), max(ys)
            pad = 0.06 * (hi - lo) if hi > lo else 0.05 * abs(hi) + 1e-12
            a.set_ylim(lo - pad, hi + pad)
        a.set_xlabel("points evaluated (each with every seed) [-]")
        a.set_ylabel(labels.metric(report["metric"]))
        a.set_title(f"worst-case search: mean over {labels.count(len(report['seeds']), 'seed')}")
        a.legend(loc="lower right")
    return fig


#: The indices a sensitivity store may hold (robust.sensitivity_dataset), as in its report.
_INDEX_VARS = ("S1", "S1_conf", "ST", "ST_conf", "mu", "mu_star", "mu_star_conf", "sigma")


def report_from_store(ds: Any) -> tuple[str, dict[str, Any]]:
    """A study store's figure kind and the report it is drawn from: ('convergence', the worst-case report)
    or ('sensitivity', the sensitivity report), as the study command drew them."""
    if ds.attrs.get("robustrack_study") == "worst-case":
        report = json.loads(ds.attrs["report_json"])
        report["history"] = {
            "evaluations": np.asarray(ds["history_evaluations"].values).tolist(),
            "best": np.asarray(ds["history_best"].values).tolist(),
        }
        return "convergence", report
    names = [str(p) for p in ds["param"].values]
    keys = [k for k in _INDEX_VARS if k in ds]
    filled = np.asarray(ds["failed_points_filled"].values)
    indices = {
        str(m): {
            "failed_points_filled": int(filled[i]),
            **{p: {k: float(ds[k].values[i, j]) for k in keys} for j, p in enumerate(names)},
        }
        for i, m in enumerate(ds["metric"].values)
    }
    report = {
        "method": ds.attrs["method"],
        "parameters": names,
        "conf_level": float(ds.attrs["conf_level"]),
        "points": int(ds.sizes["point"]),
        "seeds": np.asarray(ds["seed"].values).tolist(),
        "indices": indices,
    }
    return "sensitivity", report
