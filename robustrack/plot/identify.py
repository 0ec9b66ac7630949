"""Information over time: the figure of a ``robustrack identify`` store (robustrack.studies.identify).

One panel per estimated parameter; per scenario (a colour) the Cramer-Rao bound's std (solid), the filter's RMS
error (dashed) and its reported std (dotted) against time, both axes logarithmic, so that efficiency (dashed over
solid) and honesty (dotted over dashed) read as distances between the lines.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from robustrack.plot import labels
from robustrack.plot.style import COLOURS, STYLE, Figure, panel_grid, plt

__all__ = ["fig_information"]

#: The quantities drawn, their line style and their legend text.
LINES = (
    ("bound_std", "-", "Cramer-Rao bound"),
    ("rms_error", "--", "RMS error"),
    ("reported_std", ":", "reported std"),
)


def fig_information(ds: Any) -> Figure:
    """The identify store ``ds`` (xarray, loaded): bound, RMS error and reported std of each parameter over time."""
    params = [str(p) for p in ds["param"].values]
    cols = 2 if len(params) > 1 else 1
    rows = -(-(len(params) + 1) // cols)  # one more panel for the legend
    with plt.rc_context(STYLE):
        fig, axes = panel_grid(rows, cols, 1.6 * rows + 0.4)
        t = np.asarray(ds["time"].values, dtype=float)
        later = t > 0  # a log axis: from the first step on
        units = {str(s): str(u) for s, u in zip(ds["state"].values, ds["state_units"].values, strict=True)}
        for a, name in zip(axes.flat, params, strict=False):
            for c, scenario in enumerate(ds["scenario"].values):
                for var, style, _ in LINES:
                    y = np.asarray(ds[var].sel(scenario=scenario, state=name).values, dtype=float)
                    seen = later & np.isfinite(y)  # a scenario without this parameter, or records of another's
                    a.plot(t[seen], y[seen], style, color=COLOURS[c % len(COLOURS)])
            a.set_xscale("log")
            a.set_yscale("log")
            a.set_ylabel(labels.with_unit(labels.param(name), units.get(name)))
            a.set_xlabel("t [s]")
        for a in list(axes.flat)[len(params) :]:
            a.axis("off")
        _legend(list(axes.flat)[len(params)], ds)
        fig.suptitle("Information over time: the bound, the filter's error and its reported std")
    return fig


def _legend(a: Any, ds: Any) -> None:
    handles = [a.plot([], [], style, color="k", label=text)[0] for _, style, text in LINES]
    for c, scenario in enumerate(ds["scenario"].values):
        name = Path(str(scenario)).name.removesuffix(".yaml")
        handles.append(a.plot([], [], "-", color=COLOURS[c % len(COLOURS)], label=name)[0])
    a.legend(handles=handles, loc="center")
