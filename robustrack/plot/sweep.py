"""Figures of a sweep's results (a store of robustrack.io.store), never re-simulating.

* :func:`fig_lines`: a metric against one axis, the median over the trials
  and its 5-95 % band, one line per value of another axis; with a
  categorical ``sensor_group``-like axis as the hue this is the "which
  sensors" figure (the metric against sensor noise, a line per group);
* :func:`fig_heatmap`: the median of a metric over two numeric axes;
* :func:`fig_failures`: the fraction of failed trials against an axis.

:func:`plot_store` picks them from the axes: a numeric axis on x, a second
axis with few values as the hue, a heatmap for two fine numeric axes, and a
scatter of the point medians for sampled designs.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from robustrack.plot import labels, legends
from robustrack.plot.style import COLOURS, GREY, STYLE, panel_grid, plt

__all__ = ["DEFAULT_METRICS", "fig_failures", "fig_heatmap", "fig_lines", "fig_scatter", "jobs_for_store"]

#: Metrics drawn when none is asked for (the ones the store has).
DEFAULT_METRICS = ("tracking_error_final_m", "tracking_error_max_after_10s_m", "position_estimate_error_final_m")
#: A hue axis with more values than this is not drawn as lines.
MAX_HUE = 8
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*")


def _numeric(values: np.ndarray) -> bool:
    return values.dtype.kind in "fiu"


def _per_point(ds: Any, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, 5 % and 95 % over the trials of every point (NaN-aware; NaN where no trial has a number)."""
    v = np.asarray(ds[metric].values, dtype=float)
    with _quiet():
        return np.nanmedian(v, axis=1), np.nanpercentile(v, 5, axis=1), np.nanpercentile(v, 95, axis=1)


class _quiet:  # noqa: N801 - numpy's "All-NaN slice" warning is the expected case of a failed point
    def __enter__(self) -> None:
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._ctx.__exit__(*exc)


def _label(ds: Any, name: str) -> str:
    """An axis label in words with units: a metric's from the store's ``units``, a sweep axis's from its path."""
    var = ds[name]
    if name in ds.coords and name not in ("point", "trial"):
        return labels.axis(name, var.attrs.get("path"))
    return labels.metric(name, var.attrs.get("units"))


def _hue_label(ds: Any, hue: str | None, g: Any) -> str | None:
    """A legend entry for one value of the hue axis: a sensor group in words, a number with its axis."""
    if g is None or hue is None:
        return None
    return labels.value(g) if isinstance(g, str) else f"{_label(ds, hue)} = {labels.value(g)}"


def _title(ds: Any, what: str) -> str:
    """'sweep noise.yaml: final tracking error' (the store's title names the sweep file)."""
    return f"{ds.attrs.get('title', 'sweep').removeprefix('robustrack ')}: {what}"


def _legend_below(fig: Figure, a: Any, n: int) -> None:
    """The hue legend under the axes, across the figure: never over the data, and the axes keep the width."""
    handles, names = a.get_legend_handles_labels()
    legends.below(fig, handles, names, most=n)


def _log_axis(values: np.ndarray) -> bool:
    v = values[np.isfinite(values)]
    return bool(v.size) and v.min() > 0 and v.max() / v.min() >= 10


def _x_axis(a: Any, xs: np.ndarray) -> None:
    """Log scale for a numeric axis spanning a decade or more; ticks at the swept values, plainly labelled."""
    if not _numeric(xs):
        return
    x = np.unique(xs.astype(float))
    if _log_axis(x):
        a.set_xscale("log")
    if x.size <= 12:
        a.set_xticks(x, [f"{v:g}" for v in x])
        a.xaxis.set_minor_locator(plt.NullLocator())


def _curves(ds: Any, values: np.ndarray, x: str, hue: str | None) -> list[tuple[Any, np.ndarray, list[np.ndarray]]]:
    """Per hue value: the sorted x values and, at each, the trials' values of every point there, pooled.

    Points that share x and hue (other axes of a grid) are pooled: their trials count together.
    """
    xs = np.asarray(ds[x].values)
    hues = None if hue is None else np.asarray(ds[hue].values)
    groups = [None] if hues is None else list(dict.fromkeys(hues.tolist()))
    out = []
    for g in groups:
        sel = np.ones(xs.shape, bool) if g is None else hues == g
        ux = np.unique(xs[sel])
        out.append((g, ux, [values[sel & (xs == u)].ravel() for u in ux]))
    return out


def _stats(pooled: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with _quiet():
        return (
            np.asarray([np.nanmedian(v) for v in pooled]),
            np.asarray([np.nanpercentile(v, 5) for v in pooled]),
            np.asarray([np.nanpercentile(v, 95) for v in pooled]),
        )


def _style(k: int) -> dict[str, Any]:
    return {
        "color": COLOURS[k % 3] if k < 3 else GREY,
        "marker": MARKERS[k % len(MARKERS)],
        "ms": 3,
        "ls": ("-", "--", ":", "-.")[k // 3 % 4],
    }


def fig_lines(ds: Any, metric: str, x: str, hue: str | None = None) -> Figure:
    """``metric`` against axis ``x``: median over trials and 5-95 % band, one line per value of ``hue``."""
    values = np.asarray(ds[metric].values, dtype=float)
    curves = _curves(ds, values, x, hue)
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, 1, 2.8 if hue is None else 3.1)
        a = ax[0, 0]
        lows, highs = [], []
        for k, (g, ux, pooled) in enumerate(curves):
            med, lo, hi = _stats(pooled)
            style = _style(k)
            a.plot(ux, med, label=_hue_label(ds, hue, g), **style)
            a.fill_between(ux, lo, hi, color=style["color"], alpha=0.15, lw=0)
            lows.append(lo)
            highs.append(hi)
        a.set(xlabel=_label(ds, x), ylabel=_label(ds, metric))
        _x_axis(a, np.asarray(ds[x].values))
        lo_all, hi_all = np.concatenate(lows), np.concatenate(highs)
        with _quiet():
            if np.nanmin(lo_all) > 0 and np.nanmax(hi_all) / np.nanmin(lo_all) > 30:
                a.set_yscale("log")
        if hue is not None:
            _legend_below(fig, a, len(curves))
        a.set_title(f"median and 5-95 % band, {ds.sizes['trial']} trials per point")
        fig.suptitle(_title(ds, labels.metric_text(metric)))
    return fig


def fig_failures(ds: Any, x: str, hue: str | None = None) -> Figure:
    """Fraction of trials that failed (diverged, lost positive definiteness, hit a singularity) against ``x``."""
    failed = (np.asarray(ds["failure"].values) != 0).astype(float)
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, 1, 2.6 if hue is None else 2.9)
        a = ax[0, 0]
        curves = _curves(ds, failed, x, hue)
        for k, (g, ux, pooled) in enumerate(curves):
            a.plot(ux, [v.mean() for v in pooled], label=_hue_label(ds, hue, g), **_style(k))
        a.set(xlabel=_label(ds, x), ylabel="fraction of trials failed [-]", ylim=(-0.02, 1.02))
        _x_axis(a, np.asarray(ds[x].values))
        if hue is not None:
            _legend_below(fig, a, len(curves))
        fig.suptitle(_title(ds, "failed trials"))
    return fig


def fig_heatmap(ds: Any, metric: str, x: str, y: str) -> Figure:
    """Median over trials of ``metric`` on the grid of axes ``x`` and ``y``."""
    med, _, _ = _per_point(ds, metric)
    xs, ys = np.asarray(ds[x].values, dtype=float), np.asarray(ds[y].values, dtype=float)
    ux, uy = np.unique(xs), np.unique(ys)
    grid = np.full((uy.size, ux.size), np.nan)
    grid[np.searchsorted(uy, ys), np.searchsorted(ux, xs)] = med
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, 1, 3.0)
        a = ax[0, 0]
        mesh = a.pcolormesh(np.arange(ux.size + 1) - 0.5, np.arange(uy.size + 1) - 0.5, grid, shading="flat")
        a.set_xticks(range(ux.size), [f"{v:.3g}" for v in ux], rotation=45)
        a.set_yticks(range(uy.size), [f"{v:.3g}" for v in uy])
        a.set(xlabel=_label(ds, x), ylabel=_label(ds, y))
        a.grid(False)
        fig.colorbar(mesh, ax=a, label=f"median {_label(ds, metric)}")
        fig.suptitle(_title(ds, labels.metric_text(metric)))
    return fig


def fig_scatter(ds: Any, metric: str) -> Figure:
    """Sampled designs: the median over trials of every point against each axis."""
    axes = json.loads(ds.attrs["axes"])
    med, _, _ = _per_point(ds, metric)
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, len(axes), 2.6)
        fig.set_figwidth(min(7.0, 3.5 * len(axes)))  # at most the page's width
        for a, name in zip(ax[0], axes, strict=True):
            a.scatter(np.asarray(ds[name].values), med, s=6, color=COLOURS[0])
            a.set(xlabel=_label(ds, name), ylabel=f"median {_label(ds, metric)}")
        fig.suptitle(_title(ds, f"{labels.metric_text(metric)} per point"))
    return fig


def _axes_roles(ds: Any) -> tuple[str | None, str | None, list[str]]:
    """(x, hue, others) for line figures: the numeric axis with most values on x, a short axis as hue."""
    names = json.loads(ds.attrs["axes"])
    size = {n: len(set(np.asarray(ds[n].values).tolist())) for n in names}
    numeric = [n for n in names if _numeric(np.asarray(ds[n].values))]
    x = max(numeric, key=lambda n: size[n]) if numeric else (names[0] if names else None)
    rest = [n for n in names if n != x]
    hue = next((n for n in rest if size[n] <= MAX_HUE), None)
    return x, hue, [n for n in rest if n != hue]


def jobs_for_store(
    ds: Any, stem: str, metric: str | None, x: str | None, hue: str | None
) -> list[tuple[str, Callable[[], Figure]]]:
    """The figures of a store, as (file stem, maker) pairs."""
    metrics = [metric] if metric else [m for m in DEFAULT_METRICS if m in ds and np.isfinite(ds[m].values).any()]
    if ds.attrs.get("design") in ("sobol", "lhs", "random") and x is None:
        return [(f"{stem}_{m}_scatter", lambda m=m: fig_scatter(ds, m)) for m in metrics]
    auto_x, auto_hue, others = _axes_roles(ds)
    x = x or auto_x
    hue = hue if hue is not None else auto_hue
    jobs: list[tuple[str, Callable[[], Figure]]] = []
    for m in metrics:
        jobs.append((f"{stem}_{m}", lambda m=m: fig_lines(ds, m, x, hue)))  # type: ignore[arg-type]
    jobs.append((f"{stem}_failures", lambda: fig_failures(ds, x, hue)))  # type: ignore[arg-type]
    numeric_pair = [n for n in [x, *others] if n and _numeric(np.asarray(ds[n].values))]
    if hue is None and len(numeric_pair) >= 2:
        for m in metrics:
            jobs.append((f"{stem}_{m}_heatmap", lambda m=m: fig_heatmap(ds, m, numeric_pair[0], numeric_pair[1])))
    return jobs


def store_stem(path: Path) -> str:
    return path.name.removesuffix(".zarr")
